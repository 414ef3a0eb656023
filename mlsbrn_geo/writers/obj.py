"""Wavefront OBJ export of the LoD1.2 solids (for viewers; CityJSON is the product).

Faces are the CityJSON surfaces; OBJ has no holes, so ground and roof faces with courtyards are
triangulated (shapely ``delaunay_triangles`` clipped to the polygon); coordinates are local
(``x - translate``) so that single-precision viewers keep millimetres.
"""

from __future__ import annotations

import os
from typing import Any, Dict, Union

import numpy as np
import shapely
from shapely.geometry import Polygon

from ..io_atomic import atomic_path

PathLike = Union[str, "os.PathLike[str]"]


def _triangulate(ring_pts: list, holes: list) -> list:
    poly = Polygon(ring_pts, holes)
    tris = shapely.delaunay_triangles(poly)
    out = []
    for t in getattr(tris, "geoms", []):
        if poly.contains(t.representative_point()):
            out.append(list(t.exterior.coords)[:3])
    return out


def write_obj(doc: Dict[str, Any], path: PathLike, overwrite: bool = False) -> None:
    """Write the solids of a CityJSON document (from :func:`build_cityjson`) as OBJ."""
    verts = np.asarray(doc["vertices"], dtype=np.float64) * np.asarray(doc["transform"]["scale"])
    lines = [
        "# mlsbrn-geo LoD1.2 buildings; local coordinates, translate = "
        + " ".join(str(t) for t in doc["transform"]["translate"])
    ]
    for v in verts:
        lines.append(f"v {v[0]:.3f} {v[1]:.3f} {v[2]:.3f}")
    extra: list = []
    base = len(verts)
    for oid, obj in doc["CityObjects"].items():
        lines.append(f"o {oid}")
        for g in obj["geometry"]:
            for shell in g["boundaries"]:
                for surface in shell:
                    if len(surface) == 1:
                        lines.append("f " + " ".join(str(i + 1) for i in surface[0]))
                        continue
                    # Surface with holes (flat, horizontal): triangulate, keep orientation.
                    z = verts[surface[0][0], 2]
                    ext = [tuple(verts[i, :2]) for i in surface[0]]
                    holes = [[tuple(verts[i, :2]) for i in r] for r in surface[1:]]
                    down = Polygon(ext).exterior.is_ccw is False
                    for tri in _triangulate(ext, holes):
                        tri_poly = Polygon(tri)
                        pts = list(tri)
                        if tri_poly.exterior.is_ccw == down:
                            pts = pts[::-1]
                        idx = []
                        for x, y in pts:
                            extra.append(f"v {x:.3f} {y:.3f} {z:.3f}")
                            idx.append(base + len(extra))
                        lines.append("f " + " ".join(str(i) for i in idx))
    # Extra vertices must come before the faces that use them in strict readers: put all vertices first.
    v_lines = [ln for ln in lines if ln.startswith("v ")] + extra
    other = [ln for ln in lines if not ln.startswith("v ")]
    with atomic_path(path, overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write("\n".join(other[:1] + v_lines + other[1:]) + "\n")
