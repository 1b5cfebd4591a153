"""Compiled exact nearest-neighbour search of :mod:`femtrack_core.kernels` (private: the callers check the inputs).

Nearest neighbours
------------------
The points are bucketed into a uniform grid of about
:data:`CELLS_PER_POINT` cells per point (a counting sort, no comparisons).
The queries are matched run by run: a run is a maximal stretch of
consecutive queries in one :data:`TILE_PX` square tile (queries in Z order,
as the tracker gives its contour pixels, make every tile one run). For a
run's bounding box ``B``, ``U = min_s maxdist(B, s)`` over the points ``s``
bounds the distance from any query of the run to its nearest point, so only
the points with ``mindist(B, s) <= U`` can be a query's nearest (triangle
inequality): a handful, found in the grid cells within ``U`` of the box
(``U`` shrinks while they are scanned, from a first candidate: the previous
run's best point, or one from the nearest non-empty ring of cells when that
is far). Each query then takes the nearest of those candidates. The margin on
``U`` (relative 1e-9, far above the rounding of the squared distances) keeps
every point that can be a query's computed nearest, ties included, so the
result is the exact nearest point; among points at exactly the same distance
the lowest index wins. A query costs a few distance evaluations instead of a
grid search of its own (about 4x faster on the DRR benchmark's band edges:
~1900 runs of ~3.6 pixels per biplane frame, ~2 candidates each).
"""

from __future__ import annotations

import numba
import numpy as np

#: Grid cells per point of the nearest-neighbour search (2 to 4 are fastest
#: on outlines of 150 to 2000 points matched by 1300 contour pixels).
CELLS_PER_POINT = 2.0

#: Side of the square tiles that group queries into runs, px (4 to 16 are
#: about equally fast on 1024^2 band edges; a power of two, so that the tile
#: of a pixel is computed exactly by a multiplication).
TILE_PX = 8.0


