"""Compiled kernels of :mod:`femtrack_core.silhouette` (private: the caller checks its inputs; GIL released).

* :func:`facing`: which faces of posed meshes face a source
  (:func:`~femtrack_core.silhouette.contour_edge_mask`), in the arithmetic
  of :func:`~femtrack_core.silhouette.face_normals` and a dot product in
  order, so the same bits as NumPy's.
* :func:`covered`: which probe pixels a projected mesh covers
  (:func:`~femtrack_core.silhouette.outer_contour_edges`). Each projected
  triangle is scan-converted row by row into the column span of pixel
  centres it covers, and only the probes on those rows are tested against
  the span (no grid of the whole projection is filled).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def facing(vertices, faces, source):
    """(P, F) bool: face ``f`` of mesh ``p`` (``vertices`` (P, V, 3)) turned towards ``source`` (3,).

    ``n . (v0 - source) < 0`` with ``n = (v1 - v0) x (v2 - v0)``.
    """
    result = np.empty((vertices.shape[0], faces.shape[0]), dtype=np.bool_)
    for p in range(vertices.shape[0]):
        mesh = vertices[p]
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            ax, ay, az = mesh[a, 0], mesh[a, 1], mesh[a, 2]
            e1x, e1y, e1z = mesh[b, 0] - ax, mesh[b, 1] - ay, mesh[b, 2] - az
            e2x, e2y, e2z = mesh[c, 0] - ax, mesh[c, 1] - ay, mesh[c, 2] - az
            nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
            result[p, f] = nx * (ax - source[0]) + ny * (ay - source[1]) + nz * (az - source[2]) < 0.0
    return result


@numba.njit(cache=True, nogil=True)
def covered(corners, top, left, height, width, rows, cols):
    """1 for each probe pixel ``(rows[k], cols[k])`` whose centre lies in a projected triangle, else 0.

    ``corners`` (F, 3, 2) are the triangles' projected ``(u, v)``; the
    probes are in the coordinates of the ``height`` x ``width`` grid of
    pixels from ``(top, left)``, inside it. A pixel centre on a triangle's
    border is covered.
    """
    # The probes grouped by row (a counting sort), so that a triangle's row finds its probes at once.
    start = np.zeros(height + 1, dtype=np.int64)
    for k in range(len(rows)):
        start[rows[k] + 1] += 1
    for r in range(height):
        start[r + 1] += start[r]
    fill = start[:-1].copy()
    order = np.empty(len(rows), dtype=np.int64)
    for k in range(len(rows)):
        order[fill[rows[k]]] = k
        fill[rows[k]] += 1
    hit = np.zeros(len(rows), dtype=np.uint8)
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
            if start[r] == start[r + 1]:
                continue
            # The triangle's span on this row: intersect the row with its three edges.
            lo, hi = np.inf, -np.inf
            for (ua, va, ub, vb) in ((u0, v0, u1, v1), (u1, v1, u2, v2), (u2, v2, u0, v0)):
                if (va <= r <= vb) or (vb <= r <= va):
                    if va == vb:
                        lo, hi = min(lo, min(ua, ub)), max(hi, max(ua, ub))
                    else:
                        u = ua + (r - va) * (ub - ua) / (vb - va)
                        lo, hi = min(lo, u), max(hi, u)
            if not lo <= hi:
                continue
            c_lo, c_hi = max(int(np.ceil(lo)), 0), min(int(np.floor(hi)), width - 1)
            for t in range(start[r], start[r + 1]):
                c = cols[order[t]]
                if c_lo <= c <= c_hi:
                    hit[order[t]] = 1
    return hit
