"""CityJSON 2.0 output: one LoD1.2 Building per footprint, a closed outward-oriented Solid.

Solid of a footprint (exterior ring counter-clockwise seen from above, holes clockwise), base ``z0``
and top ``z1 = z0 + height_m``: the ground surface is the footprint reversed (faces down), the roof the
footprint at ``z1`` (faces up), and one wall quad ``[a0, b0, b1, a1]`` per ring edge ``a -> b``
(faces outwards, also into courtyards). Semantics: GroundSurface, RoofSurface, WallSurface.
Vertices are integers with a millimetre ``transform.scale``.

Validation (:func:`validate_cityjson`) runs three checks: the official CityJSON 2.0 JSON schema (when the
schema file is found), the cityjson-lib parser (when installed), and the project's own solid checks:
every directed edge of a shell is matched by the same edge in the opposite direction exactly once
(closed, consistently oriented 2-manifold) and the signed volume is positive (outward).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from ..errors import InputError, OutputError
from ..io_atomic import atomic_path

PathLike = Union[str, "os.PathLike[str]"]
SCALE = 0.001
SCHEMA_ENV = "MLSBRN_CITYJSON_SCHEMA"


# ----------------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------------


def _ring_ints(
    coords: Sequence[Tuple[float, float]], translate: Tuple[float, float]
) -> List[Tuple[int, int]]:
    pts = [
        (int(round((x - translate[0]) / SCALE)), int(round((y - translate[1]) / SCALE))) for x, y in coords
    ]
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts = pts[:-1]
    out: List[Tuple[int, int]] = []
    for p in pts:
        if not out or out[-1] != p:
            out.append(p)
    while len(out) > 1 and out[0] == out[-1]:
        out.pop()
    return out


def _ring_area2(r: Sequence[Tuple[int, int]]) -> float:
    return float(sum(r[i - 1][0] * r[i][1] - r[i][0] * r[i - 1][1] for i in range(len(r))))


def _solid(
    poly: Polygon, z0: float, z1: float, translate: Tuple[float, float, float], vertices: List[List[int]]
) -> Optional[Tuple[list, list]]:
    """Append the solid's vertices; return (boundaries, semantic values) or None when degenerate."""
    poly = orient(poly, sign=1.0)
    ext = _ring_ints(poly.exterior.coords, translate[:2])
    if len(ext) < 3 or _ring_area2(ext) <= 0:
        return None
    holes = []
    for ring in poly.interiors:
        h = _ring_ints(ring.coords, translate[:2])
        if len(h) >= 3 and _ring_area2(h) < 0:
            holes.append(h)
    zb = int(round((z0 - translate[2]) / SCALE))
    zt = int(round((z1 - translate[2]) / SCALE))
    if zt <= zb:
        return None
    rings = [ext] + holes
    bottom, top = [], []
    for r in rings:
        b_idx, t_idx = [], []
        for x, y in r:
            b_idx.append(len(vertices))
            vertices.append([x, y, zb])
        for x, y in r:
            t_idx.append(len(vertices))
            vertices.append([x, y, zt])
        bottom.append(b_idx)
        top.append(t_idx)
    ground = [list(reversed(b)) for b in bottom]
    roof = [t for t in top]
    surfaces = [ground, roof]
    values = [0, 1]
    for b, t in zip(bottom, top):
        n = len(b)
        for i in range(n):
            j = (i + 1) % n
            surfaces.append([[b[i], b[j], t[j], t[i]]])
            values.append(2)
    return [surfaces], [values]


def _json_value(v: Any) -> Any:
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return v


def _epsg_url(crs: Any) -> Optional[str]:
    if crs is None:
        return None
    try:
        code = crs.to_epsg()
    except Exception:
        code = None
    return f"https://www.opengis.net/def/crs/EPSG/0/{code}" if code else None


