"""Our poses against JTML's: the fit to the images, positions, and the rotation conventions tried."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.datasets.jtml.data import JT_ANGLE_COLUMN, JT_TO_OPENCV


def outline_fits(views, pictures, pose_sets: dict, model, *, polarity: str = "dark") -> dict:
    """How well each pose sequence's outline sits on the images' edges, with no segmentation.

    :func:`femtrack_core.validation.evaluation.outline_edge_distances` per
    frame and view (the implant is dark on these radiographs; edges inside the
    detected field of view).

    Parameters
    ----------
    views : (XRayView, XRayView)
    pictures : sequence of (image a, image b)
        The frames' radiographs.
    pose_sets : dict of str to list of SimilarityTransform
        Per name, the STL frame's pose per frame.
    model : ShapeModel
        The implant (:meth:`~femtrack_core.ssm.ShapeModel.from_mesh`; its
        ``source_frame`` maps it to the STL's coordinates).
    polarity : {"dark", "bright"}

    Returns
    -------
    dict of str to dict
        Per name, ``"median_px"`` (N,): per frame, the median distance (px)
        over both views' outline points; ``"within_2px"`` (N,): the fraction
        of them within 2 px of an edge.
    """
    from femtrack_core.imaging import detect_field_of_view
    from femtrack_core.silhouette import MeshTopology
    from femtrack_core.validation.evaluation import outline_edge_distances

    topology = MeshTopology.from_faces(model.faces, model.n_vertices)
    stl_vertices = model.source_frame.apply(model.mean)
    fields = [detect_field_of_view(picture).mask for picture in pictures[0]]
    results = {name: {"median_px": [], "within_2px": []} for name in pose_sets}
    for index, frame_pictures in enumerate(pictures):
        for name, poses in pose_sets.items():
            world = poses[index].apply(stl_vertices)
            distances = np.concatenate([outline_edge_distances(picture, view, world, topology, polarity=polarity,
                                                               field_of_view=field)
                                        for picture, view, field in zip(frame_pictures, views, fields)])
            results[name]["median_px"].append(float(np.median(distances)))
            results[name]["within_2px"].append(float(np.mean(distances <= 2.0)))
    return {name: {key: np.array(values) for key, values in entry.items()} for name, entry in results.items()}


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
