"""Our poses against JTML's: residuals in the images, positions, and the rotation conventions tried."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.datasets.jtml.data import JT_ANGLE_COLUMN, JT_TO_OPENCV, N_CAMERAS, image
from femtrack_core.datasets.jtml.implant import Implant
from femtrack_core.datasets.jtml.preprocessing import tracking_image
from femtrack_core.datasets.jtml.settings import Settings
from femtrack_core.datasets.jtml.tracking import fields_of_view, frame_masks, tracker_config


@dataclass(frozen=True)
class Residuals:
    """Reprojection residuals of one pose sequence against the images.

    Attributes
    ----------
    mean_mm, median_mm : (N,) float, mm
        Per frame, mean and median over both views of the point-to-ray
        distance ``D_k`` (paper Eq. 5) of each image contour pixel to its
        nearest projected silhouette point (sampled every 0.5 mm along the
        contour edges).
    iou : (N,) float
        Per frame, mean over the views of the IoU of the projected implant
        with the implant region.
    """

    mean_mm: np.ndarray
    median_mm: np.ndarray
    iou: np.ndarray


def evaluate(implant: Implant, views, root, frames, pose_sets: dict, reference: str, settings: Settings) -> dict:
    """Residuals (:class:`Residuals`) of several pose sequences against the same image contours.

    The image contour of a frame is the Canny edge set (the tracker's
    settings) of the tracking image within ``outline_width_px`` of the outline
    of the implant region (no band around a prediction, no polarity test); the
    region is the one :func:`frame_masks` finds where ``pose_sets[reference]``
    projects (it only selects the dark region and sets its threshold).

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
    frames : sequence of int
    pose_sets : dict of str to list of SimilarityTransform
        Per name, the STL frame's pose per frame.
    reference : str
        Key of ``pose_sets`` that selects the region.
    settings : Settings

    Returns
    -------
    dict of str to Residuals
    """
    from femtrack_core.contours import extract_edges, render_mask
    from femtrack_core.cost import ContourObservation, match_view
    from femtrack_core.silhouette import MeshTopology

    config = tracker_config("default", settings)
    topology = MeshTopology.from_faces(implant.model.faces, len(implant.model.mean))
    stl_vertices, faces = implant.stl_vertices, implant.model.faces
    values = {name: ([], [], []) for name in pose_sets}
    fovs = fields_of_view(root, settings)
    for index, frame in enumerate(frames):
        pictures = [image(root, camera, frame) for camera in range(1, N_CAMERAS + 1)]
        masks, regions = frame_masks(pictures, views, fovs, pose_sets[reference][index].apply(stl_vertices), faces,
                                     settings)
        observations = [ContourObservation(view, extract_edges(
            tracking_image(picture, settings.polarity), sigma=config.edge_sigma_px,
            low_threshold=config.edge_low_threshold, high_threshold=config.edge_high_threshold, mask=mask))
            for view, picture, mask in zip(views, pictures, masks)]
        for name, poses in pose_sets.items():
            world = poses[index].apply(stl_vertices)
            matches = [match_view(world, topology, observation, silhouette="contour_edges")
                       for observation in observations]
            distances = np.concatenate([m.distances for m in matches if m is not None] or [np.array([np.inf])])
            covered = [render_mask(world, faces, view, supersample=1) > 0.5 for view in views]
            iou = np.mean([(c & r).sum() / max((c | r).sum(), 1) for c, r in zip(covered, regions)])
            for store, value in zip(values[name], (distances.mean(), np.median(distances), iou)):
                store.append(value)
    return {name: Residuals(*(np.array(v) for v in stores)) for name, stores in values.items()}


def position_differences(ours, reference, views) -> dict:
    """Per frame, our STL-origin position minus the reference's, in the world and in Cam1's JT frame.

    Parameters
    ----------
    ours, reference : sequence of SimilarityTransform
        STL-frame poses, one per frame.
    views : (XRayView, XRayView)

    Returns
    -------
    dict
        ``"world"`` and ``"cam1_jt"``: (N, 3) float, mm.
    """
    world = np.array([a.translation - b.translation for a, b in zip(ours, reference)])
    _, camera_rotation, _ = views[0].as_pinhole()
    return {"world": world, "cam1_jt": world @ (JT_TO_OPENCV @ camera_rotation).T}


def _chordal_mean(matrices) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of rotation matrices (N, 3, 3)."""
    left, _, right = np.linalg.svd(np.sum(matrices, axis=0))
    return left @ np.diag([1.0, 1.0, np.linalg.det(left @ right)]) @ right


