"""Compatibility alias: the view geometry lives in :mod:`mlsbrn_geo.view` (import it from there)."""

from .view import *  # noqa: F401,F403
