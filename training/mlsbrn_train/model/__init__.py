"""The MLS-BRN network, composed from torchvision detection parts."""

from .mlsbrn import MLSBRN, build_model

__all__ = ["MLSBRN", "build_model"]
