"""Model silhouettes as seen from an X-ray point source.

The silhouette of a triangle mesh seen from a source ``S`` is made of its
**contour edges** (the paper, Sect. 2.3.1, Fig. 3): edges shared by a triangle
facing the source and one facing away. The paper's silhouette points are the
vertices of those edges (:func:`contour_vertices`); the default mode samples
the edges themselves (:func:`sample_contour_edges`), which follows the outline
between vertices too.

Both take vertex positions in the world frame, so a transformed model (pose,
shape) is handled by transforming its vertices first. Batched variants take
``(P, V, 3)`` vertices so that a whole optimiser population is processed at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from femtrack_core import _coverage
from femtrack_core._checks import as_array, positive


@dataclass(frozen=True)
class MeshTopology:
    """Edge--face adjacency of a fixed triangle list, precomputed once per model.

    Attributes
    ----------
    faces : (F, 3) int
        Triangles, counter-clockwise seen from outside (outward normals).
    edges : (E, 2) int
        Vertex ids of the interior edges (shared by exactly two faces).
    edge_faces : (E, 2) int
        The two faces adjacent to each interior edge.
    boundary_edges : (B, 2) int
        Vertex ids of the edges with one adjacent face (an open mesh's rim,
        e.g. the proximal cut of a distal femur; empty if watertight).
    n_vertices : int
        Number of vertices the faces index.
    """

    faces: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    boundary_edges: np.ndarray
    n_vertices: int

    @classmethod
    def from_faces(cls, faces, n_vertices: int | None = None) -> "MeshTopology":
        """Build the adjacency of ``faces`` (F, 3) int.

        Boundary edges (one adjacent face, e.g. the proximal cut of a distal
        femur) are left out: by the paper's definition only an edge between a
        front- and a back-facing triangle is a contour edge.

        Raises
        ------
        ValueError
            If ``faces`` is not (F, 3) non-negative integers or an edge is
            shared by more than two faces (non-manifold mesh).
        """
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces: expected shape (F, 3) with F >= 1, got {faces.shape}")
        if faces.dtype.kind not in "iu" or faces.min() < 0:
            raise ValueError("faces: expected non-negative integer vertex ids")
        faces = faces.astype(np.int64)
        count = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
        if faces.max() >= count:
            raise ValueError(f"faces: expected vertex ids < n_vertices={count}, got {faces.max()}")
        half_edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        face_of = np.tile(np.arange(len(faces)), 3)
        keys = np.sort(half_edges, axis=1)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        keys, face_of = keys[order], face_of[order]
        unique, start, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
        if np.any(counts > 2):
            raise ValueError(f"faces: expected a manifold mesh, got {int(np.sum(counts > 2))} edges "
                             "shared by more than two faces")
        interior = counts == 2
        edge_faces = np.column_stack([face_of[start[interior]], face_of[start[interior] + 1]])
        return cls(faces, unique[interior], edge_faces, unique[counts == 1], count)


def face_normals(vertices) -> np.ndarray:
    """Unnormalised face normals.

    Parameters
    ----------
    vertices : (..., F, 3, 3) float, mm
        Triangle corner positions.

    Returns
    -------
    normals : (..., F, 3) float
        ``(v1 - v0) x (v2 - v0)`` (length = twice the area).
    """
    a = vertices[..., 1, :] - vertices[..., 0, :]
    b = vertices[..., 2, :] - vertices[..., 0, :]
    # The products of np.cross, in its order, without its axis shuffling (a hot path).
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def contour_edge_mask(vertices, topology: MeshTopology, source) -> np.ndarray:
    """Contour edges: shared by a triangle facing ``source`` and one facing away.

    Parameters
    ----------
    vertices : (V, 3) or (P, V, 3) float, mm
        World vertex positions (one mesh or a population of P meshes).
    topology : MeshTopology
    source : (3,) float, mm
        X-ray source position.

    Returns
    -------
    mask : (E,) or (P, E) bool
        True for the interior edges of ``topology`` that are contour edges.
    """
    vertices, batched = _as_vertices(vertices, topology)
    source = as_array("source", source, (3,))
    facing = _coverage.facing(np.ascontiguousarray(vertices), topology.faces, source)       # (P, F)
    mask = facing[:, topology.edge_faces[:, 0]] != facing[:, topology.edge_faces[:, 1]]
    return mask if batched else mask[0]


def contour_vertices(vertices, topology: MeshTopology, source) -> np.ndarray:
    """Silhouette point ids of the paper: vertices of the contour edges.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    topology : MeshTopology
    source : (3,) float, mm

    Returns
    -------
    ids : (J,) int
        Sorted unique vertex ids.
    """
    mask = contour_edge_mask(vertices, topology, source)
    return np.unique(topology.edges[mask])


def sample_contour_edges(vertices, topology: MeshTopology, source, spacing_mm: float = 0.5
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Points along the contour edges, about ``spacing_mm`` apart.

    The projected contour-edge polyline contains the exact outline of the
    polyhedral model; its vertices alone sample it only every edge length
    (several mm on a coarse SSM mesh), which biases the nearest-point matching
    of F_pose. Sampling the edges removes that bias.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    topology : MeshTopology
    source : (3,) float, mm
    spacing_mm : float, mm
        Largest distance between consecutive samples along an edge.

    Returns
    -------
    ends : (J, 2) int
        Vertex ids of the edge each sample lies on.
    weights : (J,) float
        Position along the edge: the point is
        ``(1 - w) * vertices[ends[:, 0]] + w * vertices[ends[:, 1]]``; each
        edge is sampled at ``w = 0, 1/n, ..., 1``.
    """
    vertices, _ = _as_vertices(vertices, topology)
    vertices = vertices[0]
    spacing_mm = positive("spacing_mm", spacing_mm)
    edges = topology.edges[contour_edge_mask(vertices, topology, source)]
    lengths = np.linalg.norm(vertices[edges[:, 1]] - vertices[edges[:, 0]], axis=1)
    segments = np.maximum(np.ceil(lengths / spacing_mm).astype(int), 1)
    counts = segments + 1
    edge_of = np.repeat(np.arange(len(edges)), counts)
    step = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return edges[edge_of], step / np.repeat(segments, counts)


