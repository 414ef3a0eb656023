"""benchmarks/multilevel.py (issue 7): verdict and aggregation logic, and a micro end-to-end run with resume."""

from __future__ import annotations

import importlib.util
import json
import math
import statistics
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "multilevel.py"


@pytest.fixture(scope="module")
def ml():
    spec = importlib.util.spec_from_file_location("multilevel_bench", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve their module while the file executes
    spec.loader.exec_module(mod)
    return mod


def test_verdict(ml):
    assert ml.verdict([0.05, 0.04]) == "holds"
    assert ml.verdict([-0.05, -0.04]) == "does not hold"
    assert ml.verdict([0.05, -0.04]) == "within noise"  # spread larger than the mean
    assert ml.verdict([0.003, 0.004]) == "within noise"  # consistent but under MIN_EFFECT
    assert ml.verdict([]) == "not run"
    assert ml.verdict([0.01]) == "within noise" and ml.verdict([0.02]) == "holds"  # one seed: 3 x MIN_EFFECT
    assert ml.verdict([-0.01, -0.012], "close", 0.02) == "holds"
    assert ml.verdict([-0.05, -0.06], "close", 0.02) == "does not hold"
    assert ml.verdict([-0.01, -0.04], "close", 0.02) == "within noise"
    with pytest.raises(ValueError):
        ml.verdict([0.1, 0.2], "bigger")


def test_stat_and_paired_diffs(ml):
    s = ml.Stat.of([0.2, 0.4, None, float("nan")])
    assert s.n == 2 and s.mean == pytest.approx(0.3) and s.std == pytest.approx(statistics.stdev([0.2, 0.4]))
    assert s.fmt(100) == "30.00 ± 14.14"
    one = ml.Stat.of([0.5])
    assert math.isnan(one.std) and one.fmt() == "0.50"
    assert ml.Stat.of([]).fmt() == "-"
    res = {
        "a": {0: {"strict": {"f1": 0.5}}, 1: {"strict": {"f1": 0.6}}, 2: {"strict": {"f1": 0.9}}},
        "b": {0: {"strict": {"f1": 0.4}}, 1: {"strict": {"f1": 0.45}}},
    }
    assert ml.paired_diffs(res, "a", "b") == pytest.approx([0.1, 0.15])  # seeds of both arms only
    assert ml.paired_diffs(res, "a", "missing") == []


def test_end_to_end_micro_and_resume(ml, tmp_path):
    out, doc = tmp_path / "work", tmp_path / "doc.md"
    argv = [
        "--out", str(out), "--tiles", "8", "--size", "96", "--steps", "2", "--seeds", "0", "1",
        "--config", "tiny", "--backbone", "tiny", "--fpn", "32", "--test-images", "2",
        "--arms", "loft_oh30", "mlsbrn_30_70", "--parallel", "2", "--doc", str(doc),
    ]  # fmt: skip
    assert ml.main(argv) == 0
    text = doc.read_text()
    # the LOFT-FOA data holds only the X^OH images of the 30/70 split
    oh30 = json.loads((out / "data" / "split_oh30.json").read_text())
    full = json.loads((out / "data" / "split_30_70.json").read_text())
    oh_ids = {r["id"] for r in full["images"] if r["supervision_level"] == "OH"}
    assert {r["id"] for r in oh30["images"]} == oh_ids and len(oh_ids) == 2
    # every arm/seed in the per-seed table; the arm rows are the mean / std of the per-seed JSONs
    metrics = {}
    for arm in ("loft_oh30", "mlsbrn_30_70"):
        for seed in (0, 1):
            m = json.loads((out / "arms" / arm / f"s{seed}" / "metrics.json").read_text())
            metrics[(arm, seed)] = m
            assert f"| `{arm}` | {seed} | {100 * m['strict']['f1']:.2f} |" in text
            assert not m["resumed"]
        agg = ml.aggregate({s: metrics[(arm, s)] for s in (0, 1)})
        f1 = [metrics[(arm, s)]["strict"]["f1"] for s in (0, 1)]
        assert agg["f1"].mean == pytest.approx(statistics.fmean(f1))
        assert agg["f1"].std == pytest.approx(statistics.stdev(f1))
        assert f"| `{arm}` |" in text and agg["f1"].fmt(100) in text
    assert "python benchmarks/multilevel.py --out" in text and "cores, torch" in text
    assert "1. MLS-BRN 30/70 beats LOFT-FOA" in text and "**not run**" in text  # claim 2 lacks loft_oh100
    # a rerun skips finished arms (the metrics files stay as they were)
    stamp = {k: (out / "arms" / k[0] / f"s{k[1]}" / "metrics.json").stat().st_mtime_ns for k in metrics}
    assert ml.main(argv) == 0
    for k, t in stamp.items():
        assert (out / "arms" / k[0] / f"s{k[1]}" / "metrics.json").stat().st_mtime_ns == t
    # a half-finished arm (checkpoint, no metrics) resumes from its last.pt with --resume
    (out / "arms" / "mlsbrn_30_70" / "s1" / "metrics.json").unlink()
    assert ml.main(argv + ["--resume"]) == 0
    m = json.loads((out / "arms" / "mlsbrn_30_70" / "s1" / "metrics.json").read_text())
    assert m["resumed"] and m["strict"] == metrics[("mlsbrn_30_70", 1)]["strict"]
    # other settings in the same work folder are refused
    with pytest.raises(SystemExit, match="other settings"):
        ml.main(argv[:7] + ["3"] + argv[8:])


def test_doc_rewrite_keeps_the_discussion(ml, tmp_path):
    doc = tmp_path / "m.md"
    ml.write_doc(doc, "# table v1\n")
    assert doc.read_text() == "# table v1\n"
    doc.write_text(doc.read_text() + "\n" + ml.DISCUSSION_MARKER + "\n\nWhy claim 1 fails.\n")
    ml.write_doc(doc, "# table v2\n")
    text = doc.read_text()
    assert text.startswith("# table v2\n") and "table v1" not in text
    assert text.endswith(ml.DISCUSSION_MARKER + "\n\nWhy claim 1 fails.\n")


def test_epoch_budget_scales_steps_with_the_arm_images(ml, tmp_path):
    import argparse

    n = {"oh30": 300, "oh100": 1000, "30_70": 1000, "30_30": 600, "30_30_40": 1000}
    same = argparse.Namespace(steps=600, budget="steps")
    epochs = argparse.Namespace(steps=600, budget="epochs")
    assert {ml.arm_steps(a, same, n) for a in ml.ARMS.values()} == {600}
    got = {k: ml.arm_steps(a, epochs, n) for k, a in ml.ARMS.items()}
    assert got["loft_oh30"] == 180 and got["mlsbrn_30_30"] == 360
    assert got["loft_oh100"] == got["mlsbrn_30_70"] == got["mlsbrn_30_30_40"] == 600
    # a full-data arm is the same run under both budgets; a shorter one gets its own folder
    assert ml.run_dir_of(tmp_path, "loft_oh100", 0, 600, epochs) == tmp_path / "arms" / "loft_oh100" / "s0"
    assert (
        ml.run_dir_of(tmp_path, "loft_oh30", 1, 180, epochs)
        == tmp_path / "arms" / "loft_oh30-180steps" / "s1"
    )


def test_arm_config_pins_the_pbc_norm_the_tables_were_made_with(ml, tmp_path):
    import argparse

    from mlsbrn_train.config import config_from_dict

    data = {"30_70": tmp_path / "a.json", "images": tmp_path}
    base = dict(config="default_30_30_40", backbone="tiny", fpn=32, steps=10, size=128, gsd=0.5)
    arm = ml.ARMS["mlsbrn_30_70"]
    on = config_from_dict(ml.arm_config(arm, argparse.Namespace(**base, pbc_heads="legacy"), 0, data)).model
    off = config_from_dict(ml.arm_config(arm, argparse.Namespace(**base, pbc_heads="fixed"), 0, data)).model
    assert on.pbc_norm and on.pbc_angle_tanh
    assert not (off.pbc_norm or off.pbc_angle_tanh)
