"""Contours in images: edges of X-ray images and outlines of binary masks.

All functions return pixel coordinates ``(u, v)`` = (column, row), the order
:meth:`femtrack_core.geometry.XRayView.back_project` takes.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage
from skimage import feature, measure

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.geometry import XRayView


def extract_edges(image, *, sigma: float = 2.0, low_threshold: float | None = None,
                  high_threshold: float | None = None, mask=None) -> np.ndarray:
    """Edge pixels of a whole image (or a masked part of it) by scikit-image's Canny.

    The general-purpose edge detector, and the reference :func:`band_edges`
    (the tracker's compiled, band-limited one) is tested against.

    Parameters
    ----------
    image : (H, W) array
        Grey image (any numeric dtype; scaled to [0, 1] internally, so the
        thresholds are fractions of the full range of the gradient magnitude).
    sigma : float, px
        Gaussian smoothing before the gradient; larger suppresses noise and
        fine trabecular texture.
    low_threshold, high_threshold : float, optional
        Hysteresis thresholds on the smoothed gradient magnitude of the
        [0, 1]-scaled image; ``None`` uses scikit-image's defaults (10 % and
        20 % of the dtype range).
    mask : (H, W) bool, optional
        Region of interest: edges outside it are discarded (e.g. outside the
        circular field of view, or far from the predicted silhouette).

    Returns
    -------
    pixels : (K, 2) float
        ``(u, v)`` of the edge pixels, in row-major order.
    """
    image = as_array("image", image, (None, None))
    if image.size == 0:
        raise ValueError("image: expected a non-empty image, got size 0")
    sigma = positive("sigma", sigma)
    span = float(image.max() - image.min())
    scaled = (image - image.min()) / span if span > 0 else np.zeros_like(image)
    top, left = 0, 0
    if mask is not None:
        mask = _as_mask(mask, image.shape)
        if not np.any(mask):
            return np.zeros((0, 2))
        # Edge detection only on the mask's bounding box (plus the smoothing
        # kernel's reach): the result inside the mask is the same, much cheaper.
        rows, cols = np.nonzero(mask)
        pad = int(np.ceil(4 * sigma)) + 1
        top, left = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
        bottom, right = min(rows.max() + pad + 1, image.shape[0]), min(cols.max() + pad + 1, image.shape[1])
        scaled, mask = scaled[top:bottom, left:right], mask[top:bottom, left:right]
    edges = feature.canny(scaled, sigma=sigma, low_threshold=low_threshold,
                          high_threshold=high_threshold, mask=mask)
    rows, cols = np.nonzero(edges)
    return np.column_stack([cols + left, rows + top]).astype(float)


def silhouette_band(silhouette_pixels, image_shape, band_px: float) -> np.ndarray:
    """Region of interest: pixels within ``band_px`` of a predicted silhouette.

    Restricting edge detection to this band keeps the edges of the
    overlapping tibia, patella and soft tissue away from the cost, and makes
    the edge detection cheaper (see :func:`extract_edges`).

    Parameters
    ----------
    silhouette_pixels : (J, 2) float
        Predicted silhouette ``(u, v)`` (e.g. the previous frame's pose).
    image_shape : (2,) int
        ``(H, W)`` of the image.
    band_px : float, px
        Half-width of the band.

    Returns
    -------
    mask : (H, W) bool
    """
    silhouette_pixels = as_array("silhouette_pixels", silhouette_pixels, (None, 2))
    band_px = positive("band_px", band_px)
    height, width = (int(n) for n in image_shape)
    mask = np.zeros((height, width), dtype=bool)
    points = np.round(silhouette_pixels).astype(int)
    inside = (points[:, 0] >= 0) & (points[:, 0] < width) & (points[:, 1] >= 0) & (points[:, 1] < height)
    if not np.any(inside):
        return mask
    mask[points[inside, 1], points[inside, 0]] = True
    # Only the bounding box of the band needs a distance transform.
    top, left = np.maximum(points[inside].min(axis=0)[::-1] - int(np.ceil(band_px)) - 1, 0)
    bottom, right = np.minimum(points[inside].max(axis=0)[::-1] + int(np.ceil(band_px)) + 2, (height, width))
    window = mask[top:bottom, left:right]
    mask[top:bottom, left:right] = ndimage.distance_transform_edt(~window) <= band_px
    return mask


def mask_outline(mask, *, spacing_px: float = 1.0) -> np.ndarray:
    """Sub-pixel outline of a binary (or anti-aliased [0, 1]) mask.

    The outline is the 0.5 iso-line by marching squares, resampled at about
    ``spacing_px`` so that it has roughly one point per pixel of boundary, as
    edge pixels would.

    Parameters
    ----------
    mask : (H, W) bool or float
    spacing_px : float, px
        Distance between consecutive outline points.

    Returns
    -------
    pixels : (K, 2) float
        ``(u, v)`` outline points of all closed and open outline pieces.
    """
    mask = as_array("mask", mask, (None, None))
    spacing_px = positive("spacing_px", spacing_px)
    pieces = []
    for line in measure.find_contours(mask, 0.5):
        steps = np.linalg.norm(np.diff(line, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(steps)])
        if arc[-1] <= 0:
            continue
        samples = np.arange(0.0, arc[-1], spacing_px)
        rows = np.interp(samples, arc, line[:, 0])
        cols = np.interp(samples, arc, line[:, 1])
        pieces.append(np.column_stack([cols, rows]))
    return np.concatenate(pieces) if pieces else np.zeros((0, 2))


def render_mask(vertices, faces, view: XRayView, *, supersample: int = 4) -> np.ndarray:
    """Coverage of a mesh's projection on the detector (a silhouette-only image).

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World vertex positions.
    faces : (F, 3) int
    view : XRayView
    supersample : int
        Rasterise at ``supersample`` times the resolution and average, so that
        the 0.5 level of the result is the outline to a fraction of a pixel.

    Returns
    -------
    coverage : (H, W) float
        Fraction of each pixel covered by the projected mesh, in [0, 1].
    """
    vertices = as_array("vertices", vertices, (None, 3))
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {faces.shape}")
    if not isinstance(view, XRayView):
        raise ValueError(f"view: expected XRayView, got {type(view).__name__}")
    supersample = positive_int("supersample", supersample)
    width, height = view.image_size
    # Pixel centre (u, v) covers [u - 0.5, u + 0.5]; PIL's pixel x covers [x, x + 1].
    corners = (view.project(vertices) + 0.5) * supersample
    canvas = Image.new("L", (width * supersample, height * supersample), 0)
    draw = ImageDraw.Draw(canvas)
    for triangle in corners[faces]:
        draw.polygon([tuple(point) for point in triangle], fill=255)
    fine = np.asarray(canvas, dtype=float) / 255.0
    return fine.reshape(height, supersample, width, supersample).mean(axis=(1, 3))


def _as_mask(mask, shape) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise ValueError(f"mask: expected shape {shape} (the image's), got {mask.shape}")
    return mask.astype(bool)



# ------------------------------------------------------------------ band edges
#: Image dtypes the numba kernels read directly (others are converted to float64).
_KERNEL_DTYPES = (np.uint8, np.uint16, np.int16, np.int32, np.float32, np.float64)


def band_edges(image, silhouette_pixels, silhouette_normals=None, *, band_px: float = 25.0,
               sigma: float = 2.0, low_threshold: float = 0.02, high_threshold: float = 0.05,
               min_cosine: float | None = None, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Canny edges within a band around a predicted silhouette, fast (numba, GIL released).

    Without the polarity test, the same edge pixels as ``extract_edges(image,
    sigma=sigma, low_threshold=low_threshold, high_threshold=high_threshold,
    mask=silhouette_band(silhouette_pixels, image.shape, band_px) & mask)``
    (scikit-image's Canny with its mask handling) up to float32 rounding, at a
    fraction of the cost: the work is done only on the pixels of the band (plus
    the smoothing kernel's reach), in compiled code that releases the GIL, so
    that the two views of a frame can be processed in two threads at once.
    The band is exact (integer squared distances), not an approximation.

    Steps: (1) band = the pixels within ``band_px`` of the predicted silhouette
    pixels (each rounded to the nearest pixel; those outside the image are
    ignored, as in :func:`silhouette_band`), as the union of the seeds' disks
    row by row; region = band and ``mask``. (2) Gaussian smoothing of the
    [0, 1]-scaled image normalised over the region (pixels outside it do not
    bleed in), as :func:`skimage.feature.canny` smooths with a mask. (3) Sobel
    gradient (unnormalised, as scikit-image's). (4) Non-maximum suppression
    with bilinear interpolation across the edge, on the region eroded by one
    pixel. (5) Hysteresis: maxima >= ``low_threshold`` 8-connected to one >=
    ``high_threshold``. (6) Optional polarity test, with the exact nearest
    silhouette pixel of each edge pixel.

    Parameters
    ----------
    image : (H, W) array
        Grey image, bones bright (any real dtype). Scaled to [0, 1] by its
        minimum and maximum over the whole image (as :func:`extract_edges`), so
        the thresholds are in units of that range.
    silhouette_pixels : (J, 2) float, px
        Predicted silhouette ``(u, v)`` = (column, row), e.g. the projected
        contour of the model at the previous frame's pose, about one point per
        pixel of outline.
    silhouette_normals : (J, 2) float, optional
        Outward 2D normals ``(n_u, n_v)`` of the predicted outline at those
        points (normalised here; zero-length ones are an error). Only used by
        the polarity test.
    band_px : float, px
        Half-width of the band: pixels within this Euclidean distance of a
        (rounded) silhouette pixel are searched.
    sigma : float, px
        Standard deviation of the Gaussian smoothing (kernel truncated at
        ``4 sigma``, as ``scipy.ndimage.gaussian_filter``).
    low_threshold, high_threshold : float
        Hysteresis thresholds, ``0 <= low <= high``, on the Sobel gradient
        magnitude of the smoothed [0, 1]-scaled image. As in scikit-image the
        Sobel operator is not normalised: a smoothed step of height ``h`` and
        slope ``s`` per pixel has a magnitude of about ``8 s``.
    min_cosine : float, optional
        Polarity test, in (-1, 1); needs ``silhouette_normals``. An edge pixel
        is kept only if its gradient ``g`` satisfies ``g . (-n) > min_cosine |g|``,
        ``n`` being the normal of its nearest (rounded) silhouette pixel: the
        intensity must increase inwards (bones bright). This drops the inner
        edge of the cortical shell and edges of other bones crossing the
        outline. Applied after hysteresis (as in :func:`extract_edges`), so the
        pixels tested are exactly Canny's. ``None``: no polarity test.
    mask : (H, W) bool, optional
        Further region of interest (e.g. the circular field of view); pixels
        outside it are neither returned nor used for smoothing.

    Returns
    -------
    pixels : (K, 2) float, px
        ``(u, v)`` of the edge pixels (integer values), in row-major order;
        ``(0, 2)`` if the band is empty (the silhouette entirely outside the
        image) or the image is flat.
    directions : (K, 2) float
        Unit gradient ``(du, dv)`` of the smoothed image at each pixel: the
        direction of increasing intensity (into the bone across its outline).

    Raises
    ------
    ValueError
        On a bad shape or dtype, NaN or infinite input, or a parameter out of
        range; the message names the argument.

    Notes
    -----
    The first call for an image dtype compiles the kernels (cached on disk
    afterwards). The computation is in float32 (scikit-image's in float64 for
    the float64 image :func:`extract_edges` passes), so a pixel whose
    magnitude ties with a threshold or a neighbour's to ~1e-7 may differ.
    Time (2 GHz AMD EPYC, one core): ~4 ms per 1024 x 1024 DRR with a femur
    band (outline ~400 x 500 px, ``band_px`` 25), ~4.5 ms with the polarity
    test, versus ~38 ms for :func:`silhouette_band` + :func:`extract_edges`
    and ~130 ms with :func:`polarity_reference` as well. About 95 % of it
    runs without the GIL.
    """
    # Input checks at the boundary: nothing may reach the kernels as NaN.
    image = _as_kernel_image(image)
    silhouette_pixels = as_array("silhouette_pixels", silhouette_pixels, (None, 2))
    band_px = positive("band_px", band_px)
    sigma = positive("sigma", sigma)
    low_threshold, high_threshold = _thresholds(low_threshold, high_threshold)
    normals = None
    if silhouette_normals is not None:
        normals = as_array("silhouette_normals", silhouette_normals, (len(silhouette_pixels), 2))
        lengths = np.linalg.norm(normals, axis=1)
        if np.any(lengths < 1e-12):
            raise ValueError(f"silhouette_normals: expected non-zero normals, got "
                             f"{int(np.count_nonzero(lengths < 1e-12))} of zero length")
        normals = normals / lengths[:, None]
    if min_cosine is not None:
        min_cosine = float(min_cosine)
        if not -1.0 < min_cosine < 1.0:
            raise ValueError(f"min_cosine: expected a number in (-1, 1) or None, got {min_cosine!r}")
        if normals is None:
            raise ValueError("min_cosine: the polarity test needs silhouette_normals, got None")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != image.shape:
            raise ValueError(f"mask: expected shape {image.shape} (the image's), got {mask.shape}")
    # NaN propagates through min and max, and infinities show in them.
    lowest, highest = float(image.min()), float(image.max())
    if not (math.isfinite(lowest) and math.isfinite(highest)):
        raise ValueError(f"image: expected finite values, got "
                         f"{int(np.count_nonzero(~np.isfinite(image)))} NaN or infinite pixels")
    empty = np.zeros((0, 2)), np.zeros((0, 2))
    if highest <= lowest:
        return empty  # a flat image has no gradient

    # A band wider than the image diagonal is the whole image (and its square must not overflow).
    band_px = min(band_px, math.hypot(*image.shape) + 2.0)
    # Step 1, the band. Seeds: the silhouette pixels rounded, those inside the
    # image (as silhouette_band), one per pixel. Window: the band's bounding
    # box plus two pixels (every band pixel's 3 x 3 neighbourhood is inside,
    # or the image border is its edge).
    height, width = image.shape
    margin = int(math.ceil(band_px)) + 2
    seed_rows, seed_cols, seed_index, (top, left, bottom, right) = _window_seeds(
        np.round(silhouette_pixels).astype(np.int64), height, width, margin)
    if seed_rows.size == 0:
        return empty
    radius = int(4.0 * sigma + 0.5)  # scipy.ndimage.gaussian_filter's, truncate=4
    # The work is done on runs of pixels (row, [start, stop)), not on the
    # whole window: the band; "near", the band dilated by one pixel (the
    # gradient of a band pixel reads the smoothed image there); and "reach",
    # near dilated along the columns by the kernel radius (the columns pass
    # of the smoothing reads the rows pass there).
    band_limit = _squared_limit(band_px)
    band = _band_runs(seed_rows, seed_cols, bottom - top, right - left, band_limit)
    near = _dilate_runs(band, 1, 1, right - left)
    reach = _dilate_runs(near, radius, 0, right - left)
    user_mask = (np.ones((bottom - top, right - left), dtype=np.uint8) if mask is None
                 else np.ascontiguousarray(mask[top:bottom, left:right], dtype=bool).view(np.uint8))
    scaled, weight, region = _masked_window(image[top:bottom, left:right], lowest, 1.0 / (highest - lowest),
                                            user_mask, band, radius)
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps = (taps / taps.sum()).astype(np.float32)
    # scikit-image passes the low threshold as a C float, and 0 as 1e-14 (no zero magnitudes).
    low = np.float32(low_threshold) if low_threshold > 0 else np.float32(1e-14)
    rows, cols, directions = _canny_runs(scaled, weight, region, near, reach, taps, low, high_threshold)
    if min_cosine is not None and len(rows):
        # Step 6, polarity: the intensity increases inwards, against the
        # outward normal of the nearest (rounded) predicted pixel.
        nearest = _nearest_seeds(rows, cols, seed_rows, seed_cols, seed_index, bottom - top, right - left,
                                 band_limit)
        n = normals[nearest]
        keep = -(directions[:, 0] * n[:, 0] + directions[:, 1] * n[:, 1]) > min_cosine
        rows, cols, directions = rows[keep], cols[keep], directions[keep]
    pixels = np.column_stack([cols + left, rows + top]).astype(float)
    return pixels, directions


def _as_kernel_image(image) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim != 2 or array.size == 0:
        raise ValueError(f"image: expected a non-empty (H, W) array, got shape {array.shape}")
    if array.dtype.kind not in "biuf":
        raise ValueError(f"image: expected a real numeric array, got dtype {array.dtype}")
    if array.dtype == bool:
        return array.view(np.uint8)
    if array.dtype.type not in _KERNEL_DTYPES or not array.dtype.isnative:
        return array.astype(np.float64)
    return array


def _thresholds(low, high) -> tuple[float, float]:
    low, high = float(low), float(high)
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low <= high):
        raise ValueError(f"low_threshold, high_threshold: expected finite 0 <= low <= high, "
                         f"got low {low!r}, high {high!r}")
    return low, high


