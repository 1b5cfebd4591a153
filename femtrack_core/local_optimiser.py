"""Local pose refinement of the default mode: robust Gauss--Newton on the paper's point-to-ray distances."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.cost import EDGE_SAMPLE_SPACING_MM, ContourObservation, Correspondences
from femtrack_core.kernels import gauss_newton_view
from femtrack_core.silhouette import MeshTopology
from femtrack_core.transform import SimilarityTransform


@dataclass(frozen=True)
class Refinement:
    """Result of :func:`refine_pose`.

    Attributes
    ----------
    pose : SimilarityTransform
    covariance : (6, 6) float
        Covariance of the pose's translation (mm) and rotation (rad, about the
        world axes through the model origin), in the order tx, ty, tz, rx, ry,
        rz (the ROS ``PoseWithCovariance`` order): ``s^2 (J^T W J)^-1`` of the
        last Gauss--Newton step, inflated by ``correlation_px`` (see
        :func:`refine_pose`). NaN-free; all zeros if it could not be estimated.
    information : (6, 6) float
        ``J^T W J / n`` of the same step, per residual, same order (mm per mm
        and per rad): how fast the weighted point-to-ray distances change when
        the pose moves (a fitted scale re-fitted along: its Schur complement).
        What :func:`~femtrack_core.loss_detection.check_determinacy` reads;
        all zeros if it could not be estimated.
    matches : list of Correspondences or None
        The last round's matches (at the pose before its step, which is
        below ``step_tolerance`` at convergence); ``None`` if no round matched.
    median_distance : float, mm
        Median ``D_k`` of those matches (``inf`` without matches).
    rounds : int
        Matching rounds run.
    evaluations : int
        Residual and Jacobian evaluations.
    matching_s : float, s
        Time spent computing silhouettes and matching them.
    """

    pose: SimilarityTransform
    covariance: np.ndarray
    information: np.ndarray
    matches: list | None
    median_distance: float
    rounds: int
    evaluations: int
    matching_s: float


def refine_pose(vertices, topology: MeshTopology, observations, start: SimilarityTransform, *,
                iterations: int = 30, robust_scale_mm: float = 1.0, fit_scale: bool = True,
                correlation_px: float = 1.0, step_tolerance: float = 1e-2, executor=None,
                edge_masks=None) -> Refinement:
    """Local pose refinement on the point-to-ray distances (default mode).

    ICP-style Gauss--Newton: each round matches every contour pixel to its
    nearest projected silhouette point (as F_pose does, silhouette sampled
    along the contour edges) and takes one robust (soft-L1, iteratively
    reweighted) Gauss--Newton step with an analytic Jacobian, until the step
    is below ``step_tolerance`` (deg and mm).

    The residual of contour pixel ``k`` is the component of the paper's
    point-to-ray vector ``S_k - C_k`` normal to the silhouette: along
    ``m_k = d_k x e_k / |d_k x e_k|`` (``d_k`` the pixel's ray, ``e_k`` the
    direction of the contour edge its silhouette point lies on). The
    tangential component only says which sample of the edge was nearest
    (sampling, not misfit); leaving it out is what makes a round converge
    like point-to-plane ICP instead of crawling like point-to-point.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Model-frame vertices of the (fixed) shape.
    topology : MeshTopology
    observations : sequence of ContourObservation
    start : SimilarityTransform
    iterations : int
        Maximum matching rounds.
    robust_scale_mm : float, mm
        Soft-L1 scale: residuals beyond it count linearly, not quadratically.
    fit_scale : bool
        Optimise the scale too (7 parameters) or keep ``start``'s (6).
    correlation_px : float, px
        Contour pixels closer than this are not independent (the edge
        detector's smoothing correlates them): the covariance is multiplied
        by it.
    step_tolerance : float, deg and mm
        Convergence: largest rotation (deg) and translation (mm) of a step.
    executor : concurrent.futures.Executor, optional
        Runs the views of a round in parallel (the compiled round releases
        the GIL); default: one after the other.
    edge_masks : sequence of (E,) bool or None, optional
        Per observation, the interior edges of ``topology`` whose contour
        edges may be silhouette points (e.g. the outer outline of a solid
        object); default: all.

    Returns
    -------
    Refinement
    """
    vertices = as_array("vertices", vertices, (topology.n_vertices, 3))
    iterations = positive_int("iterations", iterations)
    robust_scale_mm = positive("robust_scale_mm", robust_scale_mm)
    correlation_px = positive("correlation_px", correlation_px)
    if not isinstance(topology, MeshTopology):
        raise ValueError(f"topology: expected MeshTopology, got {type(topology).__name__}")
    observations = list(observations)
    if not observations or not all(isinstance(o, ContourObservation) for o in observations):
        raise ValueError("observations: expected a non-empty sequence of ContourObservation")
    if not isinstance(start, SimilarityTransform):
        raise ValueError(f"start: expected SimilarityTransform, got {type(start).__name__}")
    n_parameters = 7 if fit_scale else 6
    faces = topology.faces.astype(np.uint64)
    edge_masks = [None] * len(observations) if edge_masks is None else list(edge_masks)
    if len(edge_masks) != len(observations):
        raise ValueError(f"edge_masks: expected one per observation ({len(observations)}), got {len(edge_masks)}")
    view_edges = {}
    for index, mask in enumerate(edge_masks):
        kept = slice(None) if mask is None else as_array(f"edge_masks[{index}]", mask, (len(topology.edges),),
                                                         dtype=bool)
        view_edges[id(observations[index])] = (faces, topology.edges[kept].astype(np.uint64),
                                               topology.edge_faces[kept].astype(np.uint64))
    pose, last_round, matching_s = start, None, 0.0
    for round_index in range(1, iterations + 1):
        started = time.perf_counter()
        world = np.ascontiguousarray(pose.apply(vertices))

        def view_round(observation):
            # One compiled pass per view: silhouette, matching, normal equations.
            terms = (np.zeros((n_parameters, n_parameters)), np.zeros(n_parameters))
            return terms, gauss_newton_view(
                world, *view_edges[id(observation)], observation.view.source, observation.projection, observation.contour,
                observation.rays.origins, observation.rays.directions, EDGE_SAMPLE_SPACING_MM,
                pose.translation, robust_scale_mm, *terms)

        # The kernel releases the GIL: the views run in parallel on an executor.
        rounds = list(executor.map(view_round, observations) if executor is not None
                      else map(view_round, observations))
        matching_s += time.perf_counter() - started
        if any(view[-1] < 0 for _, view in rounds) or sum(view[-1] for _, view in rounds) <= n_parameters:
            break
        hessian = sum(terms[0] for terms, _ in rounds)
        gradient = sum(terms[1] for terms, _ in rounds)
        views = [view[:-2] for _, view in rounds]
        weighted, used = sum(view[-2] for _, view in rounds), sum(view[-1] for _, view in rounds)
        last_round = (views, hessian, weighted, used)
        # The damped normal equations of the world-axes rotation omega about the
        # model origin, the translation tau and the scale factor.
        damping = 1e-9 * np.trace(hessian) / n_parameters
        try:
            step = -np.linalg.solve(hessian + damping * np.eye(n_parameters), gradient)
        except np.linalg.LinAlgError:
            break
        pose = SimilarityTransform(Rotation.from_rotvec(step[0:3]) * pose.rotation, pose.translation + step[3:6],
                                   pose.scale * (1.0 + (step[6] if fit_scale else 0.0)))
        if np.degrees(np.abs(step[0:3])).max() < step_tolerance and np.abs(step[3:6]).max() < step_tolerance:
            break
    if last_round is None:
        return Refinement(pose, np.zeros((6, 6)), np.zeros((6, 6)), None, np.inf, round_index, round_index,
                          matching_s)
    views, hessian, weighted, used = last_round
    matches = [Correspondences(ends, np.column_stack([1.0 - along, along]), points, pixels, nearest, distances)
               for ends, along, points, pixels, nearest, distances in views]
    median = float(np.median(np.concatenate([m.distances for m in matches])))
    return Refinement(pose, _pose_covariance(hessian, weighted, used, n_parameters, correlation_px),
                      _pose_information(hessian, used), matches, median, round_index, round_index, matching_s)


def _pose_information(hessian, used) -> np.ndarray:
    """``H / n`` reordered to (translation, rotation), 6 x 6; a fitted scale's Schur complement (it re-fits)."""
    rigid = hessian[:6, :6]
    if len(hessian) == 7 and hessian[6, 6] > 0:
        rigid = rigid - np.outer(hessian[:6, 6], hessian[6, :6]) / hessian[6, 6]
    order = [3, 4, 5, 0, 1, 2]
    information = rigid[np.ix_(order, order)] / used
    return information if np.all(np.isfinite(information)) else np.zeros((6, 6))


def _pose_covariance(hessian, weighted, used, n_parameters, correlation_px) -> np.ndarray:
    """``s^2 H^-1`` reordered to (translation, rotation), 6 x 6 (a fitted scale marginalised out)."""
    dof = used - n_parameters
    if dof <= 0:
        return np.zeros((6, 6))
    variance = weighted / dof * correlation_px
    try:
        inverse = np.linalg.inv(hessian)
    except np.linalg.LinAlgError:
        return np.zeros((6, 6))
    order = [3, 4, 5, 0, 1, 2]
    covariance = variance * inverse[np.ix_(order, order)]
    return covariance if np.all(np.isfinite(covariance)) else np.zeros((6, 6))