@numba.njit(nogil=True, cache=True)
def grid(pixels):
    """Bucket points (J >= 1, 2) into a uniform square grid (a counting sort).

    Returns ``(u, v, ids, start, u0, v0, scale, nx, ny)``: the points' ``u``,
    ``v`` and original index in cell order (row-major: cell ``(i, j)`` is
    ``j * nx + i``; index order within a cell), cell ``c`` holding positions
    ``start[c]:start[c + 1]``; the grid's corner, cells per pixel and shape.
    """
    count = len(pixels)
    u0, u1 = pixels[:, 0].min(), pixels[:, 0].max()
    v0, v1 = pixels[:, 1].min(), pixels[:, 1].max()
    extent = max(u1 - u0, v1 - v0)
    # About CELLS_PER_POINT * J cells if the outline's box is square.
    scale = np.ceil(np.sqrt(CELLS_PER_POINT * count)) / extent if extent > 0.0 else 1.0
    nx, ny = int((u1 - u0) * scale) + 1, int((v1 - v0) * scale) + 1
    cell = np.empty(count, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for j in range(count):
        i = min(int((pixels[j, 0] - u0) * scale), nx - 1)
        k = min(int((pixels[j, 1] - v0) * scale), ny - 1)
        cell[j] = k * nx + i
        start[cell[j] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    u, v, ids = np.empty(count), np.empty(count), np.empty(count, dtype=np.int64)
    for j in range(count):
        t = fill[cell[j]]
        fill[cell[j]] += 1
        u[t], v[t], ids[t] = pixels[j, 0], pixels[j, 1], j
    return u, v, ids, start, u0, v0, scale, nx, ny


@numba.njit(nogil=True, cache=True)
def _ring_candidate(grid, qu, qv, best, best_d2):
    """A point of the first non-empty ring of cells around the query's cell (or ``best`` if nearer)."""
    u, v, ids, start, u0, v0, scale, nx, ny = grid
    ci = int(min(max((qu - u0) * scale, 0.0), nx - 1.0))
    cj = int(min(max((qv - v0) * scale, 0.0), ny - 1.0))
    for ring in range(max(nx, ny)):
        if ring * ring >= best_d2 * scale * scale:
            break  # this ring lies beyond the current candidate
        found = False
        for row in range(max(cj - ring, 0), min(cj + ring, ny - 1) + 1):
            edge_row = row == cj - ring or row == cj + ring
            step = 1 if edge_row else 2 * ring
            column = ci - ring
            while column <= ci + ring:
                if 0 <= column < nx:
                    for t in range(start[row * nx + column], start[row * nx + column + 1]):
                        d2 = (u[t] - qu) ** 2 + (v[t] - qv) ** 2
                        if d2 < best_d2:
                            best, best_d2 = t, d2
                        found = True
                column += step
        if found:
            break
    return best, best_d2


# Inlined at the Numba level: a call per run would cost a good part of the search.
@numba.njit(nogil=True, cache=True, inline="always")
def _cell_range(low, high, origin, scale, n):
    """First and last of ``n`` grid cells overlapping ``[low, high]`` (clamped to the grid)."""
    first = int(min(max((low - origin) * scale, 0.0), n - 1.0))
    last = int(min(max((high - origin) * scale, 0.0), n - 1.0))
    return first, last


@numba.njit(nogil=True, cache=True, inline="always")
def _padded(limit):
    """Squared bound ``limit`` with the margin that keeps ties and rounding inside (see the module notes)."""
    return limit * (1.0 + 1e-9) + 1e-18


@numba.njit(nogil=True, cache=True)
def runs(queries):
    """The runs of ``queries`` (module notes): ``starts`` (R + 1,), run ``r`` being
    ``queries[starts[r]:starts[r + 1]]``, and their bounding boxes (R, 4) ``(u_min, u_max, v_min, v_max)``.

    They depend on the queries only: computed once for a whole population.
    """
    inverse = 1.0 / TILE_PX
    starts = np.empty(len(queries) + 1, dtype=np.int64)
    boxes = np.empty((len(queries), 4))
    n, first = 0, 0
    while first < len(queries):
        tile_u, tile_v = np.floor(queries[first, 0] * inverse), np.floor(queries[first, 1] * inverse)
        low_u = high_u = queries[first, 0]
        low_v = high_v = queries[first, 1]
        last = first + 1
        while (last < len(queries) and np.floor(queries[last, 0] * inverse) == tile_u
               and np.floor(queries[last, 1] * inverse) == tile_v):
            low_u, high_u = min(low_u, queries[last, 0]), max(high_u, queries[last, 0])
            low_v, high_v = min(low_v, queries[last, 1]), max(high_v, queries[last, 1])
            last += 1
        starts[n] = first
        boxes[n, 0], boxes[n, 1], boxes[n, 2], boxes[n, 3] = low_u, high_u, low_v, high_v
        n += 1
        first = last
    starts[n] = len(queries)
    return starts[:n + 1].copy(), boxes[:n].copy()


@numba.njit(nogil=True, cache=True)
def match(grid, queries, runs, nearest):
    """Original index of each query's nearest grid point, into ``nearest`` (K,), run by run (module notes).

    ``runs``: :func:`runs` of ``queries``.
    """
    u, v, ids, start, u0, v0, scale, nx, ny = grid
    starts, boxes = runs
    candidates = np.empty(len(u), dtype=np.int64)
    # The run's candidates in increasing original index, so that the first
    # strict minimum is the lowest index among equally near points.
    near_u, near_v, near_id = np.empty(len(u)), np.empty(len(u)), np.empty(len(u), dtype=np.int64)
    guess = 0
    for run in range(len(boxes)):
        first, last = starts[run], starts[run + 1]
        low_u, high_u, low_v, high_v = boxes[run, 0], boxes[run, 1], boxes[run, 2], boxes[run, 3]
        # U^2 from the first candidate; from the ring of cells around the box if that is far.
        limit = max(u[guess] - low_u, high_u - u[guess]) ** 2 + max(v[guess] - low_v, high_v - v[guess]) ** 2
        if limit * scale * scale > 4.0:
            centre_u, centre_v = 0.5 * (low_u + high_u), 0.5 * (low_v + high_v)
            guess, _ = _ring_candidate(grid, centre_u, centre_v, guess,
                                       (u[guess] - centre_u) ** 2 + (v[guess] - centre_v) ** 2)
            limit = max(u[guess] - low_u, high_u - u[guess]) ** 2 + max(v[guess] - low_v, high_v - v[guess]) ** 2
        padded = _padded(limit)
        reach = np.sqrt(padded) + 1e-9
        first_u, last_u = _cell_range(low_u - reach, high_u + reach, u0, scale, nx)
        first_v, last_v = _cell_range(low_v - reach, high_v + reach, v0, scale, ny)
        n = 0
        for row in range(first_v, last_v + 1):
            for t in range(start[row * nx + first_u], start[row * nx + last_u + 1]):
                candidates[n] = t
                # Branch-free append of the points within the current bound.
                n += (max(low_u - u[t], u[t] - high_u, 0.0) ** 2
                      + max(low_v - v[t], v[t] - high_v, 0.0) ** 2) <= padded
                farthest = max(u[t] - low_u, high_u - u[t]) ** 2 + max(v[t] - low_v, high_v - v[t]) ** 2
                if farthest < limit:
                    limit, guess = farthest, t
                    padded = _padded(limit)
        kept = 0
        for i in range(n):
            t = candidates[i]
            if max(low_u - u[t], u[t] - high_u, 0.0) ** 2 + max(low_v - v[t], v[t] - high_v, 0.0) ** 2 <= padded:
                position = kept
                while position > 0 and near_id[position - 1] > ids[t]:
                    near_u[position], near_v[position] = near_u[position - 1], near_v[position - 1]
                    near_id[position] = near_id[position - 1]
                    position -= 1
                near_u[position], near_v[position], near_id[position] = u[t], v[t], ids[t]
                kept += 1
        for k in range(first, last):
            # The same squared distances as a search of all points would compare.
            best, best_d2 = near_id[0], (near_u[0] - queries[k, 0]) ** 2 + (near_v[0] - queries[k, 1]) ** 2
            for i in range(1, kept):
                d2 = (near_u[i] - queries[k, 0]) ** 2 + (near_v[i] - queries[k, 1]) ** 2
                if d2 < best_d2:
                    best, best_d2 = near_id[i], d2
            nearest[k] = best


@numba.njit(nogil=True, cache=True)
def nearest_neighbours(points, queries):
    """Kernel of :func:`nearest_neighbours` (``points`` non-empty)."""
    nearest = np.empty(len(queries), dtype=np.int64)
    match(grid(points), queries, runs(queries), nearest)
    return nearest
