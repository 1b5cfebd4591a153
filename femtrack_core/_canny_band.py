"""Compiled kernels of :func:`femtrack_core.contours.band_edges`: Canny on runs of pixels of a band.

Private: :func:`~femtrack_core.contours.band_edges` checks every input before
it reaches these functions, which trust their arguments (numba, GIL released).
The steps and their equivalence to scikit-image's Canny are documented there.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def window_seeds(points, height, width, margin):
    """Seeds of the band in window coordinates, and the window.

    ``points`` are the rounded silhouette pixels ``(u, v)``; those outside the
    image are dropped, and of several in one pixel the first is kept. The
    window ``(top, left, bottom, right)`` is their bounding box widened by
    ``margin`` and clipped to the image.
    """
    top, left, bottom, right = height, width, -1, -1
    for j in range(points.shape[0]):
        u, v = points[j, 0], points[j, 1]
        if 0 <= u < width and 0 <= v < height:
            top, bottom = min(top, v), max(bottom, v)
            left, right = min(left, u), max(right, u)
    if bottom < 0:
        empty = np.zeros(0, dtype=np.int32)
        return empty, empty, empty, (0, 0, 0, 0)
    top, left = max(top - margin, 0), max(left - margin, 0)
    bottom, right = min(bottom + margin + 1, height), min(right + margin + 1, width)
    taken = np.zeros((bottom - top, right - left), dtype=np.uint8)
    seed_rows = np.empty(points.shape[0], dtype=np.int32)
    seed_cols = np.empty(points.shape[0], dtype=np.int32)
    seed_index = np.empty(points.shape[0], dtype=np.int32)
    n = 0
    for j in range(points.shape[0]):
        u, v = points[j, 0], points[j, 1]
        if 0 <= u < width and 0 <= v < height and not taken[v - top, u - left]:
            taken[v - top, u - left] = 1
            seed_rows[n], seed_cols[n], seed_index[n] = v - top, u - left, j
            n += 1
    return seed_rows[:n].copy(), seed_cols[:n].copy(), seed_index[:n].copy(), (top, left, bottom, right)


@numba.njit(cache=True, nogil=True)
def band_runs(seed_rows, seed_cols, height, width, band_limit):
    """The band, exactly: pixels with ``d^2 <= band_limit`` from a seed, as runs.

    A pixel is within the band of seed ``(rs, cs)`` iff ``|r - rs| <= reach``
    and ``|c - cs| <= half[|r - rs|]`` (integer square roots of the squared
    limit), so each seed adds one column interval to each of its
    ``2 reach + 1`` rows. The union of the intervals is taken with a
    difference array (+1 at the start, -1 past the end) and a running sum per
    row. Integer arithmetic throughout: the band is exactly
    :func:`silhouette_band`'s ``distance_transform_edt <= band_px``.

    Returns
    -------
    runs : (offsets (H + 1,) int64, starts int32, stops int32)
        Runs ``offsets[r]:offsets[r + 1]`` of row ``r`` cover its band columns
        ``[start, stop)``, in increasing order.
    """
    reach = isqrt(band_limit)
    half = np.empty(reach + 1, dtype=np.int64)
    for d in range(reach + 1):
        half[d] = isqrt(band_limit - d * d)
    cover = np.zeros((height, width + 1), dtype=np.int32)
    # Columns each row's intervals can span: from the seeds' extreme columns
    # per row, within reach rows (a sliding minimum / maximum).
    seed_first = np.full(height, width, dtype=np.int64)
    seed_last = np.full(height, -1, dtype=np.int64)
    for j in range(seed_rows.size):
        rs, cs = seed_rows[j], seed_cols[j]
        seed_first[rs] = min(seed_first[rs], cs)
        seed_last[rs] = max(seed_last[rs], cs)
        for r in range(max(rs - reach, 0), min(rs + reach + 1, height)):
            h = half[abs(r - rs)]
            cover[r, max(cs - h, 0)] += 1
            cover[r, min(cs + h + 1, width)] -= 1
    row_first = np.empty(height, dtype=np.int64)
    row_last = np.empty(height, dtype=np.int64)
    for r in range(height):
        first, last = width, -1
        for rs in range(max(r - reach, 0), min(r + reach + 1, height)):
            first = min(first, seed_first[rs])
            last = max(last, seed_last[rs])
        row_first[r], row_last[r] = max(first - reach, 0), min(last + reach + 1, width)
    return cover_runs(cover, row_first, row_last, height * ((width + 1) // 2))


@numba.njit(cache=True, nogil=True)
def cover_runs(cover, row_first, row_last, capacity):
    """The runs where a difference array's running sum per row is positive (columns ``row_first..row_last``).

    ``cover[r, c]``: how many intervals of row ``r`` start at ``c`` less how
    many end there; overlapping and touching intervals come out merged.
    ``capacity``: at most that many runs.
    """
    height = cover.shape[0]
    offsets = np.zeros(height + 1, dtype=np.int64)
    starts = np.empty(capacity, dtype=np.int32)
    stops = np.empty(capacity, dtype=np.int32)
    n_runs = 0
    for r in range(height):
        offsets[r] = n_runs
        count = 0
        row = cover[r]
        for c in range(row_first[r], row_last[r] + 1):
            step = row[c]
            if step == 0:
                continue
            if count == 0:
                starts[n_runs] = c
            count += step
            if count == 0:
                stops[n_runs] = c
                n_runs += 1
    offsets[height] = n_runs
    return offsets, starts[:n_runs].copy(), stops[:n_runs].copy()


@numba.njit(cache=True, nogil=True)
def isqrt(n):
    """Largest integer whose square is <= ``n`` (n >= 0)."""
    root = int(math.sqrt(n))
    while (root + 1) * (root + 1) <= n:
        root += 1
    while root * root > n:
        root -= 1
    return root


@numba.njit(cache=True, nogil=True)
def nearest_seeds(rows, cols, seed_rows, seed_cols, seed_index, height, width, band_limit):
    """Index of the nearest seed of each band pixel ``(rows[k], cols[k])``.

    First the nearest seed in each column within ``reach`` rows (walking each
    seed's column segment), then, per pixel, the minimum of
    ``(c - q)^2 + d_q^2`` over the columns ``q`` within ``reach``, searched
    outwards from ``c``: exact. Ties (and seeds sharing a pixel): the first
    one in order.
    """
    reach = isqrt(band_limit)
    far = reach + 1
    column_d = np.full((height, width), far, dtype=np.int32)
    column_id = np.empty((height, width), dtype=np.int32)
    for j in range(seed_rows.size):
        rs, cs = seed_rows[j], seed_cols[j]
        for r in range(max(rs - reach, 0), min(rs + reach + 1, height)):
            d = abs(r - rs)
            if d < column_d[r, cs]:
                column_d[r, cs] = d
                column_id[r, cs] = seed_index[j]
    nearest = np.full(rows.size, -1, dtype=np.int64)
    for k in range(rows.size):
        r, c = rows[k], cols[k]
        best = band_limit + 1
        # Outwards from column c, until the column offset alone exceeds the best so far.
        for offset in range(reach + 1):
            if offset * offset > best:
                break
            for q in (c - offset, c + offset):
                if 0 <= q < width and column_d[r, q] < far:
                    d = np.int64(column_d[r, q])
                    d2 = offset * offset + d * d
                    if d2 < best or (d2 == best and column_id[r, q] < nearest[k]):
                        best = d2
                        nearest[k] = column_id[r, q]
    return nearest


@numba.njit(cache=True, nogil=True)
def dilate_runs(runs, radius, extend, width):
    """Union of each row's runs with those of the ``radius`` rows above and
    below, each widened by ``extend`` columns on both sides (clipped to ``width``).

    As :func:`band_runs`: each widened run adds one interval to each of its
    ``2 radius + 1`` rows (a difference array), and a running sum per row
    gives the union, overlapping and touching intervals merged.
    """
    offsets, starts, stops = runs
    height = offsets.size - 1
    cover = np.zeros((height, width + 1), dtype=np.int32)
    row_first = np.full(height, width, dtype=np.int64)
    row_last = np.full(height, -1, dtype=np.int64)
    for r in range(height):
        for i in range(offsets[r], offsets[r + 1]):
            start, stop = max(starts[i] - extend, 0), min(stops[i] + extend, width)
            for q in range(max(r - radius, 0), min(r + radius + 1, height)):
                cover[q, start] += 1
                cover[q, stop] -= 1
                row_first[q] = min(row_first[q], start)
                row_last[q] = max(row_last[q], stop)
    return cover_runs(cover, row_first, row_last, starts.size * (2 * radius + 1) + 1)


@numba.njit(cache=True, nogil=True)
def masked_window(window, lowest, inverse_span, user_mask, band, radius):
    """The [0, 1]-scaled window and the region's indicator (band and mask), zero outside.

    ``(value - lowest) * inverse_span`` clipped to [-0.25, 1.25]: headroom for
    the tails beyond a robust window, while an outlier (a hot pixel) stays a
    bounded step; a negative ``inverse_span`` (``lowest`` the bright end) inverts.

    Both are padded by ``radius`` zero columns on each side for the row
    smoothing; ``region`` (band and mask) is unpadded.
    """
    run_offsets, run_starts, run_stops = band
    height, width = user_mask.shape
    scaled = np.zeros((height, width + 2 * radius), dtype=np.float32)
    weight = np.zeros((height, width + 2 * radius), dtype=np.float32)
    region = np.zeros((height, width), dtype=np.uint8)
    for r in range(height):
        for i in range(run_offsets[r], run_offsets[r + 1]):
            a, b = run_starts[i], run_stops[i]
            inside, values = user_mask[r, a:b], window[r, a:b]
            out_region, out_scaled = region[r, a:b], scaled[r, a + radius:b + radius]
            out_weight = weight[r, a + radius:b + radius]
            for c in range(b - a):  # branch-free
                member = inside[c] != 0
                out_region[c] = member
                out_weight[c] = np.float32(member)
                value = min(max((np.float64(values[c]) - lowest) * inverse_span, -0.25), 1.25)
                out_scaled[c] = np.float32(member) * np.float32(value)
    return scaled, weight, region


@numba.njit(cache=True, nogil=True)
def smooth_runs(scaled, weight, near, reach, taps):
    """Gaussian smoothing normalised over the region, on the ``near`` runs.

    Separable: the rows pass on the ``reach`` runs (``near`` dilated along the
    columns by the kernel radius), the columns pass on the ``near`` runs.
    """
    height = scaled.shape[0]
    radius = (taps.size - 1) // 2
    width = scaled.shape[1] - 2 * radius
    centre = taps[radius]
    # Rows pass (zero outside the window: the padding columns).
    offsets, starts, stops = reach
    rows_image = np.empty((height, width), dtype=np.float32)
    rows_weight = np.empty((height, width), dtype=np.float32)
    for r in range(height):
        for i in range(offsets[r], offsets[r + 1]):
            a, b = starts[i], stops[i]
            out_i, out_w = rows_image[r, a:b], rows_weight[r, a:b]
            # Views at fixed offsets keep the inner loops simple enough to vectorise.
            in_i, in_w = scaled[r, a + radius:b + radius], weight[r, a + radius:b + radius]
            for c in range(b - a):
                out_i[c] = centre * in_i[c]
                out_w[c] = centre * in_w[c]
            for t in range(radius):
                tap = taps[t]
                li, ri = scaled[r, a + t:b + t], scaled[r, a + 2 * radius - t:b + 2 * radius - t]
                lw, rw = weight[r, a + t:b + t], weight[r, a + 2 * radius - t:b + 2 * radius - t]
                for c in range(b - a):
                    out_i[c] += tap * (li[c] + ri[c])
                    out_w[c] += tap * (lw[c] + rw[c])
    # Columns pass (zero outside the window), then the normalisation
    # (scikit-image's "bleed-over" correction).
    offsets, starts, stops = near
    smoothed = np.empty((height, width), dtype=np.float32)
    sum_i = np.empty(width, dtype=np.float32)
    sum_w = np.empty(width, dtype=np.float32)
    eps = np.float32(np.finfo(np.float32).eps)
    for r in range(height):
        for i in range(offsets[r], offsets[r + 1]):
            a, b = starts[i], stops[i]
            acc_i, acc_w = sum_i[:b - a], sum_w[:b - a]
            here_i, here_w = rows_image[r, a:b], rows_weight[r, a:b]
            for c in range(b - a):
                acc_i[c] = centre * here_i[c]
                acc_w[c] = centre * here_w[c]
            for t in range(radius):
                tap = taps[t]
                r1, r2 = r - radius + t, r + radius - t
                if r1 >= 0 and r2 < height:
                    up_i, up_w = rows_image[r1, a:b], rows_weight[r1, a:b]
                    down_i, down_w = rows_image[r2, a:b], rows_weight[r2, a:b]
                    for c in range(b - a):
                        acc_i[c] += tap * (up_i[c] + down_i[c])
                        acc_w[c] += tap * (up_w[c] + down_w[c])
                elif r1 >= 0:
                    up_i, up_w = rows_image[r1, a:b], rows_weight[r1, a:b]
                    for c in range(b - a):
                        acc_i[c] += tap * up_i[c]
                        acc_w[c] += tap * up_w[c]
                elif r2 < height:
                    down_i, down_w = rows_image[r2, a:b], rows_weight[r2, a:b]
                    for c in range(b - a):
                        acc_i[c] += tap * down_i[c]
                        acc_w[c] += tap * down_w[c]
            out = smoothed[r, a:b]
            for c in range(b - a):
                out[c] = acc_i[c] / (acc_w[c] + eps)
    return smoothed


@numba.njit(cache=True, nogil=True)
def sobel_at_border(smoothed, r, c, grad_u, grad_v, magnitude):
    """Sobel gradient of one pixel at the window border, clamping the indices
    (the same as scipy.ndimage's "reflect" mode for a 3-tap filter)."""
    height, width = smoothed.shape
    rm, rp = max(r - 1, 0), min(r + 1, height - 1)
    cm, cp = max(c - 1, 0), min(c + 1, width - 1)
    gu = ((smoothed[rm, cp] - smoothed[rm, cm]) + np.float32(2.0) * (smoothed[r, cp] - smoothed[r, cm])
          + (smoothed[rp, cp] - smoothed[rp, cm]))
    gv = ((smoothed[rp, cm] - smoothed[rm, cm]) + np.float32(2.0) * (smoothed[rp, c] - smoothed[rm, c])
          + (smoothed[rp, cp] - smoothed[rm, cp]))
    grad_u[r, c], grad_v[r, c] = gu, gv
    magnitude[r, c] = math.sqrt(gv * gv + gu * gu)


@numba.njit(cache=True, nogil=True)
def canny_runs(scaled, weight, region, near, reach, taps, low, high):
    """Canny as scikit-image's with ``mask=region``: edge rows, columns, unit gradients."""
    # Step 2: Gaussian smoothing normalised over the region: smooth(image *
    # region) / (smooth(region) + eps), so that pixels outside the band or mask
    # do not pull the intensity near its border (no false edge along a
    # field-of-view boundary), exactly scikit-image's handling of a mask.
    smoothed = smooth_runs(scaled, weight, near, reach, taps)
    grad_u, grad_v, magnitude = gradient_runs(smoothed, near)
    state, candidates = nonmaximum_runs(grad_u, grad_v, magnitude, region, near, low)
    return hysteresis(state, candidates, grad_u, grad_v, magnitude, high)


@numba.njit(cache=True, nogil=True)
def gradient_runs(smoothed, near):
    """Step 3: Sobel gradient (axis 0 = rows = v, axis 1 = columns = u;
    unnormalised, reflecting at the window border like scipy.ndimage.sobel).

    Computed on all of ``near`` (a superset of the region, branch-free so that
    it vectorises); only the region's values are used.
    """
    height, width = smoothed.shape
    run_offsets, run_starts, run_stops = near
    grad_v = np.empty((height, width), dtype=np.float32)
    grad_u = np.empty((height, width), dtype=np.float32)
    magnitude = np.empty((height, width), dtype=np.float32)
    for r in range(height):
        for i in range(run_offsets[r], run_offsets[r + 1]):
            a, b = run_starts[i], run_stops[i]
            if 0 < r < height - 1:
                # Interior: views at fixed offsets, no index clamping.
                lo, hi = max(a, 1), min(b, width - 1)
                n = hi - lo
                up, mid, dn = smoothed[r - 1], smoothed[r], smoothed[r + 1]
                up_l, up_c, up_r = up[lo - 1:hi - 1], up[lo:hi], up[lo + 1:hi + 1]
                mid_l, mid_r = mid[lo - 1:hi - 1], mid[lo + 1:hi + 1]
                dn_l, dn_c, dn_r = dn[lo - 1:hi - 1], dn[lo:hi], dn[lo + 1:hi + 1]
                out_u, out_v, out_m = grad_u[r, lo:hi], grad_v[r, lo:hi], magnitude[r, lo:hi]
                for c in range(n):
                    gu = (up_r[c] - up_l[c]) + np.float32(2.0) * (mid_r[c] - mid_l[c]) + (dn_r[c] - dn_l[c])
                    gv = (dn_l[c] - up_l[c]) + np.float32(2.0) * (dn_c[c] - up_c[c]) + (dn_r[c] - up_r[c])
                    out_u[c], out_v[c] = gu, gv
                    out_m[c] = math.sqrt(gv * gv + gu * gu)
                if a == 0:
                    sobel_at_border(smoothed, r, 0, grad_u, grad_v, magnitude)
                if b == width:
                    sobel_at_border(smoothed, r, width - 1, grad_u, grad_v, magnitude)
            else:
                for c in range(a, b):
                    sobel_at_border(smoothed, r, c, grad_u, grad_v, magnitude)
    return grad_u, grad_v, magnitude


@numba.njit(cache=True, nogil=True)
def nonmaximum_runs(grad_u, grad_v, magnitude, region, near, low):
    """Step 4: the local maxima >= ``low`` (state 1) and their flat indices, row-major."""
    height, width = magnitude.shape
    run_offsets, run_starts, run_stops = near
    # Non-maximum suppression with bilinear interpolation of the
    # magnitude across the edge (scikit-image's _nonmaximum_suppression_bilinear),
    # on the region eroded by one pixel (8-neighbourhood; the window border is
    # outside it): the gradient at the region's border is "infected" by the outside.
    candidates = np.empty(height * width, dtype=np.int64)
    n_candidates = 0
    state = np.zeros((height, width), dtype=np.uint8)  # 1: maximum >= low, 2: edge
    for x in range(1, height - 1):
        for i in range(run_offsets[x], run_offsets[x + 1]):
            for y in range(max(run_starts[i], 1), min(run_stops[i], width - 1)):
                m = magnitude[x, y]
                if not (region[x, y] and m >= low):
                    continue
                if not (region[x - 1, y - 1] and region[x - 1, y] and region[x - 1, y + 1]
                        and region[x, y - 1] and region[x, y + 1]
                        and region[x + 1, y - 1] and region[x + 1, y] and region[x + 1, y + 1]):
                    continue
                gi, gj = grad_v[x, y], grad_u[x, y]
                abs_i, abs_j = abs(gi), abs(gj)
                if (gi <= 0) == (gj <= 0):  # both components of the same sign
                    if abs_i > abs_j:
                        w = abs_j / abs_i
                        n11, n12 = magnitude[x + 1, y], magnitude[x + 1, y + 1]
                        n21, n22 = magnitude[x - 1, y], magnitude[x - 1, y - 1]
                    else:
                        w = abs_i / abs_j
                        n11, n12 = magnitude[x, y + 1], magnitude[x + 1, y + 1]
                        n21, n22 = magnitude[x, y - 1], magnitude[x - 1, y - 1]
                else:
                    if abs_i < abs_j:
                        w = abs_i / abs_j
                        n11, n12 = magnitude[x, y + 1], magnitude[x - 1, y + 1]
                        n21, n22 = magnitude[x, y - 1], magnitude[x + 1, y - 1]
                    else:
                        w = abs_j / abs_i
                        n11, n12 = magnitude[x - 1, y], magnitude[x - 1, y + 1]
                        n21, n22 = magnitude[x + 1, y], magnitude[x + 1, y - 1]
                if n12 * w + n11 * (1.0 - w) <= m and n22 * w + n21 * (1.0 - w) <= m:
                    state[x, y] = 1
                    candidates[n_candidates] = x * width + y
                    n_candidates += 1
    return state, candidates[:n_candidates]


@numba.njit(cache=True, nogil=True)
def hysteresis(state, candidates, grad_u, grad_v, magnitude, high):
    """Step 5: the maxima connected to a strong one; rows, columns and unit gradients."""
    # A flood fill from the strong maxima (>= high) through
    # the weak ones, 8-connected (scikit-image labels the weak maxima and keeps
    # the components containing a strong one: the same set).
    height, width = state.shape
    n_candidates = candidates.size
    stack = np.empty(max(n_candidates, 1), dtype=np.int64)
    for i in range(n_candidates):
        x, y = candidates[i] // width, candidates[i] % width
        if state[x, y] != 1 or np.float64(magnitude[x, y]) < high:
            continue
        state[x, y] = 2
        stack[0] = candidates[i]
        depth = 1
        while depth > 0:
            depth -= 1
            px, py = stack[depth] // width, stack[depth] % width
            # Candidates are >= 1 px inside the window, so their neighbours are in it.
            for qx in range(px - 1, px + 2):
                for qy in range(py - 1, py + 2):
                    if state[qx, qy] == 1:
                        state[qx, qy] = 2
                        stack[depth] = qx * width + qy
                        depth += 1
    # Output in row-major order (the candidates' order) with the unit gradient.
    n_edges = 0
    for i in range(n_candidates):
        if state[candidates[i] // width, candidates[i] % width] == 2:
            n_edges += 1
    rows = np.empty(n_edges, dtype=np.int64)
    cols = np.empty(n_edges, dtype=np.int64)
    directions = np.empty((n_edges, 2), dtype=np.float64)
    k = 0
    for i in range(n_candidates):
        x, y = candidates[i] // width, candidates[i] % width
        if state[x, y] == 2:
            rows[k], cols[k] = x, y
            norm = np.float64(magnitude[x, y])
            directions[k, 0] = grad_u[x, y] / norm
            directions[k, 1] = grad_v[x, y] / norm
            k += 1
    return rows, cols, directions