def _squared_limit(band_px: float) -> int:
    """Largest integer ``d2`` with ``sqrt(d2) <= band_px`` in floating point (the EDT test)."""
    limit = int(band_px * band_px)
    while math.sqrt(limit + 1) <= band_px:
        limit += 1
    while limit > 0 and math.sqrt(limit) > band_px:
        limit -= 1
    return limit


@numba.njit(cache=True, nogil=True)
def _window_seeds(points, height, width, margin):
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
def _band_runs(seed_rows, seed_cols, height, width, band_limit):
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
    reach = _isqrt(band_limit)
    half = np.empty(reach + 1, dtype=np.int64)
    for d in range(reach + 1):
        half[d] = _isqrt(band_limit - d * d)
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
    offsets = np.zeros(height + 1, dtype=np.int64)
    starts = np.empty(height * ((width + 1) // 2), dtype=np.int32)
    stops = np.empty(height * ((width + 1) // 2), dtype=np.int32)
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
def _isqrt(n):
    """Largest integer whose square is <= ``n`` (n >= 0)."""
    root = int(math.sqrt(n))
    while (root + 1) * (root + 1) <= n:
        root += 1
    while root * root > n:
        root -= 1
    return root


@numba.njit(cache=True, nogil=True)
def _nearest_seeds(rows, cols, seed_rows, seed_cols, seed_index, height, width, band_limit):
    """Index of the nearest seed of each band pixel ``(rows[k], cols[k])``.

    First the nearest seed in each column within ``reach`` rows (walking each
    seed's column segment), then, per pixel, the minimum of
    ``(c - q)^2 + d_q^2`` over the columns ``q`` within ``reach``, searched
    outwards from ``c``: exact. Ties (and seeds sharing a pixel): the first
    one in order.
    """
    reach = _isqrt(band_limit)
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
def _dilate_runs(runs, radius, extend, width):
    """Union of each row's runs with those of the ``radius`` rows above and
    below, each widened by ``extend`` columns on both sides (clipped to ``width``)."""
    offsets, starts, stops = runs
    height = offsets.size - 1
    capacity = starts.size * (2 * radius + 1) + 1
    out_offsets = np.zeros(height + 1, dtype=np.int64)
    out_starts = np.empty(capacity, dtype=np.int32)
    out_stops = np.empty(capacity, dtype=np.int32)
    gathered_starts = np.empty(capacity, dtype=np.int32)
    gathered_stops = np.empty(capacity, dtype=np.int32)
    n_out = 0
    for r in range(height):
        out_offsets[r] = n_out
        # Gather the neighbouring rows' runs, sorted by start: insertion sort
        # (a few runs per row), or a quicksort when there are many.
        first, last = max(r - radius, 0), min(r + radius + 1, height)
        n = offsets[last] - offsets[first]
        if n > 64:
            order = np.argsort(starts[offsets[first]:offsets[last]])
            for j in range(n):
                i = offsets[first] + order[j]
                gathered_starts[j] = max(starts[i] - extend, 0)
                gathered_stops[j] = min(stops[i] + extend, width)
        else:
            n = 0
            for i in range(offsets[first], offsets[last]):
                start, stop = max(starts[i] - extend, 0), min(stops[i] + extend, width)
                j = n
                while j > 0 and gathered_starts[j - 1] > start:
                    gathered_starts[j], gathered_stops[j] = gathered_starts[j - 1], gathered_stops[j - 1]
                    j -= 1
                gathered_starts[j], gathered_stops[j] = start, stop
                n += 1
        # Merge the overlapping or touching ones.
        i = 0
        while i < n:
            start, stop = gathered_starts[i], gathered_stops[i]
            i += 1
            while i < n and gathered_starts[i] <= stop:
                stop = max(stop, gathered_stops[i])
                i += 1
            out_starts[n_out], out_stops[n_out] = start, stop
            n_out += 1
    out_offsets[height] = n_out
    return out_offsets, out_starts[:n_out].copy(), out_stops[:n_out].copy()


@numba.njit(cache=True, nogil=True)
def _masked_window(window, lowest, inverse_span, user_mask, band, radius):
    """The [0, 1]-scaled window and the region's indicator (band and mask), zero outside.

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
                out_scaled[c] = np.float32(member) * np.float32((np.float64(values[c]) - lowest) * inverse_span)
    return scaled, weight, region


@numba.njit(cache=True, nogil=True)
def _smooth_runs(scaled, weight, near, reach, taps):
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
    rows_image = np.zeros((height, width), dtype=np.float32)
    rows_weight = np.zeros((height, width), dtype=np.float32)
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
    smoothed = np.zeros((height, width), dtype=np.float32)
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
def _sobel_at_border(smoothed, r, c, grad_u, grad_v, magnitude):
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
def _canny_runs(scaled, weight, region, near, reach, taps, low, high):
    """Canny as scikit-image's with ``mask=region``: edge rows, columns, unit gradients."""
    # Step 2: Gaussian smoothing normalised over the region: smooth(image *
    # region) / (smooth(region) + eps), so that pixels outside the band or mask
    # do not pull the intensity near its border (no false edge along a
    # field-of-view boundary), exactly scikit-image's handling of a mask.
    smoothed = _smooth_runs(scaled, weight, near, reach, taps)
    grad_u, grad_v, magnitude = _gradient_runs(smoothed, near)
    state, candidates = _nonmaximum_runs(grad_u, grad_v, magnitude, region, near, low)
    return _hysteresis(state, candidates, grad_u, grad_v, magnitude, high)


@numba.njit(cache=True, nogil=True)
def _gradient_runs(smoothed, near):
    """Step 3: Sobel gradient (axis 0 = rows = v, axis 1 = columns = u;
    unnormalised, reflecting at the window border like scipy.ndimage.sobel).

    Computed on all of ``near`` (a superset of the region, branch-free so that
    it vectorises); only the region's values are used.
    """
    height, width = smoothed.shape
    run_offsets, run_starts, run_stops = near
    grad_v = np.zeros((height, width), dtype=np.float32)
    grad_u = np.zeros((height, width), dtype=np.float32)
    magnitude = np.zeros((height, width), dtype=np.float32)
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
                    _sobel_at_border(smoothed, r, 0, grad_u, grad_v, magnitude)
                if b == width:
                    _sobel_at_border(smoothed, r, width - 1, grad_u, grad_v, magnitude)
            else:
                for c in range(a, b):
                    _sobel_at_border(smoothed, r, c, grad_u, grad_v, magnitude)
    return grad_u, grad_v, magnitude


@numba.njit(cache=True, nogil=True)
def _nonmaximum_runs(grad_u, grad_v, magnitude, region, near, low):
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
def _hysteresis(state, candidates, grad_u, grad_v, magnitude, high):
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
