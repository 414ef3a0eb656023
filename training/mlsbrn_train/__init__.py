"""mlsbrn_train: the MLS-BRN network, multi-level training, evaluation and ONNX export (needs torch).

The core package :mod:`mlsbrn_geo` never imports this one; this one imports the core's view geometry,
ONNX contract, polygon metrics and synthetic generator.
"""

from mlsbrn_geo import __version__  # one version for the project (mlsbrn_geo/__init__.py)

__all__ = ["__version__"]
