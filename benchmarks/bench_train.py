"""Training step time and peak memory per configuration (tiny, cpu_small, default_cpu, paper).

Each configuration runs in its own child process (clean peak-memory numbers): one fixed batch of
synthetic scenes is rendered first (data time excluded), then ``--warmup`` steps, then ``--steps`` timed
steps of forward + backward + SGD update. The paper configuration is measured for 1-2 steps only and,
on the CPU, with batch 1 (its batch of 8 at 1024 px does not fit a small machine).

    python benchmarks/bench_train.py                    # all configs, CPU
    python benchmarks/bench_train.py --configs tiny cpu_small --device cuda
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

DEFAULT_STEPS = {"tiny": 10, "cpu_small": 5, "default_cpu": 5, "paper": 2}


def child(name: str, device: str, steps: int, warmup: int, batch: int, tile: int, threads: int = 0) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)

    from mlsbrn_train.config import load_config, packaged_config
    from mlsbrn_train.data.synthetic import SyntheticSource
    from mlsbrn_train.data.targets import collate, to_targets
    from mlsbrn_train.model import build_model
    from mlsbrn_train.model.mlsbrn import count_parameters
    from mlsbrn_train.run_setup import make_optimizer

    cfg = load_config(packaged_config(name))
    if batch:
        cfg.schedule.batch_size = batch
    if tile:
        cfg.data.tile_size = tile
    torch.manual_seed(0)
    src = SyntheticSource(cfg.data.tile_size, 0, cfg.data.styles, cfg.data.gsd_m)
    images, targets = collate([to_targets(src(i)) for i in range(cfg.schedule.batch_size)])
    images = images.to(device)
    targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
    model = build_model(cfg.model, cfg.data.gsd_m).to(device).train()
    opt, _sched = make_optimizer(model, cfg)
    times = []
    for i in range(warmup + steps):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        losses = model(images, targets)
        total = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.schedule.grad_clip)
        opt.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    out = {
        "config": name,
        "device": device if not device.startswith("cuda") else torch.cuda.get_device_name(0),
        "threads": torch.get_num_threads(),
        "tile": cfg.data.tile_size,
        "batch": cfg.schedule.batch_size,
        "buildings_in_batch": int(sum(len(t["footprint_boxes"]) for t in targets)),
        "params_m": round(count_parameters(model) / 1e6, 2),
        "step_s_median": round(statistics.median(times), 3),
        "step_s_min": round(min(times), 3),
        "images_per_s": round(cfg.schedule.batch_size / statistics.median(times), 3),
        "steps_timed": len(times),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2, 2),
    }
    if device.startswith("cuda"):
        out["peak_cuda_gb"] = round(torch.cuda.max_memory_allocated() / 1024**3, 2)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["tiny", "cpu_small", "default_cpu", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=None, help="timed steps (default per config)")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--batch", type=int, default=0, help="override the batch size (0: config's)")
    p.add_argument("--tile", type=int, default=0, help="override the tile size (0: config's)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--json", help="also write the rows here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(
            json.dumps(
                child(
                    a.child,
                    a.device,
                    a.steps or DEFAULT_STEPS.get(a.child, 3),
                    a.warmup,
                    a.batch,
                    a.tile,
                    a.threads,
                )
            )
        )
        return 0
    rows = []
    for name in a.configs:
        batch = a.batch or (1 if name == "paper" and not a.device.startswith("cuda") else 0)
        cmd = [sys.executable, __file__, "--child", name, "--device", a.device, "--warmup", str(a.warmup)]
        cmd += ["--batch", str(batch), "--tile", str(a.tile), "--threads", str(a.threads)]
        if a.steps:
            cmd += ["--steps", str(a.steps)]
        r = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        if r.returncode != 0:
            print(f"{name}: failed\n{r.stderr[-2000:]}", file=sys.stderr)
            continue
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(
            f"{name:12s} {row['device']:>10s} tile {row['tile']:5d} batch {row['batch']:2d} "
            f"params {row['params_m']:6.2f} M  step {row['step_s_median']:7.3f} s  "
            f"({row['images_per_s']:.2f} img/s)  peak RSS {row['peak_rss_gb']:.2f} GB"
            + (f"  peak CUDA {row['peak_cuda_gb']:.2f} GB" if "peak_cuda_gb" in row else ""),
            flush=True,
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
