"""The paper's silhouette-to-contour costs F_pose (Eq. 5) and F_shape (Eq. 6).

For each view ``n`` and each image contour pixel ``c_k``:

1. project the model's silhouette points ``S_j`` to pixels ``s_j``;
2. take the silhouette point ``S_k`` whose projection is nearest to ``c_k``
   (nearest in the image, as the paper does);
3. ``D_k`` is the distance from ``S_k`` to the ray from the source through
   ``c_k`` (the paper's ``|| C_k - S_k ||`` with ``C_k`` the closest point of
   the ray to ``S_k``).

``F = sum_n sum_k D_k`` over both views. F_pose minimises it over the pose and
F_shape over the SSM weights: the sum is the same, only the variables differ,
so one function evaluates both.

:func:`silhouette_cost` evaluates F for a whole population at once with the
compiled :func:`femtrack_core.kernels.population_costs`; :func:`match_view`
returns one mesh's full correspondences (for display and the shape fit). Both
match with the search of :func:`femtrack_core.kernels.nearest_neighbours`, so
they also break ties (equally near silhouette points) alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from femtrack_core._checks import as_array
from femtrack_core.geometry import Rays, XRayView
from femtrack_core.kernels import nearest_neighbours, population_costs
from femtrack_core.silhouette import MeshTopology, contour_edge_mask, sample_contour_edges


@dataclass(frozen=True)
class ContourObservation:
    """One view's calibrated geometry and its image contour.

    Attributes
    ----------
    view : XRayView
    contour : (K, 2) float
        Contour pixels ``(u, v)``.
    rays : Rays
        Back-projection of ``contour`` (derived; computed once per frame).
    projection : (3, 4) float
        ``view.as_projection_matrix()`` (derived; computed once per frame).
    """

    view: XRayView
    contour: np.ndarray
    rays: Rays = field(init=False, repr=False)
    projection: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.view, XRayView):
            raise ValueError(f"view: expected XRayView, got {type(self.view).__name__}")
        contour = as_array("contour", self.contour, (None, 2))
        if len(contour) < 3:
            raise ValueError(f"contour: expected at least 3 contour pixels, got {len(contour)}")
        object.__setattr__(self, "contour", contour)
        object.__setattr__(self, "rays", self.view.back_project(contour))
        object.__setattr__(self, "projection", self.view.as_projection_matrix())


@dataclass(frozen=True)
class Correspondences:
    """Contour pixels matched to silhouette points in one view.

    Every silhouette point is a convex combination of two mesh vertices, so
    that it can be re-evaluated for another pose or shape of the same mesh:
    ``point_j = sum_i vertex_weights[j, i] * vertices[vertex_ids[j, i]]``.

    Attributes
    ----------
    vertex_ids : (J, 2) int
        Mesh vertices of each silhouette point.
    vertex_weights : (J, 2) float
        Their weights (rows sum to 1; ``[1, 0]`` for a vertex silhouette point).
    silhouette_points : (J, 3) float, mm
        World silhouette points of the model.
    silhouette_pixels : (J, 2) float
        Their projections ``(u, v)``.
    nearest : (K,) int
        For each contour pixel, the index of its nearest projected silhouette point.
    distances : (K,) float, mm
        ``D_k``: distance of the matched silhouette point to the contour pixel's ray.
    """

    vertex_ids: np.ndarray
    vertex_weights: np.ndarray
    silhouette_points: np.ndarray
    silhouette_pixels: np.ndarray
    nearest: np.ndarray
    distances: np.ndarray

    def matched_points(self, vertices) -> np.ndarray:
        """The matched silhouette point of each contour pixel for other ``vertices`` (V, 3), (K, 3)."""
        ids, weights = self.vertex_ids[self.nearest], self.vertex_weights[self.nearest]
        return np.einsum("ki,kij->kj", weights, vertices[ids])


#: Silhouette rules: the contour edges' vertices (the paper) or samples along the edges.
SILHOUETTE_METHODS = ("contour_vertices", "contour_edges")

#: Spacing of the samples along contour edges, mm.
EDGE_SAMPLE_SPACING_MM = 0.5


def match_view(vertices, topology: MeshTopology, observation: ContourObservation, *,
               silhouette: str = "contour_vertices") -> Correspondences | None:
    """Match one view's contour pixels to the model silhouette (steps 1--3).

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World vertex positions of the posed model.
    topology : MeshTopology
    observation : ContourObservation
    silhouette : {"contour_vertices", "contour_edges"}
        Silhouette points: the vertices of the contour edges (the paper) or
        samples every :data:`EDGE_SAMPLE_SPACING_MM` along them.

    Returns
    -------
    Correspondences or None
        ``None`` if the model has no silhouette point, or one on or behind the
        source plane.
    """
    _check_silhouette(silhouette)
    if silhouette == "contour_vertices":
        vertex = np.unique(topology.edges[contour_edge_mask(vertices, topology, observation.view.source)])
        vertex_ids = np.column_stack([vertex, vertex])
        vertex_weights = np.column_stack([np.ones(len(vertex)), np.zeros(len(vertex))])
    else:
        vertex_ids, along = sample_contour_edges(vertices, topology, observation.view.source,
                                                 EDGE_SAMPLE_SPACING_MM)
        vertex_weights = np.column_stack([1.0 - along, along])
    points = np.einsum("ji,jik->jk", vertex_weights, vertices[vertex_ids])
    if len(points) == 0:
        return None
    if not np.all(observation.view.in_front(points)):
        return None
    pixels = observation.view.project(points)
    nearest = nearest_neighbours(pixels, observation.contour)
    distances = _point_to_ray(points[nearest], observation.rays)
    return Correspondences(vertex_ids, vertex_weights, points, pixels, nearest, distances)


def match_views(vertices, topology: MeshTopology, observations, silhouette: str = "contour_vertices"
                ) -> list[Correspondences] | None:
    """:func:`match_view` for every observation; ``None`` if a view has no silhouette.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World vertex positions of the posed model.
    topology : MeshTopology
    observations : sequence of ContourObservation
    silhouette : {"contour_vertices", "contour_edges"}

    Returns
    -------
    list of Correspondences, one per observation, or None
    """
    matches = [match_view(vertices, topology, o, silhouette=silhouette) for o in observations]
    return None if any(m is None for m in matches) else matches


def silhouette_cost(vertices, topology: MeshTopology, observations, *,
                    silhouette: str = "contour_vertices", executor=None) -> np.ndarray:
    """``F = sum_n sum_k D_k`` (mm) for one posed mesh or a population of them.

    Parameters
    ----------
    vertices : (V, 3) or (P, V, 3) float, mm
        World vertex positions.
    topology : MeshTopology
    observations : sequence of ContourObservation
        Usually the two views of a frame.
    silhouette : {"contour_vertices", "contour_edges"}
    executor : concurrent.futures.Executor, optional
        Threads for the two halves of a population (:func:`population_costs`).

    Returns
    -------
    cost : float or (P,) float, mm
        ``inf`` for a mesh whose silhouette is missing in a view or has a
        point on or behind a source (where :func:`match_view` returns None).
        Equal to the sum of :func:`match_view`'s distances up to rounding.
    """
    _check_silhouette(silhouette)
    if not isinstance(topology, MeshTopology):
        raise ValueError(f"topology: expected MeshTopology, got {type(topology).__name__}")
    array = np.asarray(vertices, dtype=float)
    batched = array.ndim == 3
    if array.ndim not in (2, 3) or array.shape[-2:] != (topology.n_vertices, 3):
        raise ValueError(f"vertices: expected shape (V, 3) or (P, V, 3) with V = {topology.n_vertices}, "
                         f"got {array.shape}")
    observations = _check_observations(observations)
    # population_costs checks the values (once for all views).
    costs = population_costs(
        array.reshape(-1, topology.n_vertices, 3), topology.faces, topology.edges, topology.edge_faces,
        [o.view.source for o in observations], [o.projection for o in observations],
        np.concatenate([o.contour for o in observations]),
        np.cumsum([0] + [len(o.contour) for o in observations]),
        np.concatenate([o.rays.origins for o in observations]),
        np.concatenate([o.rays.directions for o in observations]),
        edge_spacing_mm=EDGE_SAMPLE_SPACING_MM if silhouette == "contour_edges" else None, executor=executor)
    return costs if batched else float(costs[0])


def _check_silhouette(silhouette: str) -> None:
    if silhouette not in SILHOUETTE_METHODS:
        raise ValueError(f"silhouette: expected one of {SILHOUETTE_METHODS}, got {silhouette!r}")


def _check_observations(observations) -> list:
    observations = list(observations)
    if not observations or not all(isinstance(o, ContourObservation) for o in observations):
        raise ValueError("observations: expected a non-empty sequence of ContourObservation")
    return observations


def _point_to_ray(points: np.ndarray, rays: Rays) -> np.ndarray:
    """Perpendicular distance of ``points[k]`` from ray ``k`` (no re-validation: hot path)."""
    offset = points - rays.origins
    along = np.einsum("ij,ij->i", offset, rays.directions)
    return np.linalg.norm(offset - along[:, None] * rays.directions, axis=1)
