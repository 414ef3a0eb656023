"""Seamless procedural noise on global pixel coordinates.

Values depend only on the global pixel position and a key, never on the window asked for, so a large
scene rendered block by block has no seams. Lattice values come from an integer hash; they are
interpolated bilinearly with ``cv2.resize`` on an aligned crop (exact, fast).
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def _hash01(ix: np.ndarray, iy: np.ndarray, key: int) -> np.ndarray:
    """Uniform [0, 1) floats from integer lattice coordinates (splitmix64 of the packed coordinates)."""
    with np.errstate(over="ignore"):
        x = (ix.astype(np.int64).astype(np.uint64) & np.uint64(0xFFFFFFFF)) | (
            (iy.astype(np.int64).astype(np.uint64) & np.uint64(0xFFFFFFFF)) << np.uint64(32)
        )
        x = x ^ (np.uint64(key & 0xFFFFFFFFFFFFFFFF) * _M1)
        x = x + _M1
        x = (x ^ (x >> np.uint64(30))) * _M2
        x = (x ^ (x >> np.uint64(27))) * _M3
        x = x ^ (x >> np.uint64(31))
    return ((x >> np.uint64(40)).astype(np.float64) / float(1 << 24)).astype(np.float32)


def value_noise(
    window: Tuple[int, int, int, int], cell_px: int, key: int, scratch: Optional[np.ndarray] = None
) -> np.ndarray:
    """Bilinear value noise in [0, 1), float32 ``[h, w]``, for ``window = (row0, col0, h, w)``.

    The lattice point ``(i, j)`` sits at global pixel coordinates ``(i * cell_px, j * cell_px)``; a
    pixel's value is interpolated at its centre. ``cell_px`` is rounded up to an even number.
    ``scratch``: optional C-contiguous float32 buffer for the upsampled lattice (used where it is large
    enough); the result is then a view into it.
    """
    r0, c0, h, w = (int(v) for v in window)
    s = max(2, int(cell_px) + (int(cell_px) & 1))
    half = s // 2
    # lattice crop: resize maps output x to lattice k0 + (x + 0.5) / s - 0.5 == (c + 0.5) / s
    # for c = s * k0 - half + x, so the output starting at column c0 is offset c0 - s*k0 + half.
    kx0 = (c0 + half) // s - 1
    ky0 = (r0 + half) // s - 1
    nx = (c0 + w + half) // s - kx0 + 2
    ny = (r0 + h + half) // s - ky0 + 2
    ix, iy = np.meshgrid(np.arange(kx0, kx0 + nx), np.arange(ky0, ky0 + ny))
    lattice = _hash01(ix, iy, key)
    dst = None
    if (
        scratch is not None
        and scratch.dtype == np.float32
        and scratch.flags.c_contiguous
        and scratch.size >= nx * s * ny * s
    ):
        dst = scratch.reshape(-1)[: nx * s * ny * s].reshape(ny * s, nx * s)
    up = cv2.resize(lattice, (nx * s, ny * s), dst=dst, interpolation=cv2.INTER_LINEAR)
    ox = c0 - s * kx0 + half
    oy = r0 - s * ky0 + half
    return up[oy : oy + h, ox : ox + w]


def fractal_noise(
    window: Tuple[int, int, int, int],
    cell_px: float,
    key: int,
    octaves: int = 3,
    weights: Sequence[float] = (),
    scratch: Optional[np.ndarray] = None,
    out: Optional[np.ndarray] = None,
    tmp: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Sum of value-noise octaves (cell sizes halving), normalised to roughly [0, 1], float32.

    Optional buffers: ``scratch`` (float32, any size) for the upsampled octaves (see
    :func:`value_noise`), ``out`` for the result and ``tmp`` for a weighted octave (float32 ``[h, w]``);
    otherwise new arrays."""
    ws = list(weights) or [0.5**i for i in range(octaves)]
    acc: Optional[np.ndarray] = None
    total = 0.0
    for i, wgt in enumerate(ws):  # in place: the same float32 operations, fewer full-size buffers
        cell = max(2, int(round(cell_px / (2**i))))
        n = value_noise(window, cell, key * 7919 + i, scratch)
        if acc is None:
            acc = np.multiply(n, wgt, out=out)
        else:
            tmp = np.multiply(n, wgt, out=tmp)
            acc += tmp
        total += wgt
    assert acc is not None
    acc /= np.float32(total)
    return acc
