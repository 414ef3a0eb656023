"""Terraced rows: blocks of attached houses along the streets, back gardens between the rows.

The common low-rise form of many European and British cities (and of the Rotterdam pan chip in the
project's real samples), which the lot-by-lot styles never make: houses 4.5-7 m wide and 8-12 m deep, side
by side with no gap, in two rows per block, each row facing its street at one setback; a row shares its
roof (gabled, ridge parallel to the street, dark or tiled; or a flat roof of a three- or four-storey row)
and its height (house to house within about half a metre). Every house is its own building in the truth,
as cadastres (e.g. the Dutch BAG) and OpenStreetMap record them. The gardens get trees from the caller.

Lengths are in scene pixels in the block's grid frame unless a name says ``_m``.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from .spec import StyleParams

Rect = Tuple[float, float, float, float]


def row_cuts(x0: float, x1: float, width_px: Tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """House boundaries along a row from ``x0`` to ``x1``: widths drawn in ``width_px``, the last house
    taking the rest (a row ends at the block's corner)."""
    cuts = [x0]
    while x1 - cuts[-1] > 1.5 * width_px[1]:
        cuts.append(cuts[-1] + float(rng.uniform(*width_px)))
    cuts.append(x1)
    return np.asarray(cuts)


def terrace_block(
    rng: np.random.Generator,
    block: Rect,
    p: StyleParams,
    px: float,
    palette,
    rot: np.ndarray,
    pts: List[Tuple[float, float]],
    next_id: int,
) -> Tuple[List, List[Rect]]:
    """The houses of one block (grid frame ``block``): ``(pending buildings, their boxes)``.

    Points are appended to ``pts`` as :func:`mlsbrn_geo.synthetic.layout._place` expects them (ring, then
    for a gabled roof the ridge and the two roof planes)."""
    from .layout import _ROOF_FAMILIES, LayoutBuilding, _jitter_rgb, _Pending

    bx0, by0, bx1, by1 = block
    depth_block = by1 - by0
    pending: List = []
    boxes: List[Rect] = []
    # two rows (front to the upper and to the lower street) where the block is deep enough, else one
    rows = [("top", by0), ("bottom", by1)] if depth_block > 2 * 14 * px else [("top", by0)]
    for side, street_y in rows:
        setback = float(rng.uniform(0.0, 4.0)) * px
        depth = float(rng.uniform(8.0, 12.0)) * px
        depth = min(depth, depth_block / len(rows) - setback - 1.0 * px)
        if depth < 5.0 * px:
            continue
        y0, y1 = (street_y + setback, street_y + setback + depth)
        if side == "bottom":
            y0, y1 = street_y - setback - depth, street_y - setback
        flat = rng.random() >= p.gable
        row_h = float(rng.uniform(9.0, 14.0) if flat else rng.uniform(6.0, 11.0))
        family = ("tar", "dark", "concrete") if flat else ("dark", "tile", "brown", "dark")
        row_rgb = _ROOF_FAMILIES[family[int(rng.integers(len(family)))]][0]
        facade, glass = palette.facade(rng)
        # a gabled row: ridge along the row, planes toward the street and the garden (scene-px directions)
        dirs = [] if flat else [rot @ np.array([0.0, -1.0]), rot @ np.array([0.0, 1.0])]
        cuts = row_cuts(bx0, bx1, (p.lot_m[0] * px, p.lot_m[1] * px), rng)
        for xa, xb in zip(cuts[:-1], cuts[1:]):
            if rng.random() > p.occupancy:
                continue  # a gap in the row (a passage, a demolished house)
            ring = [(xa, y0), (xb, y0), (xb, y1), (xa, y1)]
            n0 = len(pts)
            pts.extend(ring)
            if not flat:  # ridge (2 points), then the two plane quads
                ym = (y0 + y1) / 2
                pts.extend([(xa, ym), (xb, ym), (xa, y0), (xb, y0), (xb, ym), (xa, ym)])
                pts.extend([(xa, ym), (xb, ym), (xb, y1), (xa, y1)])
            bld = LayoutBuilding(
                id=next_id + len(pending),
                rings=[],
                height_m=row_h + float(rng.uniform(-0.5, 0.5)),
                style="terraced",
                shape="rect",
                roof_type="flat" if flat else "gable",
                ridge_axis=None,
                roof_rgb=_jitter_rgb(rng, row_rgb, 0.04),
                facade_rgb=facade,
                floor_m=float(rng.uniform(2.8, 3.3)),
                glass=glass,
            )
            pending.append(_Pending(bld, n0, [4], dirs, []))
            boxes.append((xa, min(y0, y1), xb, max(y0, y1)))
    return pending, boxes