def sample_dem(dem: PathLike, points_xy: np.ndarray, crs: Any) -> np.ndarray:
    """Ground elevation (m) of a DEM raster at map points (``crs``); ``nan`` outside or at nodata."""
    import rasterio
    from rasterio.errors import RasterioError

    try:
        ds = rasterio.open(dem)
    except RasterioError as exc:
        raise InputError(f"DEM {dem} is not a readable raster ({str(exc).splitlines()[0]})") from None
    with ds:
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        if len(pts) == 0:
            return np.zeros(0)
        if ds.crs is not None and crs is not None and ds.crs != crs:
            from pyproj import Transformer

            tr = Transformer.from_crs(crs.to_wkt(), ds.crs.to_wkt(), always_xy=True)
            xs, ys = tr.transform(pts[:, 0], pts[:, 1])
            pts = np.column_stack([xs, ys])
        out = np.full(len(pts), np.nan)
        nodata = ds.nodata
        for i, v in enumerate(ds.sample([tuple(p) for p in pts], indexes=1, masked=True)):
            val = v[0]
            if val is np.ma.masked or (nodata is not None and val == nodata):
                continue
            out[i] = float(val)
        inv = ~ds.transform
        cols = inv.a * pts[:, 0] + inv.b * pts[:, 1] + inv.c
        rows = inv.d * pts[:, 0] + inv.e * pts[:, 1] + inv.f
        inside = (rows >= 0) & (rows < ds.height) & (cols >= 0) & (cols < ds.width)
        out[~inside] = np.nan
        return out


def _building(attrs: Dict[str, Any], boundaries: Any, values: Any) -> Dict[str, Any]:
    """A CityJSON Building with one LoD1.2 solid (ground, roof and wall surfaces)."""
    return {
        "type": "Building",
        "attributes": attrs,
        "geometry": [
            {
                "type": "Solid",
                "lod": "1.2",
                "boundaries": boundaries,
                "semantics": {
                    "surfaces": [
                        {"type": "GroundSurface"},
                        {"type": "RoofSurface"},
                        {"type": "WallSurface"},
                    ],
                    "values": values,
                },
            }
        ],
    }


def _metadata(
    crs: Any,
    vertices: List[List[int]],
    translate: Tuple[float, float, float],
    extra: Optional[Dict[str, Any]],
) -> Dict[str, Any]:
    """The document's metadata: reference system, extent of the (quantised) vertices, then ``extra``."""
    meta: Dict[str, Any] = {}
    url = _epsg_url(crs)
    if url:
        meta["referenceSystem"] = url
    if vertices:
        v = np.asarray(vertices, dtype=np.int64)
        lo = v.min(axis=0) * SCALE + np.asarray(translate)
        hi = v.max(axis=0) * SCALE + np.asarray(translate)
        meta["geographicalExtent"] = [float(x) for x in list(lo) + list(hi)]
    if extra:
        meta.update(extra)
    return meta


def build_cityjson(
    footprints: Sequence[Polygon],
    heights_m: Sequence[float],
    crs: Any = None,
    attributes: Optional[List[Dict[str, Any]]] = None,
    ids: Optional[Sequence[Any]] = None,
    base_elevations_m: Optional[Sequence[float]] = None,
    metadata: Optional[Dict[str, Any]] = None,
) -> Dict[str, Any]:
    """A CityJSON 2.0 document (dict) of LoD1.2 solids. Footprints must be in a metric CRS."""
    n = len(footprints)
    heights = np.asarray(heights_m, dtype=np.float64).reshape(-1)
    base = np.zeros(n) if base_elevations_m is None else np.asarray(base_elevations_m, dtype=np.float64)
    base = np.where(np.isfinite(base), base, 0.0)
    if n:
        b = np.array([p.bounds for p in footprints])
        translate = (
            float(np.floor(b[:, 0].min())),
            float(np.floor(b[:, 1].min())),
            float(np.floor(base.min())),
        )
    else:
        translate = (0.0, 0.0, 0.0)
    vertices: List[List[int]] = []
    objects: Dict[str, Any] = {}
    for i in range(n):
        h = heights[i]
        if not np.isfinite(h):
            continue
        h = max(float(h), 0.1)
        poly = footprints[i]
        if poly is None or poly.is_empty or poly.geom_type != "Polygon":
            continue
        solid = _solid(poly, float(base[i]), float(base[i]) + h, translate, vertices)
        if solid is None:
            continue
        boundaries, values = solid
        attrs = {"measuredHeight": round(h, 3)}
        if attributes is not None:
            for k, v in attributes[i].items():
                if k != "geometry":
                    attrs[k] = _json_value(v)
        attrs["measuredHeight"] = round(h, 3)
        oid = f"building-{ids[i] if ids is not None else i + 1}"
        objects[oid] = _building(attrs, boundaries, values)
    return {
        "type": "CityJSON",
        "version": "2.0",
        "transform": {"scale": [SCALE, SCALE, SCALE], "translate": list(translate)},
        "metadata": _metadata(crs, vertices, translate, metadata),
        "CityObjects": objects,
        "vertices": vertices,
    }


