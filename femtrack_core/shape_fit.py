"""Shape optimisation at t = 0 (paper Sect. 2.3.2): the SSM weights minimising F_shape (Eq. 6)."""

from __future__ import annotations

import numpy as np

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.cost import match_views
from femtrack_core.reproducible import solve_spd
from femtrack_core.silhouette import MeshTopology
from femtrack_core.transform import SimilarityTransform


def fit_shape(model, topology: MeshTopology, observations, pose: SimilarityTransform, weights, *,
              silhouette: str = "contour_vertices", iterations: int = 10, noise_mm: float = 1.0,
              robust_scale_mm: float | None = None) -> np.ndarray:
    """SSM weights minimising F_shape (Eq. 6) at a fixed pose.

    Each iteration matches contour pixels to silhouette points as F_shape
    does, moves every matched silhouette point to the closest point of its
    contour ray (``C_k``), and solves in closed form for the weights whose
    instance best reaches those targets under the Gaussian shape prior
    (ridge regression, prior weight ``noise_mm^2 / variance``). The weights
    with the lowest F_shape over the iterations are returned.

    Parameters
    ----------
    model : ShapeModel
    topology : MeshTopology
    observations : sequence of ContourObservation
    pose : SimilarityTransform
    weights : (M,) float, mm
        Start weights.
    silhouette : {"contour_vertices", "contour_edges"}
    iterations : int
    noise_mm : float, mm
    robust_scale_mm : float or None
        If given, correspondences are re-weighted by the soft-L1 weight
        ``1 / sqrt(1 + (D / scale)^2)`` (iteratively reweighted least squares).

    Returns
    -------
    weights : (M,) float, mm
    """
    weights = as_array("weights", weights, (len(model.variances),))
    noise = positive("noise_mm", noise_mm)
    inverse_pose = pose.inverse()
    modes = np.asarray(model.modes, dtype=float)                 # (M, V, 3)
    prior = noise ** 2 / np.asarray(model.variances, dtype=float)
    best_weights, best_cost = weights.copy(), np.inf
    for _ in range(positive_int("iterations", iterations)):
        vertices = model.instance(weights)
        matches = match_views(pose.apply(vertices), topology, observations, silhouette)
        if matches is None:
            break
        cost = sum(m.distances.sum() for m in matches)
        if cost < best_cost:
            best_weights, best_cost = weights.copy(), cost
        design, target, row_weights = [], [], []
        for match, observation in zip(matches, observations):
            ids, mix = match.vertex_ids[match.nearest], match.vertex_weights[match.nearest]
            points = np.einsum("ki,kij->kj", mix, pose.apply(vertices)[ids])
            rays = observation.rays
            along = np.einsum("ij,ij->i", points - rays.origins, rays.directions)
            closest = inverse_pose.apply(rays.origins + along[:, None] * rays.directions)
            mean_points = np.einsum("ki,kij->kj", mix, np.asarray(model.mean)[ids])
            design.append(np.einsum("ki,mkij->kjm", mix, modes[:, ids]).reshape(-1, len(prior)))
            target.append((closest - mean_points).ravel())
            scale = 1.0 if robust_scale_mm is None else 1.0 / np.sqrt(1.0 + (match.distances / robust_scale_mm) ** 2)
            row_weights.append(np.repeat(scale * np.ones(len(ids)), 3))
        design, target, row_weights = np.concatenate(design), np.concatenate(target), np.concatenate(row_weights)
        # einsum and Cholesky, not BLAS and LAPACK: the same weights on every machine.
        normal = np.einsum("ki,kj->ij", design, row_weights[:, None] * design) + np.diag(prior)
        weights = solve_spd(normal, np.einsum("ki,k->i", design, row_weights * target))
    vertices = model.instance(weights)
    matches = match_views(pose.apply(vertices), topology, observations, silhouette)
    if matches is not None and sum(m.distances.sum() for m in matches) < best_cost:
        best_weights = weights
    return best_weights

