"""Simulated biplane scenes with known answers (silhouette-only images).

The rig follows the paper's virtual set-up (Sect. 2.4.1, Fig. 5): the world
origin is at the centre of the imaged volume and the other views are L0
rotated about the world z axis (L10: 10 deg, F: 90 deg). The world frame is
the shape data's knee frame (x lateral, y posterior, z proximal), so L0, a
*lateral* view, has its beam along world +x and F along world +y. Images are the mesh's projected coverage, so the contour is
exactly the model's outline: the test of the optimiser itself, free of edge
detection errors. DRR-based scenes live in :mod:`femtrack_core.validation.drr`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.contours import mask_outline, render_mask
from femtrack_core.geometry import XRayView
from femtrack_core.silhouette import MeshTopology
from femtrack_core.transform import SimilarityTransform


def rig_view(angle_deg: float, *, source_distance_mm: float = 650.0, detector_distance_mm: float = 450.0,
             image_size=(1024, 1024), pixel_spacing_mm: float = 0.3, centre=(0.0, 0.0, 0.0)) -> XRayView:
    """One view of the paper's virtual rig, rotated ``angle_deg`` about world z from L0.

    Parameters
    ----------
    angle_deg : float, deg
        0 for L0 (beam along +x, source on the -x axis), 10 for L10, 90 for F.
    source_distance_mm, detector_distance_mm : float, mm
        Distances of the source and of the detector centre from ``centre``
        (source-to-image distance = their sum; magnification = sum / source).
    image_size : (2,) int
        ``(width, height)``.
    pixel_spacing_mm : float, mm
    centre : (3,) float, mm
        Isocentre the view looks through.
    """
    centre = as_array("centre", centre, (3,))
    rotation = Rotation.from_euler("z", angle_deg, degrees=True)
    beam = rotation.apply([1.0, 0.0, 0.0])
    source = centre - positive("source_distance_mm", source_distance_mm) * beam
    detector = centre + positive("detector_distance_mm", detector_distance_mm) * beam
    return XRayView.from_source_and_centre(source, detector, (0.0, 0.0, 1.0),
                                           positive("pixel_spacing_mm", pixel_spacing_mm), image_size)


@dataclass(frozen=True)
class SimulatedFrame:
    """One biplane frame with its ground truth.

    Attributes
    ----------
    views : (XRayView, XRayView)
    images : ((H, W) float, (H, W) float)
        Projected coverage of the femur in [0, 1] per view.
    contours : ((K_a, 2) float, (K_b, 2) float)
        Sub-pixel outline ``(u, v)`` of each image.
    true_pose : SimilarityTransform
        Model frame to world.
    """

    views: tuple
    images: tuple
    contours: tuple
    true_pose: SimilarityTransform


@dataclass(frozen=True)
class SimulatedSequence:
    """A silhouette-only sequence of a femur moving in a fixed biplane rig.

    Attributes
    ----------
    frames : tuple of SimulatedFrame
    true_vertices : (V, 3) float, mm
        Model-frame vertices of the imaged shape.
    true_weights : (M,) float, mm
        SSM weights of the imaged shape.
    landmarks_a, landmarks_b : (L, 2) float
        Landmark "clicks" at t = 0: the true landmarks' projections plus noise.
    """

    frames: tuple
    true_vertices: np.ndarray
    true_weights: np.ndarray
    landmarks_a: np.ndarray
    landmarks_b: np.ndarray


def simulate_sequence(model, *, n_frames: int = 6, flexion_step_deg: float = 8.0, views=None,
                      shape_sd: float = 1.0, click_noise_px: float = 2.0, image_size=(512, 512),
                      pixel_spacing_mm: float = 0.6, seed: int = 0) -> SimulatedSequence:
    """Simulate a femur flexing in front of a biplane rig (known poses, known shape).

    The imaged shape is an SSM instance with weights drawn from
    ``N(0, (shape_sd * sigma_o)^2)``; the femur rotates by ``flexion_step_deg``
    per frame about the world x axis (the paper's 8 deg steps, lateral views),
    with a small seeded out-of-plane wobble, so that consecutive frames differ
    as in the paper's protocol.

    Parameters
    ----------
    model : ShapeModel
    n_frames : int
    flexion_step_deg : float, deg
    views : (XRayView, XRayView), optional
        Default: the paper's L0 and F views at the given image size.
    shape_sd : float
        Spread of the true shape in units of the modes' standard deviations.
    click_noise_px : float, px
        Standard deviation of the Gaussian noise on landmark clicks.
    image_size : (2,) int
    pixel_spacing_mm : float, mm
    seed : int

    Returns
    -------
    SimulatedSequence
    """
    n_frames = positive_int("n_frames", n_frames)
    rng = np.random.default_rng(seed)
    if views is None:
        views = tuple(rig_view(angle, image_size=image_size, pixel_spacing_mm=pixel_spacing_mm)
                      for angle in (0.0, 90.0))
    weights = rng.normal(0.0, 1.0, len(model.variances)) * shape_sd * np.sqrt(model.variances)
    vertices = model.instance(weights)
    rim = MeshTopology.from_faces(model.faces, len(vertices)).boundary_edges
    frames = []
    for index in range(n_frames):
        wobble = rng.normal(0.0, 1.0, 3) * np.array([0.0, 1.0, 1.0])
        rotation = Rotation.from_euler("xyz", [flexion_step_deg * index + wobble[0], wobble[1], wobble[2]],
                                       degrees=True)
        pose = SimilarityTransform(rotation, rng.normal(0.0, 1.0, 3), 1.0)
        world = pose.apply(vertices)
        images = tuple(render_mask(world, model.faces, view) for view in views)
        rim_points = _sample_segments(world[rim[:, 0]], world[rim[:, 1]], spacing_mm=0.2)
        contours = tuple(_distal_outline(image, view, rim_points) for image, view in zip(images, views))
        frames.append(SimulatedFrame(tuple(views), images, contours, pose))
    true_landmarks = frames[0].true_pose.apply(vertices[model.landmark_vertices])
    clicks = [view.project(true_landmarks) + rng.normal(0.0, click_noise_px, (len(true_landmarks), 2))
              for view in views]
    return SimulatedSequence(tuple(frames), vertices, weights, clicks[0], clicks[1])


def _distal_outline(image, view: XRayView, rim_points, margin_px: float = 3.0) -> np.ndarray:
    """Outline of a cropped bone's image without the straight edge of the crop.

    The model is a *distal* femur: its proximal cut is no anatomical contour
    (in a radiograph the shaft continues), so outline points within
    ``margin_px`` of the projected cut rim are dropped, as an operator's region
    of interest around the distal femur would.
    """
    outline = mask_outline(image)
    if len(rim_points) == 0:
        return outline
    distance, _ = cKDTree(view.project(rim_points)).query(outline)
    return outline[distance > margin_px]


def _sample_segments(starts, ends, spacing_mm: float) -> np.ndarray:
    """Points every ``spacing_mm`` (or closer) along segments ``starts[i] -> ends[i]``, (N, 3)."""
    counts = np.maximum(np.ceil(np.linalg.norm(ends - starts, axis=1) / spacing_mm).astype(int), 1) + 1
    fraction = np.concatenate([np.linspace(0.0, 1.0, count) for count in counts])[:, None]
    return np.repeat(starts, counts, axis=0) * (1 - fraction) + np.repeat(ends, counts, axis=0) * fraction
