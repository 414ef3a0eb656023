"""Core test settings: hypothesis without per-example deadlines (speed is measured in benchmarks/, not
in timed tests; on a busy machine a deadline fails tests whose behaviour is right)."""

from __future__ import annotations

try:
    from hypothesis import settings
except ImportError:  # hypothesis is a dev extra
    pass
else:
    settings.register_profile("mlsbrn-core", deadline=None)
    settings.load_profile("mlsbrn-core")
