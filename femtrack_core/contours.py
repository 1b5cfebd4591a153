"""Contours in images: edges of X-ray images and outlines of binary masks.

All functions return pixel coordinates ``(u, v)`` = (column, row), the order
:meth:`femtrack_core.geometry.XRayView.back_project` takes.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage
from skimage import feature, measure

from femtrack_core import _canny_band
from femtrack_core._checks import as_array, as_image, as_mask, positive, positive_int
from femtrack_core.reproducible import exp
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
        mask = as_mask("mask", mask, image.shape)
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



# ------------------------------------------------------------------ band edges
#: Image dtypes the numba kernels read directly (others are converted to float64).
_KERNEL_DTYPES = (np.uint8, np.uint16, np.int16, np.int32, np.float32, np.float64)


def band_edges(image, silhouette_pixels, silhouette_normals=None, *, band_px: float = 25.0,
               sigma: float = 2.0, low_threshold: float = 0.02, high_threshold: float = 0.05,
               min_cosine: float | None = None, mask=None, intensity_window=None) -> tuple[np.ndarray, np.ndarray]:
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
        Grey image (any real dtype), scaled to [0, 1] by ``intensity_window``
        (default: its minimum and maximum over the whole image, as
        :func:`extract_edges`), so the thresholds are in units of that range.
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
    intensity_window : (2,) float, optional
        ``(zero, one)``: the grey levels mapped to 0 and 1, values beyond
        clipped to [-0.25, 1.25] (e.g.
        :meth:`femtrack_core.imaging.IntensityWindow.as_endpoints`).
        ``zero > one`` inverts the image (a bone-dark image seen bone bright:
        the polarity test and the gradient directions then refer to the
        inverted image).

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
        mask = as_mask("mask", mask, image.shape)
    # NaN propagates through min and max, and infinities show in them.
    lowest, highest = float(image.min()), float(image.max())
    if not (math.isfinite(lowest) and math.isfinite(highest)):
        raise ValueError(f"image: expected finite values, got "
                         f"{int(np.count_nonzero(~np.isfinite(image)))} NaN or infinite pixels")
    empty = np.zeros((0, 2)), np.zeros((0, 2))
    if highest <= lowest:
        return empty  # a flat image has no gradient
    if intensity_window is not None:
        lowest, highest = (float(v) for v in as_array("intensity_window", intensity_window, (2,)))
        if lowest == highest:
            raise ValueError(f"intensity_window: expected two different grey levels, got {lowest!r} twice")

    # A band wider than the image diagonal is the whole image (and its square must not overflow).
    band_px = min(band_px, math.hypot(*image.shape) + 2.0)
    # Step 1, the band. Seeds: the silhouette pixels rounded, those inside the
    # image (as silhouette_band), one per pixel. Window: the band's bounding
    # box plus two pixels (every band pixel's 3 x 3 neighbourhood is inside,
    # or the image border is its edge).
    height, width = image.shape
    margin = int(math.ceil(band_px)) + 2
    seed_rows, seed_cols, seed_index, (top, left, bottom, right) = _canny_band.window_seeds(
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
    band = _canny_band.band_runs(seed_rows, seed_cols, bottom - top, right - left, band_limit)
    near = _canny_band.dilate_runs(band, 1, 1, right - left)
    reach = _canny_band.dilate_runs(near, radius, 0, right - left)
    user_mask = (np.ones((bottom - top, right - left), dtype=np.uint8) if mask is None
                 else np.ascontiguousarray(mask[top:bottom, left:right], dtype=bool).view(np.uint8))
    scaled, weight, region = _canny_band.masked_window(image[top:bottom, left:right], lowest, 1.0 / (highest - lowest),
                                            user_mask, band, radius)
    taps = exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)  # not np.exp: its bits vary by CPU
    taps = (taps / taps.sum()).astype(np.float32)
    # scikit-image passes the low threshold as a C float, and 0 as 1e-14 (no zero magnitudes).
    low = np.float32(low_threshold) if low_threshold > 0 else np.float32(1e-14)
    rows, cols, directions = _canny_band.canny_runs(scaled, weight, region, near, reach, taps, low, high_threshold)
    if min_cosine is not None and len(rows):
        # Step 6, polarity: the intensity increases inwards, against the
        # outward normal of the nearest (rounded) predicted pixel.
        nearest = _canny_band.nearest_seeds(rows, cols, seed_rows, seed_cols, seed_index, bottom - top, right - left,
                                 band_limit)
        n = normals[nearest]
        keep = -(directions[:, 0] * n[:, 0] + directions[:, 1] * n[:, 1]) > min_cosine
        rows, cols, directions = rows[keep], cols[keep], directions[keep]
    pixels = np.column_stack([cols + left, rows + top]).astype(float)
    return pixels, directions


def _as_kernel_image(image) -> np.ndarray:
    # Finiteness is checked with the image's range in band_edges (one pass for both).
    array = as_image("image", image, finite=False)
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
