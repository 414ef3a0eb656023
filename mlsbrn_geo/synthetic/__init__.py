"""Procedural off-nadir city generator with exact 3D ground truth (numpy + opencv + rasterio + shapely).

>>> from mlsbrn_geo.synthetic import SceneSpec, render_scene
>>> scene = render_scene(SceneSpec(size=256, seed=1, style="suburb"))
>>> scene.image.shape
(256, 256, 3)

See ``docs/synthetic.md`` for what is rendered, the conventions and the output formats.
"""

from .io import (
    SCENE_FILES,
    TAG_NAMES,
    TAG_NAMESPACE,
    coco_annotation,
    coco_image,
    dataset_specs,
    render_large,
    write_dataset,
    write_scene,
    write_scene_from_spec,
)
from .render import (
    CLASS_CAR,
    CLASS_FACADE,
    CLASS_GROUND,
    CLASS_ROAD,
    CLASS_ROOF,
    CLASS_SHADOW,
    CLASS_TREE,
    SceneModel,
    build_model,
    render_window,
)
from .scene import BuildingTruth, Scene, collect_truth, render_scene
from .spec import STYLES, SceneSpec

__all__ = [
    "CLASS_CAR",
    "CLASS_FACADE",
    "CLASS_GROUND",
    "CLASS_ROAD",
    "CLASS_ROOF",
    "CLASS_SHADOW",
    "CLASS_TREE",
    "SCENE_FILES",
    "STYLES",
    "TAG_NAMES",
    "TAG_NAMESPACE",
    "BuildingTruth",
    "Scene",
    "SceneModel",
    "SceneSpec",
    "build_model",
    "coco_annotation",
    "coco_image",
    "collect_truth",
    "dataset_specs",
    "render_large",
    "render_scene",
    "render_window",
    "write_dataset",
    "write_scene",
    "write_scene_from_spec",
]
