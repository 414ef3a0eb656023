"""Run ``mlsbrn`` with a hook that lets the corpus test interrupt it at a known step.

``python hooks.py HOOK FLAGDIR -- ARGS...``: HOOK is ``slow_tiles`` (the first tile touches
``FLAGDIR/ready``, then tiles take 30 s), ``slow_gpkg`` (the GeoPackage temporary is complete, then
``FLAGDIR/ready`` and a 30 s pause before the rename) or ``barrier`` (each run touches
``FLAGDIR/ready.PID`` and waits for a second run before its commit).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def _touch(p: Path) -> None:
    p.write_text(str(os.getpid()))


def install(hook: str, flags: Path) -> None:
    if hook == "slow_tiles":
        import mlsbrn_geo.pipeline as pipeline

        real = pipeline.run_tile

        def slow(*a, **k):
            _touch(flags / "ready")
            time.sleep(30)
            return real(*a, **k)

        pipeline.run_tile = slow
    elif hook == "slow_gpkg":
        import mlsbrn_geo.writers.gpkg as gpkg

        real_run = gpkg._write_run

        def slow_run(path, run):
            real_run(path, run)
            _touch(flags / "ready")
            time.sleep(30)

        gpkg._write_run = slow_run
    elif hook == "barrier":
        from mlsbrn_geo.io_atomic import OutputTransaction

        real_commit = OutputTransaction.commit

        def commit(self):
            _touch(flags / f"ready.{os.getpid()}")
            t0 = time.monotonic()
            while len(list(flags.glob("ready.*"))) < 2 and time.monotonic() - t0 < 60:
                time.sleep(0.01)
            return real_commit(self)

        OutputTransaction.commit = commit
    else:
        raise SystemExit(f"unknown hook {hook}")


if __name__ == "__main__":
    hook, flags, sep, *argv = sys.argv[1:]
    assert sep == "--"
    install(hook, Path(flags))
    from mlsbrn_geo.cli import main

    sys.exit(main(argv))
