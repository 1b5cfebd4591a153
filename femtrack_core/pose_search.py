"""Global pose search: the paper's genetic algorithm over a pose's parameters (Sect. 2.3.1).

Each individual is a local increment of the start pose (three Euler angles,
deg; a translation, mm; a scale change), as in
:meth:`~femtrack_core.transform.SimilarityTransform.perturbed`; its fitness
is F_pose (Eq. 5), evaluated for the whole population at once by
:func:`~femtrack_core.cost.silhouette_cost`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.cost import silhouette_cost
from femtrack_core.ga import GAConfig, minimise_ga
from femtrack_core.kernels import posed_vertices
from femtrack_core.silhouette import MeshTopology
from femtrack_core.transform import SimilarityTransform, euler_quaternions


@dataclass(frozen=True)
class PoseSearch:
    """Result of :func:`search_pose_ga`.

    Attributes
    ----------
    pose : SimilarityTransform
        The best individual, model frame to world.
    generations, evaluations : int
        GA generations and cost evaluations run.
    matching_s : float, s
        Time spent in the cost (silhouettes and their matching).
    """

    pose: SimilarityTransform
    generations: int
    evaluations: int
    matching_s: float


def search_pose_ga(vertices, topology: MeshTopology, observations, start: SimilarityTransform,
                   rng: np.random.Generator, *, config: GAConfig, half_range, silhouette: str,
                   fit_scale: bool, executor=None) -> PoseSearch:
    """Minimise F_pose with the GA around ``start``.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Model-frame vertices of the shape.
    topology : MeshTopology
    observations : sequence of ContourObservation
    start : SimilarityTransform
        Centre of the initial population.
    rng : numpy.random.Generator
    config : GAConfig
    half_range : (7,) float
        Initial spread: deg, deg, deg, mm, mm, mm, scale.
    silhouette : {"contour_vertices", "contour_edges"}
    fit_scale : bool
        Search the scale too; otherwise its gene is held at 0 (the GA still
        draws it, harmlessly, so a seed gives the same draws either way).
    executor : concurrent.futures.Executor, optional
        Threads for the cost of each generation (two halves of the
        population); the result does not depend on it.

    Returns
    -------
    PoseSearch
    """
    if not isinstance(start, SimilarityTransform):
        raise ValueError(f"start: expected SimilarityTransform, got {type(start).__name__}")
    half_range = as_array("half_range", half_range, (7,))
    gene_mask = np.array([1, 1, 1, 1, 1, 1, 1 if fit_scale else 0], dtype=float)
    matching_s = 0.0

    def objective(deltas):
        nonlocal matching_s
        started = time.perf_counter()
        deltas = deltas * gene_mask
        posed, valid = posed_population(vertices, start, deltas)
        costs = np.full(len(deltas), np.inf)
        costs[valid] = silhouette_cost(posed[valid], topology, observations, silhouette=silhouette,
                                       executor=executor)
        matching_s += time.perf_counter() - started
        return costs

    result = minimise_ga(objective, np.zeros(7), half_range, rng, config)
    return PoseSearch(start.perturbed(result.best * gene_mask), result.generations, result.evaluations, matching_s)


def posed_population(vertices, start: SimilarityTransform, deltas) -> tuple[np.ndarray, np.ndarray]:
    """World vertices of a population of poses near ``start``.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Model-frame vertices.
    start : SimilarityTransform
    deltas : (P, 7) float
        Local increments as in :meth:`SimilarityTransform.perturbed`.

    Returns
    -------
    posed : (P, V, 3) float, mm
    valid : (P,) bool
        False where the scale would not be positive (those rows are garbage).
    """
    deltas = as_array("deltas", deltas, (None, 7))
    # As SimilarityTransform.perturbed, batched; without libm's sin/cos or
    # BLAS, so that the GA sees the same bits on every machine.
    rotations = (start.rotation * Rotation.from_quat(euler_quaternions(deltas[:, :3]))).as_matrix()
    scales = start.scale + deltas[:, 6]
    translations = start.translation + deltas[:, 3:6]
    return posed_vertices(vertices, rotations, scales, translations), scales > 0