def angles_deg(a, b) -> np.ndarray:
    """Angle of ``a_n^T b_n`` per pair of rotation matrices (N, 3, 3), deg."""
    return np.degrees(Rotation.from_matrix(np.einsum("nji,njk->nik", a, b)).magnitude())


@dataclass(frozen=True)
class ConventionFit:
    """How well one reading of a camera's ``.jts`` rotations matches the images' rotations.

    Attributes
    ----------
    sequence : str
        scipy Euler sequence (intrinsic), the angle of each axis taken from
        the column of that name. (An extrinsic reading is the intrinsic one of
        the reversed order: ``Rz Rx Ry`` is intrinsic ZXY and extrinsic yxz.)
    inverse : bool
        The rotation read maps the camera frame to the model frame (it is inverted).
    direct_deg : (float, float)
        Mean and max over frames of the angle to our rotation, deg.
    camera_offset_deg : (float, float)
        The same after the best constant rotation on the camera side (``D R``).
    model_offset_deg : (float, float)
        The same after the best constant rotation on the model side (``R C``).
    """

    sequence: str
    inverse: bool
    direct_deg: tuple
    camera_offset_deg: tuple
    model_offset_deg: tuple


def convention_fits(our_rotations, rows, view) -> list:
    """Every Tait--Bryan reading of one camera's ``.jts`` rotations against ours (:class:`ConventionFit`).

    Parameters
    ----------
    our_rotations : (N, 3, 3) float
        Our STL-to-world rotations per frame.
    rows : (N, 6) float
        That camera's ``JT_EULER_312`` rows of the same frames.
    view : XRayView
        That camera.

    Returns
    -------
    list of ConventionFit
        6 axis orders x 2 directions, best direct fit first.
    """
    our_rotations = as_array("our_rotations", our_rotations, (None, 3, 3))
    rows = as_array("rows", rows, (len(our_rotations), 6))
    _, camera_rotation, _ = view.as_pinhole()
    truth = np.einsum("ij,njk->nik", JT_TO_OPENCV @ camera_rotation, our_rotations)
    fits = []
    for order in ("".join(p) for p in itertools.permutations("xyz")):
        angles = rows[:, [JT_ANGLE_COLUMN[axis] for axis in order]]
        sequence = order.upper()
        read = Rotation.from_euler(sequence, angles, degrees=True).as_matrix()
        for inverse in (False, True):
            candidate = np.transpose(read, (0, 2, 1)) if inverse else read
            camera_side = _chordal_mean(np.einsum("nij,nkj->nik", candidate, truth))
            model_side = _chordal_mean(np.einsum("nji,njk->nik", truth, candidate))
            errors = (angles_deg(candidate, truth),
                      angles_deg(candidate, np.einsum("ij,njk->nik", camera_side, truth)),
                      angles_deg(candidate, np.einsum("nij,jk->nik", truth, model_side)))
            fits.append(ConventionFit(sequence, inverse, *((float(e.mean()), float(e.max())) for e in errors)))
    return sorted(fits, key=lambda fit: fit.direct_deg[0])


def turn_from_first(rotations) -> np.ndarray:
    """Angle of each rotation relative to the first, (N,) deg (the same in every frame and convention)."""
    rotations = as_array("rotations", rotations, (None, 3, 3))
    return angles_deg(np.broadcast_to(rotations[0], rotations.shape), rotations)


def jts_turns(rows) -> np.ndarray:
    """:func:`turn_from_first` of a ``.jts`` file's rotations under each Tait--Bryan reading, (6, N) deg.

    The 6 axis orders (intrinsic; an extrinsic reading is the intrinsic one
    of the reversed order); the inverse reading turns by the same angles, and
    so does any reading with a constant offset on either side.
    """
    rows = as_array("rows", rows, (None, 6))
    turns = []
    for order in ("".join(p) for p in itertools.permutations("xyz")):
        angles = rows[:, [JT_ANGLE_COLUMN[axis] for axis in order]]
        turns.append(turn_from_first(Rotation.from_euler(order.upper(), angles, degrees=True).as_matrix()))
    return np.array(turns)


# ------------------------------------------------------------------- output
