"""Compiled rasteriser of :func:`femtrack_core.silhouette.outer_contour_edges`: which pixels a projected mesh covers.

Private: the caller checks its inputs. Scanline fill of each projected
triangle into a boolean grid (pixel centres), GIL released.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def covered(corners, top, left, height, width):
    """Pixels ``(row - top, col - left)`` whose centre lies in a projected triangle.

    ``corners`` (F, 3, 2) are the triangles' projected ``(u, v)``; the grid
    is ``height`` x ``width`` pixels from ``(top, left)``.
    """
    grid = np.zeros((height, width), dtype=np.uint8)
    for f in range(corners.shape[0]):
        u0, v0 = corners[f, 0, 0] - left, corners[f, 0, 1] - top
        u1, v1 = corners[f, 1, 0] - left, corners[f, 1, 1] - top
        u2, v2 = corners[f, 2, 0] - left, corners[f, 2, 1] - top
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        if area == 0.0:
            continue
        row_lo = max(int(np.ceil(min(v0, min(v1, v2)))), 0)
        row_hi = min(int(np.floor(max(v0, max(v1, v2)))), height - 1)
        for r in range(row_lo, row_hi + 1):
            # The triangle's span on this row: intersect the row with its three edges.
            lo, hi = np.inf, -np.inf
            for (ua, va, ub, vb) in ((u0, v0, u1, v1), (u1, v1, u2, v2), (u2, v2, u0, v0)):
                if (va <= r <= vb) or (vb <= r <= va):
                    if va == vb:
                        lo, hi = min(lo, min(ua, ub)), max(hi, max(ua, ub))
                    else:
                        u = ua + (r - va) * (ub - ua) / (vb - va)
                        lo, hi = min(lo, u), max(hi, u)
            c_lo, c_hi = max(int(np.ceil(lo)), 0), min(int(np.floor(hi)), width - 1)
            for c in range(c_lo, c_hi + 1):
                grid[r, c] = 1
    return grid