def contour_outline(vertices, topology: MeshTopology, view, edge_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Coarse projected outline: the midpoint of every contour edge and its outward image normal.

    One point per contour edge is enough for what needs only the outline's
    whereabouts and orientation (a search band, an edge polarity), and far
    cheaper than :func:`sample_contour_edges`. At a contour edge the
    surface's normal (here the sum of its two faces' unit normals) is nearly
    perpendicular to the ray and, projected, points out of the projected
    bone: the direction in which the X-ray path length through the bone,
    hence a bones-bright image's intensity, *decreases*.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World vertex positions.
    topology : MeshTopology
    view : femtrack_core.geometry.XRayView
    edge_mask : (E,) bool, optional
        Only these interior edges (e.g. :func:`outer_contour_edges`).

    Returns
    -------
    pixels : (J, 2) float
        Projected midpoints ``(u, v)`` of the contour edges in front of the source.
    normals : (J, 2) float
        Unit outward normals ``(du, dv)``.
    """
    vertices, _ = _as_vertices(vertices, topology)
    vertices = vertices[0]
    contour = np.flatnonzero(contour_edge_mask(vertices, topology, view.source))
    if edge_mask is not None:
        contour = contour[np.asarray(edge_mask, dtype=bool)[contour]]
    edges = topology.edges[contour]
    middle = 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]])
    contour = contour[view.in_front(middle)]
    return _edge_outline(vertices, topology, view, contour)


def outer_contour_edges(vertices, topology: MeshTopology, view, *, probe_px: float = 1.5) -> np.ndarray:
    """The contour edges on the *outer* outline of the projection (not folds inside it).

    A contour edge is a fold of the surface as seen from the source; only
    those on the boundary of the projected mesh outline the shadow of a solid
    object (a metal implant shows no folds inside its shadow). An edge is
    outer when the pixel ``probe_px`` beyond its projected midpoint, along
    its outward normal, is covered by no triangle of the projected mesh.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        World vertex positions.
    topology : MeshTopology
    view : femtrack_core.geometry.XRayView
    probe_px : float, px

    Returns
    -------
    outer : (E,) bool
        True for the interior edges of ``topology`` that are outer contour edges.
    """
    found = _outer_contour(vertices, topology, view, probe_px)
    outer = np.zeros(len(topology.edges), dtype=bool)
    if found is not None:
        contour, _, _, uncovered = found
        outer[contour[uncovered]] = True
    return outer


def outer_outline(vertices, topology: MeshTopology, view, *, probe_px: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """``contour_outline(vertices, topology, view, outer_contour_edges(vertices, topology, view))``, in one pass.

    The outer outline's points and outward normals (the loss tests' and the
    polarity's outline), with the contour edges found and projected once.

    Returns
    -------
    pixels, normals : (J, 2) float
        As :func:`contour_outline`.
    """
    found = _outer_contour(vertices, topology, view, probe_px)
    if found is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    contour, pixels, normals, uncovered = found
    vertices = np.asarray(vertices, dtype=float)
    pairs = topology.edges[contour[uncovered]]
    front = view.in_front(0.5 * (vertices[pairs[:, 0]] + vertices[pairs[:, 1]]))
    return pixels[uncovered][front], normals[uncovered][front]


def _outer_contour(vertices, topology: MeshTopology, view, probe_px: float):
    """``(contour, pixels, normals, uncovered)`` of :func:`outer_contour_edges`: the contour edges' ids, their
    :func:`_edge_outline` and which are outer; ``None`` when none is (no contour, or a vertex behind the source)."""
    vertices, _ = _as_vertices(vertices, topology)
    vertices = vertices[0]
    probe_px = positive("probe_px", probe_px)
    contour = np.flatnonzero(contour_edge_mask(vertices, topology, view.source))
    front = view.in_front(vertices)
    if len(contour) == 0 or not np.all(front):
        return None
    pixels, normals = _edge_outline(vertices, topology, view, contour)
    corners = view.project(vertices)[topology.faces]                 # (F, 3, 2)
    top, left = np.floor(corners[..., 1].min()) - 2, np.floor(corners[..., 0].min()) - 2
    height = int(np.ceil(corners[..., 1].max() - top)) + 3
    width = int(np.ceil(corners[..., 0].max() - left)) + 3
    probes = np.rint(pixels + probe_px * normals - [left, top]).astype(np.int64)
    inside = (probes[:, 0] >= 0) & (probes[:, 0] < width) & (probes[:, 1] >= 0) & (probes[:, 1] < height)
    uncovered = np.ones(len(contour), dtype=bool)
    uncovered[inside] = _coverage.covered(np.ascontiguousarray(corners), float(top), float(left), height, width,
                                          probes[inside, 1].copy(), probes[inside, 0].copy()) == 0
    return contour, pixels, normals, uncovered


def _edge_outline(vertices, topology: MeshTopology, view, edges) -> tuple[np.ndarray, np.ndarray]:
    """Projected midpoints and unit outward image normals of the given interior edges."""
    pairs = topology.edges[edges]
    middle = 0.5 * (vertices[pairs[:, 0]] + vertices[pairs[:, 1]])
    normals = face_normals(vertices[topology.faces[topology.edge_faces[edges]]])      # (J, 2, 3)
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-300)
    pixels = view.project(middle)
    step = view.project(middle + normals.sum(axis=1)) - pixels
    return pixels, step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-300)


def _as_vertices(vertices, topology: MeshTopology) -> tuple[np.ndarray, bool]:
    """Validate (V, 3) or (P, V, 3) vertices; return (P, V, 3) and whether batched."""
    if not isinstance(topology, MeshTopology):
        raise ValueError(f"topology: expected MeshTopology, got {type(topology).__name__}")
    array = np.asarray(vertices, dtype=float)
    batched = array.ndim == 3
    array = as_array("vertices", array, (None, topology.n_vertices, 3) if batched else (topology.n_vertices, 3))
    return (array if batched else array[None]), batched
