"""The core never imports torch or the training subpackage."""

import pkgutil
import subprocess
import sys

import mlsbrn_geo


def test_core_imports_without_torch():
    modules = [m.name for m in pkgutil.walk_packages(mlsbrn_geo.__path__, "mlsbrn_geo.")]
    assert "mlsbrn_geo.view" in modules
    code = (
        "import sys, importlib\n"
        "sys.modules['torch'] = None; sys.modules['torchvision'] = None; sys.modules['mlsbrn_train'] = None\n"
        f"for m in {modules!r}:\n"
        "    if not m.endswith('__main__'):\n"
        "        importlib.import_module(m)\n"
        "assert 'torch' not in sys.modules or sys.modules['torch'] is None\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_top_level_api_is_lazy():
    code = (
        "import sys, mlsbrn_geo\n"
        "assert 'mlsbrn_geo.api' not in sys.modules and 'geopandas' not in sys.modules\n"
        "from mlsbrn_geo.api import reconstruct\n"
        "assert mlsbrn_geo.reconstruct is reconstruct\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
