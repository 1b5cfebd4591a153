"""Preparing the JTML radiographs for the tracker: polarity, field of view, the implant's region."""

from __future__ import annotations


import numpy as np
from scipy import ndimage

from femtrack_core._checks import as_array, as_mask, positive
from femtrack_core.datasets.jtml.settings import POLARITIES, Settings


def tracking_image(picture, polarity: str) -> np.ndarray:
    """The image the tracker sees: ``max - picture`` for a dark implant (``"dark"``), else ``picture``; (H, W) float."""
    picture = as_array("picture", picture, (None, None))
    if polarity not in POLARITIES:
        raise ValueError(f"polarity: expected one of {POLARITIES}, got {polarity!r}")
    return picture.max() - picture if polarity == "dark" else picture


def fov_mask(picture, *, threshold: float = Settings.fov_threshold,
             margin_px: float = Settings.fov_margin_px) -> tuple[np.ndarray, tuple]:
    """The circular field of view of an image intensifier radiograph.

    The exposed disc is the largest connected region brighter than
    ``threshold`` (holes filled); a circle is fitted (algebraic least squares)
    to its boundary pixels. The mask is the circle shrunk by ``margin_px``
    and, within it, the pixels at least ``margin_px`` from any unexposed one
    (a collimator blade cuts into the disc), so that neither the dark
    surround nor the disc's rim reaches the edge detector.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph (grey levels).
    threshold : float, grey level
    margin_px : float, px

    Returns
    -------
    mask : (H, W) bool
        The field of view.
    circle : (float, float, float)
        Fitted centre ``(u, v)`` and radius, px (before shrinking).
    """
    picture = as_array("picture", picture, (None, None))
    if not margin_px >= 0:
        raise ValueError(f"margin_px: expected a number >= 0, got {margin_px!r}")
    labels, count = ndimage.label(ndimage.binary_opening(picture > threshold, iterations=2))
    if count == 0:
        raise ValueError(f"picture: no pixel brighter than threshold={threshold!r}")
    disc = ndimage.binary_fill_holes(labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    rows, cols = np.nonzero(disc & ~ndimage.binary_erosion(disc))
    design = np.column_stack([cols, rows, np.ones(len(cols))])
    (a, b, c), *_ = np.linalg.lstsq(design, cols.astype(float) ** 2 + rows.astype(float) ** 2, rcond=None)
    centre_u, centre_v = a / 2.0, b / 2.0
    radius = float(np.sqrt(c + centre_u ** 2 + centre_v ** 2))
    v, u = np.mgrid[:picture.shape[0], :picture.shape[1]]
    mask = ((u - centre_u) ** 2 + (v - centre_v) ** 2 <= max(radius - margin_px, 0.0) ** 2) \
        & (ndimage.distance_transform_edt(disc) > margin_px)
    return mask, (float(centre_u), float(centre_v), radius)


def level_threshold(picture, fov, expected, *, fraction: float = Settings.level_fraction,
                    margin_px: float = Settings.level_margin_px, ring_px: float = Settings.level_ring_px) -> float:
    """Grey level ``fraction`` of the way from the implant's to its immediate surroundings'.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph.
    fov : (H, W) bool
        Field of view (:func:`fov_mask`).
    expected : (H, W) bool
        Where the implant is expected (e.g. the predicted pose's projection).
    fraction : float
        In (0, 1).
    margin_px, ring_px : float, px
        The implant's level is the median inside ``expected`` eroded by
        ``margin_px``, the surroundings' the median of the field-of-view ring
        from ``margin_px`` to ``margin_px + ring_px`` outside it (medians: a
        prediction a few pixels off barely moves them).

    Returns
    -------
    threshold : float, grey level (NaN if either part is empty)
    """
    picture = as_array("picture", picture, (None, None))
    expected = as_mask("expected", expected, picture.shape)
    fov = as_mask("fov", fov, picture.shape)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction: expected a number in (0, 1), got {fraction!r}")
    if not margin_px >= 0:
        raise ValueError(f"margin_px: expected a number >= 0, got {margin_px!r}")
    ring_px = positive("ring_px", ring_px)
    outside = ndimage.distance_transform_edt(~expected)
    inside = ndimage.distance_transform_edt(expected)
    core = (inside > margin_px) & fov
    ring = (outside > margin_px) & (outside <= margin_px + ring_px) & fov
    if not np.any(core) or not np.any(ring):
        return float("nan")
    level, surroundings = float(np.median(picture[core])), float(np.median(picture[ring]))
    return level + fraction * (surroundings - level)


def implant_region(picture, fov, expected, threshold: float, *, polarity: str = "dark") -> np.ndarray:
    """The implant's region: the connected darker (or brighter) component that overlaps ``expected`` most.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph.
    fov : (H, W) bool
        Field of view (:func:`fov_mask`); the region stays inside it.
    expected : (H, W) bool
        Where the implant is expected.
    threshold : float, grey level
        E.g. :func:`level_threshold`.
    polarity : {"dark", "bright"}

    Returns
    -------
    region : (H, W) bool
        The component with its holes filled; all False if none overlaps ``expected``.
    """
    picture = as_array("picture", picture, (None, None))
    expected = as_mask("expected", expected, picture.shape)
    fov = as_mask("fov", fov, picture.shape)
    if polarity not in POLARITIES:
        raise ValueError(f"polarity: expected one of {POLARITIES}, got {polarity!r}")
    labels, _ = ndimage.label(((picture < threshold) if polarity == "dark" else (picture > threshold)) & fov)
    overlap = np.bincount(labels[expected], minlength=labels.max() + 1)
    overlap[0] = 0
    if not np.any(overlap):
        return np.zeros(picture.shape, dtype=bool)
    return ndimage.binary_fill_holes(labels == np.argmax(overlap))


def outline_mask(region, width_px: float) -> np.ndarray:
    """Pixels within ``width_px`` of a region's outline, (H, W) bool."""
    region = np.asarray(region, dtype=bool)
    width_px = positive("width_px", width_px)
    outline = region & ~ndimage.binary_erosion(region)
    if not np.any(outline):
        return np.zeros(region.shape, dtype=bool)
    return ndimage.distance_transform_edt(~outline) <= width_px


# ------------------------------------------------------------ global search
