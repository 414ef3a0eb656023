"""Data: BONAI-format COCO loader, on-the-fly synthetic stream, augmentations, targets, splits."""

from .sample import BuildingSample, Sample

__all__ = ["BuildingSample", "Sample"]
