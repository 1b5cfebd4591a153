"""When a tracked pose cannot be trusted: the tests behind a LOST frame.

A frame is lost (:attr:`~femtrack_core.tracker.FrameResult.lost_reason`)
when the posed model leaves an image, a view has no silhouette, too little
of the model's silhouette has an image edge near it, or the median
point-to-ray distance stays too large. Both modes report it; the default
mode then re-searches the frame (:class:`~femtrack_core.tracker.FemurTracker`).
"""

from __future__ import annotations

import numpy as np

from femtrack_core.cost import ContourObservation, Correspondences
from femtrack_core.kernels import nearest_neighbours


def lost_reason(world_vertices, views, observations, matches, median_distance: float, config) -> str:
    """Why a frame's pose cannot be trusted, or ``""``.

    Parameters
    ----------
    world_vertices : (V, 3) float, mm
        The model posed in the world.
    views : (XRayView, XRayView)
    observations : sequence of ContourObservation
    matches : sequence of Correspondences or None
        The final matches per view (``None``: a view had no silhouette).
    median_distance : float, mm
        Median point-to-ray distance of the matches (``inf`` without matches).
    config : TrackerConfig
        ``min_inside_fraction``, ``min_support``, ``support_px``, ``lost_residual_mm``.

    Returns
    -------
    reason : str
        One sentence naming the failed test and its numbers; ``""`` if none failed.
    """
    for view in views:
        visible = world_vertices[view.in_front(world_vertices)]
        inside = float(view.contains(view.project(visible)).mean()) if len(visible) else 0.0
        if inside < config.min_inside_fraction:
            return (f"the model leaves the image: {100 * (1 - inside):.0f} % of its projected vertices are "
                    f"outside the {view.image_size[0]} x {view.image_size[1]} view")
    if not np.isfinite(median_distance):
        return "no silhouette in a view"
    for name, match, observation in zip(("a", "b"), matches, observations):
        support = silhouette_support(match, observation, config.support_px)
        if support < config.min_support:
            return (f"view {name}: only {100 * support:.0f} % of the model's silhouette has an image edge "
                    f"within {config.support_px:g} px (min_support {config.min_support:g})")
    if median_distance > config.lost_residual_mm:
        return (f"median silhouette-to-contour distance {median_distance:.2f} mm > lost_residual_mm "
                f"{config.lost_residual_mm:g} mm after the global search")
    return ""


def silhouette_support(match: Correspondences, observation: ContourObservation, radius_px: float) -> float:
    """Fraction of the silhouette's projected points with a contour pixel within ``radius_px``."""
    nearest = nearest_neighbours(observation.contour, match.silhouette_pixels)
    distances = np.linalg.norm(observation.contour[nearest] - match.silhouette_pixels, axis=1)
    return float(np.mean(distances <= radius_px))
