"""Contours in images: edges of X-ray images and outlines of binary masks.

All functions return pixel coordinates ``(u, v)`` = (column, row), the order
:meth:`femtrack_core.geometry.XRayView.back_project` takes.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage
from skimage import feature, measure

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.geometry import XRayView


def extract_edges(image, *, sigma: float = 2.0, low_threshold: float | None = None,
                  high_threshold: float | None = None, mask=None, expected_direction=None,
                  min_cosine: float = 0.5) -> np.ndarray:
    """Bone contour pixels of an X-ray image by Canny edge detection.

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
    expected_direction : (H, W) float, optional
        An image whose gradient gives the direction in which the intensity
        should *increase* across the wanted edges, e.g. the predicted bone's
        blurred coverage (:func:`polarity_reference`): edge pixels whose
        smoothed image gradient makes a cosine below ``min_cosine`` with it
        are discarded. In a radiograph with bones bright this keeps the
        outer bone outline (dark outside, bright inside) and drops the inner
        edge of the cortical shell (bright rim to darker cancellous bone:
        the opposite polarity) and edges of other bones running across the
        outline.
    min_cosine : float
        Threshold of that test, in (-1, 1).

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
    if expected_direction is not None:
        expected = _as_window("expected_direction", expected_direction, image.shape,
                              (top, top + edges.shape[0]), (left, left + edges.shape[1]))
        if not -1.0 < float(min_cosine) < 1.0:
            raise ValueError(f"min_cosine: expected a number in (-1, 1), got {min_cosine!r}")
        # Canny's own smoothing, so that the direction is the one its maxima follow.
        smoothed = ndimage.gaussian_filter(scaled, sigma)
        image_gradient = np.stack([ndimage.sobel(smoothed, axis=0), ndimage.sobel(smoothed, axis=1)])
        reference_gradient = np.stack([ndimage.sobel(expected, axis=0), ndimage.sobel(expected, axis=1)])
        rows, cols = np.nonzero(edges)
        a, b = image_gradient[:, rows, cols], reference_gradient[:, rows, cols]
        norms = np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0)
        agree = np.einsum("ik,ik->k", a, b) > min_cosine * np.maximum(norms, 1e-300)
        edges[rows[~agree], cols[~agree]] = False
    rows, cols = np.nonzero(edges)
    return np.column_stack([cols + left, rows + top]).astype(float)


def polarity_reference(vertices, faces, view: XRayView, sigma_px: float, window=None) -> np.ndarray:
    """Blurred projected coverage of a mesh: the expected polarity of its outline.

    Its gradient points into the projected bone, the direction in which a
    bones-bright radiograph gets brighter across the bone's outline (see
    ``expected_direction`` of :func:`extract_edges`).

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World positions (e.g. the model at the predicted pose).
    faces : (F, 3) int
    view : XRayView
    sigma_px : float, px
        Gaussian blur, so that the gradient is defined in a band around the
        outline as wide as the prediction error may be.
    window : (H, W) bool, optional
        Only the bounding box of this mask is blurred (the rest is 0).

    Returns
    -------
    reference : (H, W) float
    """
    sigma_px = positive("sigma_px", sigma_px)
    coverage = render_mask(vertices, faces, view, supersample=1)
    if window is None:
        return ndimage.gaussian_filter(coverage, sigma_px)
    window = _as_mask(window, coverage.shape)
    reference = np.zeros_like(coverage)
    if not np.any(window):
        return reference
    rows, cols = np.nonzero(window)
    pad = int(np.ceil(4 * sigma_px)) + 1
    top, left = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
    bottom, right = min(rows.max() + pad + 1, coverage.shape[0]), min(cols.max() + pad + 1, coverage.shape[1])
    reference[top:bottom, left:right] = ndimage.gaussian_filter(coverage[top:bottom, left:right], sigma_px)
    return reference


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


def _as_window(name: str, values, shape, rows: tuple, cols: tuple) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if values.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} (the image's), got {values.shape}")
    return values[rows[0]:rows[1], cols[0]:cols[1]]
