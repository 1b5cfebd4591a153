"""Contours in images: edges of X-ray images and outlines of binary masks.

All functions return pixel coordinates ``(u, v)`` = (column, row), the order
:meth:`femtrack_core.geometry.XRayView.back_project` takes.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw
from skimage import feature, measure

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.geometry import XRayView


def extract_edges(image, *, sigma: float = 2.0, low_threshold: float | None = None,
                  high_threshold: float | None = None, mask=None) -> np.ndarray:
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
    if mask is not None:
        mask = _as_mask(mask, image.shape)
    edges = feature.canny(scaled, sigma=sigma, low_threshold=low_threshold,
                          high_threshold=high_threshold, mask=mask)
    rows, cols = np.nonzero(edges)
    return np.column_stack([cols, rows]).astype(float)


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
