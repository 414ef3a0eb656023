"""mlsbrn-geo: monocular 3D building reconstruction from off-nadir remote sensing images.

The geospatial core. It never imports torch or the training subpackage (``mlsbrn_train``); the ONNX
model file with its embedded metadata (:mod:`mlsbrn_geo.contract`) is the contract between the two.
"""

__version__ = "0.1.0"
