"""docs/qgis.md's install steps, as scripts/qgis_install.sh runs them: the same commands, and (where root is
available) a new user's install from a fresh QGIS profile and an empty ``~/.local`` that QGIS then runs."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest
from conftest import ROOT

SCRIPT = ROOT / "scripts" / "qgis_install.sh"
DOC = ROOT / "docs" / "qgis.md"


def _script_commands() -> list:
    text = SCRIPT.read_text()
    block = text.split("# --- the commands below are the ones of docs/qgis.md", 1)[1]
    block = block.split("# --- end of the commands of docs/qgis.md ---", 1)[0]
    lines = [line.strip() for line in block.splitlines()[1:]]
    return [line.replace("$SUDO ", "sudo ") for line in lines if line and not line.startswith(("#", "echo "))]


def _doc_commands() -> list:
    blocks = re.findall(r"```bash\n(.*?)```", DOC.read_text(), flags=re.S)
    lines = [line.split("  #")[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def test_the_script_runs_the_commands_of_the_docs_verbatim():
    commands = _script_commands()
    assert len(commands) == 3, commands
    assert commands[0].startswith("sudo apt-get install -y qgis python3-qgis")
    doc = _doc_commands()
    for command in commands:
        assert command in doc, command


@pytest.mark.slow
@pytest.mark.qgis
def test_a_new_user_install_following_the_docs_works(tmp_path):
    if os.geteuid() != 0 or not shutil.which("apt-get") or not os.path.exists("/usr/bin/qgis_process.bin"):
        pytest.skip("needs root, apt-get and Debian's QGIS: the install's first step is apt-get install")
    env = dict(os.environ)
    for key in ("PYTHONPATH", "VIRTUAL_ENV", "QGIS_CUSTOM_CONFIG_PATH"):
        env.pop(key, None)
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if ".venv" not in p)
    env["XDG_DATA_HOME"] = str(tmp_path / "share")  # a fresh QGIS profile folder
    env["PYTHONUSERBASE"] = str(tmp_path / "local")  # an empty ~/.local for pip --user
    proc = subprocess.run(
        ["bash", str(SCRIPT)], capture_output=True, text=True, env=env, cwd=str(tmp_path), timeout=1500
    )
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    found = re.search(r"qgis_install: OK, (\d+) buildings", proc.stdout)
    assert found and int(found.group(1)) > 0, proc.stdout[-3000:]
    profile = tmp_path / "share" / "QGIS" / "QGIS3" / "profiles" / "default"
    assert (profile / "python" / "plugins" / "mlsbrn" / "core" / "mlsbrn_geo" / "__init__.py").is_file()
    assert "mlsbrn=true" in (profile / "QGIS" / "QGIS3.ini").read_text()
    user_site = list((tmp_path / "local").glob("lib/python3*/site-packages"))
    assert user_site and (user_site[0] / "onnxruntime").is_dir()  # into QGIS's Python, the user's folder
