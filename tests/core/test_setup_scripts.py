"""scripts/need_debs.sh, behind the README's two commands on a fresh Debian: missing packages are installed
with apt-get as root, or named in one line with the command to run; .ci/run installs nothing itself."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _fake_bin(tmp_path: Path, uid: int, installed: set, sudo: bool = False) -> Path:
    """Fake id / dpkg-query / apt-get / sudo that log their calls to ``calls.log``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls.log"
    scripts = {
        "id": f"#!/bin/sh\necho {uid}\n",
        "dpkg-query": (
            "#!/bin/sh\nfor p; do :; done\n"
            f'case " {" ".join(sorted(installed))} " in *" $p "*) printf "install ok installed";; '
            "*) exit 1;; esac\n"
        ),
        "apt-get": f'#!/bin/sh\necho "apt-get $*" >> {log}\n',
    }
    if sudo:
        scripts["sudo"] = f'#!/bin/sh\n[ "$1" = -n ] && shift\necho "sudo $*" >> {log}\n"$@"\n'
    for name, text in scripts.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    (bin_dir / "grep").symlink_to(shutil.which("grep"))  # the only other tool it uses
    return bin_dir


def _need(tmp_path: Path, bin_dir: Path, *packages: str) -> subprocess.CompletedProcess:
    script = (
        f". {ROOT / 'scripts' / 'need_debs.sh'}; need_debs scripts/test.sh {' '.join(packages)}; echo READY"
    )
    env = {"PATH": str(bin_dir), "HOME": str(tmp_path)}  # no real sudo, apt-get or dpkg-query
    return subprocess.run(["/bin/bash", "-c", script], capture_output=True, text=True, env=env)


def _calls(tmp_path: Path) -> list:
    log = tmp_path / "calls.log"
    return log.read_text().splitlines() if log.exists() else []


@pytest.mark.skipif(not os.path.exists("/bin/bash"), reason="needs bash")
def test_as_a_user_without_sudo_it_stops_with_one_line_naming_the_command(tmp_path):
    bin_dir = _fake_bin(tmp_path, 1000, {"gdal-bin"})
    proc = _need(tmp_path, bin_dir, "python3-venv", "gdal-bin")
    assert proc.returncode == 1 and "READY" not in proc.stdout
    assert proc.stderr.strip().splitlines() == [
        "scripts/test.sh needs Debian packages that are missing here; install them with: "
        "sudo apt-get install -y python3-venv"
    ]
    assert _calls(tmp_path) == []


def test_as_root_it_installs_what_is_missing(tmp_path):
    bin_dir = _fake_bin(tmp_path, 0, {"gdal-bin"})
    proc = _need(tmp_path, bin_dir, "python3-venv", "gdal-bin")
    assert proc.returncode == 0 and "READY" in proc.stdout, proc.stderr
    assert _calls(tmp_path) == ["apt-get update -qq", "apt-get install -y -qq python3-venv"]


def test_with_passwordless_sudo_it_installs_through_sudo(tmp_path):
    bin_dir = _fake_bin(tmp_path, 1000, set(), sudo=True)
    proc = _need(tmp_path, bin_dir, "python3-venv")
    assert proc.returncode == 0 and "READY" in proc.stdout, proc.stderr
    assert "sudo apt-get install -y -qq python3-venv" in _calls(tmp_path)


def test_nothing_missing_means_nothing_run(tmp_path):
    bin_dir = _fake_bin(tmp_path, 1000, {"python3-venv", "gdal-bin"})
    proc = _need(tmp_path, bin_dir, "python3-venv", "gdal-bin")
    assert proc.returncode == 0 and "READY" in proc.stdout and _calls(tmp_path) == []


def test_ci_runs_the_readme_test_command_and_installs_nothing_itself():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [
        line.strip() for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")
    ]
    assert not [c for c in commands if "apt-get" in c or "pip " in c]
    assert commands[-1] == "bash scripts/test.sh"
    for script, packages in (("test.sh", "python3-venv gdal-bin"), ("demo.sh", "python3-venv")):
        assert f"need_debs scripts/{script} {packages}" in (ROOT / "scripts" / script).read_text()
