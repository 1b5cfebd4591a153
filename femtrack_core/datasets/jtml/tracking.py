"""Tracking the implant through the JTML frames with :class:`~femtrack_core.tracker.FemurTracker`."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from femtrack_core.transform import SimilarityTransform
from femtrack_core.datasets.jtml.data import N_CAMERAS, image
from femtrack_core.datasets.jtml.implant import Implant
from femtrack_core.datasets.jtml.preprocessing import fov_mask, implant_region, level_threshold, outline_mask, tracking_image
from femtrack_core.datasets.jtml.search import search_pose
from femtrack_core.datasets.jtml.settings import Settings


def tracker_config(mode: str, settings: Settings):
    """The :class:`~femtrack_core.tracker.TrackerConfig` of a mode for the implant (``min_support`` set)."""
    from femtrack_core.tracker import TrackerConfig

    return TrackerConfig(mode=mode, min_support=settings.min_support, seed=settings.seed)


def frame_masks(pictures, views, fovs, world_vertices, faces, settings: Settings, *,
                pad_px: int = 64) -> tuple[tuple, tuple]:
    """Per view: the mask passed to the tracker and the implant region.

    Parameters
    ----------
    pictures : ((H, W) array, (H, W) array)
        Raw radiographs of the frame.
    views : (XRayView, XRayView)
    fovs : ((H, W) bool, (H, W) bool)
        Fields of view (:func:`fov_mask`).
    world_vertices : (V, 3) float, mm
        The implant where it is expected (the tracker's last pose).
    faces : (F, 3) int
    settings : Settings
    pad_px : int, px
        The region is looked for within the bounding box of the expected
        projection grown by this (the implant moves less between frames).

    Returns
    -------
    masks : ((H, W) bool, (H, W) bool)
        Field of view and within ``outline_width_px`` of the implant region's outline.
    regions : ((H, W) bool, (H, W) bool)
    """
    from femtrack_core.contours import render_mask

    masks, regions = [], []
    for picture, view, fov in zip(pictures, views, fovs):
        picture = np.asarray(picture)
        expected = render_mask(world_vertices, faces, view, supersample=1) > 0.5
        region, mask = np.zeros(picture.shape, dtype=bool), np.zeros(picture.shape, dtype=bool)
        if np.any(expected):
            rows, cols = np.nonzero(expected)
            window = (slice(max(rows.min() - pad_px, 0), rows.max() + pad_px + 1),
                      slice(max(cols.min() - pad_px, 0), cols.max() + pad_px + 1))
            threshold = level_threshold(picture[window], fov[window], expected[window],
                                        fraction=settings.level_fraction, margin_px=settings.level_margin_px,
                                        ring_px=settings.level_ring_px)
            region[window] = implant_region(picture[window], fov[window], expected[window], threshold,
                                            polarity=settings.polarity)
            mask[window] = outline_mask(region[window], settings.outline_width_px) & fov[window]
        masks.append(mask)
        regions.append(region)
    return tuple(masks), tuple(regions)


def fields_of_view(root, settings: Settings) -> tuple:
    """Each camera's field of view (:func:`fov_mask`), fitted on its frame 0 (the intensifier does not move)."""
    return tuple(fov_mask(image(root, camera, 0), threshold=settings.fov_threshold,
                          margin_px=settings.fov_margin_px)[0] for camera in range(1, N_CAMERAS + 1))


@dataclass(frozen=True)
class Track:
    """One mode's track of the implant.

    Attributes
    ----------
    mode : str
    stl_poses : list of SimilarityTransform
        Per frame, the STL frame's pose (model to world, mm).
    lost : (N,) bool
        The tracker's verdict per frame.
    seconds : (N,) float, s
        Wall time of :meth:`~femtrack_core.tracker.FemurTracker.track_images` per frame.
    mask_seconds : (N,) float, s
        Wall time of :func:`frame_masks` per frame (our preprocessing, not the tracker's).
    initial_pose : SimilarityTransform
        The STL frame's pose from the landmarks (before frame 0 is tracked).
    """

    mode: str
    stl_poses: list
    lost: np.ndarray
    seconds: np.ndarray
    mask_seconds: np.ndarray
    initial_pose: SimilarityTransform


def track_sequence(implant: Implant, views, root, frames, mode: str, landmarks, settings: Settings,
                   *, progress=None) -> Track:
    """Track the implant through ``frames`` with the public tracker API.

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
        The JTML data folder.
    frames : sequence of int
    mode : {"default", "paper"}
    landmarks : ((L, 2) float, (L, 2) float)
        Frame 0's landmark pixels ``(u, v)`` in each view, in
        :data:`IMPLANT_LANDMARK_NAMES` order.
    settings : Settings
    progress : callable, optional
        Called with a line of text per frame.

    Returns
    -------
    Track
    """
    from femtrack_core.tracker import FemurTracker

    tracker = FemurTracker(implant.model, tracker_config(mode, settings))
    initial = tracker.initialise(views, *landmarks)
    fovs = fields_of_view(root, settings)
    poses, lost, seconds, mask_seconds = [], [], [], []
    for frame in frames:
        pictures = [image(root, camera, frame) for camera in range(1, N_CAMERAS + 1)]
        started = time.perf_counter()
        masks, _ = frame_masks(pictures, views, fovs, tracker.pose.apply(tracker.vertices), implant.model.faces,
                               settings)
        mask_seconds.append(time.perf_counter() - started)
        started = time.perf_counter()
        result = tracker.track_images(views, [tracking_image(p, settings.polarity) for p in pictures], masks=masks)
        seconds.append(time.perf_counter() - started)
        poses.append(implant.stl_pose(result.pose))
        lost.append(result.lost)
        if progress:
            progress(f"  {mode} frame {frame:3d}: {seconds[-1]:6.1f} s, mean distance {result.mean_distance:.3f} mm"
                     f"{', lost' if result.lost else ''}")
    return Track(mode, poses, np.array(lost), np.array(seconds), np.array(mask_seconds),
                 implant.stl_pose(initial.pose))


def establish_frame0(implant: Implant, views, root, seed_position, settings: Settings) -> tuple:
    """Frame 0's pose from the images alone: :func:`search_pose`, then the default-mode tracker's frame 0.

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
    seed_position : (3,) float, mm
        World position of the STL origin to start from (JTML's, which both
        files agree on); the orientation search is global.
    settings : Settings

    Returns
    -------
    search : SearchResult
    stl_pose : SimilarityTransform
        The STL frame's pose after the tracker's frame 0 (GA and local refinement).
    """
    import trimesh
    from skimage.filters import threshold_otsu

    from femtrack_core.contours import silhouette_band
    from femtrack_core.tracker import FemurTracker

    pictures = [image(root, camera, 0) for camera in range(1, N_CAMERAS + 1)]
    fovs = fields_of_view(root, settings)
    regions = []
    for picture, view, fov in zip(pictures, views, fovs):
        disc = silhouette_band(view.project(np.asarray(seed_position)[None]), picture.shape,
                               settings.search_radius_px) & fov
        regions.append(implant_region(picture, fov, disc, float(threshold_otsu(picture[disc])),
                                      polarity=settings.polarity))
    mesh = trimesh.Trimesh(implant.stl_vertices, implant.model.faces, process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, 12000, seed=settings.seed)
    search = search_pose(views, regions, samples, seed_position, n_rotations=settings.search_rotations,
                         seed=settings.seed)
    tracker = FemurTracker(implant.model, tracker_config("default", settings))
    tracker.initialise_from_pose(implant.model_pose(search.pose))
    masks, _ = frame_masks(pictures, views, fovs, tracker.pose.apply(tracker.vertices), implant.model.faces, settings)
    result = tracker.track_images(views, [tracking_image(p, settings.polarity) for p in pictures], masks=masks)
    return search, implant.stl_pose(result.pose)


def landmark_pixels(implant: Implant, stl_pose: SimilarityTransform, views, *, decimals: int = 1) -> tuple:
    """The implant's landmarks projected with a pose, rounded like clicks: ((L, 2), (L, 2)) px."""
    points = stl_pose.apply(implant.stl_vertices[implant.model.landmark_vertices])
    return tuple(np.round(view.project(points), decimals) for view in views)


# --------------------------------------------------------------- evaluation