# ----------------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------------


def find_schema() -> Optional[Path]:
    """The CityJSON 2.0 schema file: ``$MLSBRN_CITYJSON_SCHEMA`` or ``shared/cityjson-schema-2.0`` near the repo."""
    env = os.environ.get(SCHEMA_ENV)
    cands = [Path(env)] if env else []
    here = Path(__file__).resolve()
    for up in here.parents[:5]:
        cands.append(up / "shared" / "cityjson-schema-2.0" / "cityjson.min.schema.json")
    for c in cands:
        if c.is_file():
            return c
    return None


def check_solids(doc: Dict[str, Any]) -> List[str]:
    """The project's own checks; returns a list of problems (empty = valid).

    Per shell: every directed edge ``(a, b)`` occurs once and ``(b, a)`` occurs once (closed and
    consistently oriented), and the signed volume is positive (outward normals).
    """
    problems: List[str] = []
    verts = np.asarray(doc.get("vertices", []), dtype=np.float64)
    for oid, obj in doc.get("CityObjects", {}).items():
        for g in obj.get("geometry", []):
            if g.get("type") != "Solid":
                continue
            for si, shell in enumerate(g["boundaries"]):
                edges: Dict[Tuple[int, int], int] = {}
                vol = 0.0
                for surface in shell:
                    for ring in surface:
                        n = len(ring)
                        if n < 3:
                            problems.append(f"{oid}: ring with {n} vertices")
                        for i in range(n):
                            e = (ring[i], ring[(i + 1) % n])
                            if e[0] == e[1]:
                                problems.append(f"{oid}: repeated vertex in a ring")
                            edges[e] = edges.get(e, 0) + 1
                        p0 = verts[ring[0]]
                        for i in range(1, n - 1):
                            vol += float(np.dot(p0, np.cross(verts[ring[i]], verts[ring[i + 1]])))
                bad = [e for e, c in edges.items() if c != 1 or edges.get((e[1], e[0]), 0) != 1]
                if bad:
                    problems.append(
                        f"{oid} shell {si}: {len(bad)} edges not used exactly twice in opposite directions"
                    )
                if vol / 6.0 <= 0:
                    problems.append(f"{oid} shell {si}: signed volume {vol / 6.0:.3g} <= 0 (inward or flat)")
    return problems


def validate_cityjson(doc: Dict[str, Any]) -> Dict[str, Any]:
    """Run the three checks; returns ``{"schema": ..., "cityjson_lib": ..., "solids": ...}``.

    Each value is ``True`` (passed), ``None`` (check unavailable here) or an error string.
    """
    out: Dict[str, Any] = {}
    schema = find_schema()
    if schema is None:
        out["schema"] = None
    else:
        try:
            import jsonschema

            validator = jsonschema.Draft7Validator(json.loads(schema.read_text()))
            errors = sorted(validator.iter_errors(doc), key=lambda e: list(e.path))
            out["schema"] = True if not errors else f"{errors[0].message} at {list(errors[0].path)}"
        except ImportError:
            out["schema"] = None
    try:
        import cityjson_lib

        try:
            model = cityjson_lib.CityModel.parse_document_bytes(json.dumps(doc).encode())
            summ = model.summary()
            expected = len(doc["CityObjects"])
            out["cityjson_lib"] = (
                True
                if summ.cityobject_count == expected
                else f"parsed {summ.cityobject_count} of {expected} objects"
            )
            model.close()
        except Exception as exc:  # the parser raises its own error types
            out["cityjson_lib"] = f"cityjson-lib: {exc}"
    except ImportError:
        out["cityjson_lib"] = None
    probs = check_solids(doc)
    out["solids"] = True if not probs else "; ".join(probs[:5])
    return out


def write_cityjson(
    doc: Dict[str, Any], path: PathLike, overwrite: bool = False, validate: bool = True
) -> Dict[str, Any]:
    """Validate (own solid checks must pass) and write ``doc`` atomically. Returns the validation dict."""
    report = validate_cityjson(doc) if validate else {}
    if validate and report.get("solids") is not True:
        raise OutputError(f"CityJSON solids failed the checks ({report['solids']}); nothing written")
    try:
        with atomic_path(path, overwrite) as tmp:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(doc, fh, separators=(",", ":"))
    except OSError as exc:
        raise OutputError(f"could not write {path}: {exc.strerror or exc}") from None
    return report
