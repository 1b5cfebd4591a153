"""Numba kernels of the silhouette cost F (:mod:`femtrack_core.cost`).

* :func:`nearest_neighbours`: the exact Euclidean nearest 2D point of many
  queries, the matching step of F.
* :func:`population_costs`: F (Eq. 5) of a whole population of posed meshes
  in all views at once (its two halves in two threads if given an executor;
  the kernel releases the GIL): silhouette,
  projection, matching and point-to-ray distances in one compiled pass, with
  no Python-level work per individual. It repeats the arithmetic of the NumPy
  reference (:func:`~femtrack_core.cost.match_view`), so the costs agree to
  rounding (only the summation order of the distances differs).
* :func:`posed_vertices`: a population of similarity transforms applied to
  a mesh, in a fixed order of operations (no BLAS).
* :func:`gauss_newton_view`: one view's matching round of the default mode's
  local optimiser (:func:`femtrack_core.local_optimiser.refine_pose`): the same
  silhouette samples and matches as ``match_view``, plus the robust
  Gauss--Newton normal equations of the point-to-ray residuals.

The nearest-neighbour search they share is in :mod:`femtrack_core._nearest`.
"""

from __future__ import annotations

import numba
import numpy as np

from femtrack_core import _nearest
from femtrack_core._checks import as_array, positive

#: Smallest projective depth of a point in front of the source, as in
#: :meth:`femtrack_core.geometry.XRayView.in_front`.
_MIN_DEPTH = 1e-12


def nearest_neighbours(points, queries) -> np.ndarray:
    """Index of the nearest point for each query (exact, Euclidean, 2D).

    Parameters
    ----------
    points : (J, 2) float
        Candidate points ``(u, v)``, ``J >= 1``.
    queries : (K, 2) float
        Query points ``(u, v)``. Any order gives the same answer; Z order
        (neighbouring queries next to each other, runs of them in one
        :data:`femtrack_core._nearest.TILE_PX` tile) is fastest.

    Returns
    -------
    nearest : (K,) int64
        Index into ``points`` of each query's nearest point; among points at
        exactly the same distance from a query, the lowest index.

    Raises
    ------
    ValueError
        If an argument is not a finite (N, 2) array or ``points`` is empty.
    """
    points = as_array("points", points, (None, 2))
    queries = as_array("queries", queries, (None, 2))
    if len(points) == 0:
        raise ValueError("points: expected at least 1 point, got 0")
    return _nearest.nearest_neighbours(np.ascontiguousarray(points), np.ascontiguousarray(queries))


def population_costs(vertices, faces, edges, edge_faces, sources, projections, contours, view_starts,
                     ray_origins, ray_directions, *, edge_spacing_mm: float | None = None,
                     executor=None) -> np.ndarray:
    """``F = sum_n sum_k D_k`` of each mesh of a population over N views.

    For each mesh and view: the contour edges seen from the view's source
    (edges between a face turned towards the source and one turned away),
    their silhouette points, the nearest projected silhouette point of every
    contour pixel of the view, and the sum of that point's distances to the
    pixels' rays.

    Parameters
    ----------
    vertices : (P, V, 3) float, mm
        World vertex positions of P meshes of the same topology.
    faces : (F, 3) int
        Triangles, counter-clockwise seen from outside.
    edges : (E, 2) int
        Vertex ids of the interior edges.
    edge_faces : (E, 2) int
        The two faces adjacent to each edge.
    sources : (N, 3) float, mm
        X-ray source of each view.
    projections : (N, 3, 4) float
        Projection matrix of each view (:meth:`XRayView.as_projection_matrix`):
        world mm to pixels, third homogeneous coordinate positive in front of
        the source.
    contours : (K, 2) float
        Contour pixels ``(u, v)`` of all views, view after view.
    view_starts : (N + 1,) int
        View ``n``'s pixels are ``contours[view_starts[n]:view_starts[n + 1]]``
        (``view_starts[0] = 0``, ``view_starts[N] = K``, non-decreasing).
    ray_origins : (K, 3) float, mm
        Start point of each contour pixel's ray.
    ray_directions : (K, 3) float, unit
        Unit direction of each contour pixel's ray.
    edge_spacing_mm : float or None, mm
        ``None``: the silhouette points are the vertices of the contour edges
        (the paper). A spacing: samples along every contour edge, its two end
        points included, ``ceil(length / spacing)`` equal segments (at least
        one), as :func:`~femtrack_core.silhouette.sample_contour_edges`.
    executor : concurrent.futures.Executor, optional
        Evaluates the two halves of the population in two of its threads
        (e.g. the tracker's two view threads); ``None``: in this thread. The
        costs are the same either way: each is computed by one thread alone.

    Returns
    -------
    costs : (P,) float, mm
        ``inf`` for a mesh without silhouette points in a view or with one on
        or behind a view's source plane.

    Raises
    ------
    ValueError
        If an argument has the wrong shape, is not finite or an index is out
        of range.
    """
    vertices = as_array("vertices", vertices, (None, None, 3))
    faces = _indices("faces", faces, 3, vertices.shape[1])
    edges = _indices("edges", edges, 2, vertices.shape[1])
    edge_faces = _indices("edge_faces", edge_faces, 2, len(faces))
    if len(edge_faces) != len(edges):
        raise ValueError(f"edge_faces: expected {len(edges)} rows (one per edge), got {len(edge_faces)}")
    sources = as_array("sources", sources, (None, 3))
    projections = as_array("projections", projections, (len(sources), 3, 4))
    contours = as_array("contours", contours, (None, 2))
    starts = np.asarray(view_starts)
    if (starts.shape != (len(sources) + 1,) or starts.dtype.kind not in "iu" or starts[0] != 0
            or starts[-1] != len(contours) or np.any(np.diff(starts) < 0)):
        raise ValueError(f"view_starts: expected {len(sources) + 1} non-decreasing integers from 0 to "
                         f"{len(contours)}, got {starts.tolist()}")
    ray_origins = as_array("ray_origins", ray_origins, (len(contours), 3))
    ray_directions = as_array("ray_directions", ray_directions, (len(contours), 3))
    spacing = 0.0 if edge_spacing_mm is None else positive("edge_spacing_mm", edge_spacing_mm)
    vertices, *arrays = (np.ascontiguousarray(a) for a in (vertices, faces, edges, edge_faces, sources, projections,
                                                          contours, starts.astype(np.int64), ray_origins,
                                                          ray_directions))
    if executor is None or len(vertices) < 2:
        return _population_costs(vertices, *arrays, spacing)
    # Threads that sleep between generations, not Numba's OpenMP pool, whose
    # spinning threads made a GA frame ~1.4x slower on two busy cores.
    half = len(vertices) // 2
    return np.concatenate(list(executor.map(lambda part: _population_costs(part, *arrays, spacing),
                                            (vertices[:half], vertices[half:]))))


def _indices(name: str, value, width: int, bound: int) -> np.ndarray:
    """Check an (N, width) array of integer ids in ``[0, bound)``; return it as uint64.

    Unsigned, because Numba then skips the negative-index wraparound on
    every lookup (about a sixth of the time of the face loop).
    """
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name}: expected shape (N, {width}), got {array.shape}")
    if array.dtype.kind not in "iu":
        raise ValueError(f"{name}: expected integer ids, got dtype {array.dtype}")
    if array.size and (array.min() < 0 or array.max() >= bound):
        raise ValueError(f"{name}: expected ids in [0, {bound}), got [{array.min()}, {array.max()}]")
    return array.astype(np.uint64, copy=False)


@numba.njit(nogil=True, cache=True)
def _facing(mesh, faces, sources):
    """(N, F) 0/1: face turned towards each of N sources (as in ``contour_edge_mask``).

    Each face's normal is computed once and tested against every source.
    """
    # uint8 rather than bool: Numba loads and compares bytes faster than i1 flags.
    facing = np.empty((len(sources), len(faces)), dtype=np.uint8)
    for f in range(len(faces)):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = mesh[a, 0], mesh[a, 1], mesh[a, 2]
        e1x, e1y, e1z = mesh[b, 0] - ax, mesh[b, 1] - ay, mesh[b, 2] - az
        e2x, e2y, e2z = mesh[c, 0] - ax, mesh[c, 1] - ay, mesh[c, 2] - az
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        for n in range(len(sources)):
            facing[n, f] = (nx * (ax - sources[n, 0]) + ny * (ay - sources[n, 1]) + nz * (az - sources[n, 2])) < 0.0
    return facing


@numba.njit(nogil=True, cache=True)
def _silhouette_points(mesh, edges, edge_faces, facing, spacing):
    """(J, 3) silhouette points of one view: contour-edge vertices (``spacing == 0``) or edge samples."""
    if spacing == 0.0:
        # Unique vertices in increasing id order, as np.unique gives them.
        used = np.zeros(len(mesh), dtype=np.uint8)
        for e in range(len(edges)):
            if facing[edge_faces[e, 0]] != facing[edge_faces[e, 1]]:
                used[edges[e, 0]] = 1
                used[edges[e, 1]] = 1
        points = np.empty((used.sum(), 3))
        j = 0
        for vertex in range(len(mesh)):
            if used[vertex]:
                points[j, 0], points[j, 1], points[j, 2] = mesh[vertex, 0], mesh[vertex, 1], mesh[vertex, 2]
                j += 1
        return points
    return _edge_samples(mesh, edges, edge_faces, facing, spacing)[2]


@numba.njit(nogil=True, cache=True)
def _edge_samples(mesh, edges, edge_faces, facing, spacing):
    """Samples along one view's contour edges: end vertex ids (J, 2), position along (J,), points (J, 3).

    As :func:`~femtrack_core.silhouette.sample_contour_edges`: every contour
    edge in ``ceil(length / spacing)`` equal segments (at least one), both
    end points included.
    """
    contour = np.empty(len(edges), dtype=np.int64)
    segments = np.empty(len(edges), dtype=np.int64)
    n_contour, total = 0, 0
    for e in range(len(edges)):
        if facing[edge_faces[e, 0]] != facing[edge_faces[e, 1]]:
            a, b = edges[e, 0], edges[e, 1]
            length = np.sqrt((mesh[b, 0] - mesh[a, 0]) ** 2 + (mesh[b, 1] - mesh[a, 1]) ** 2
                             + (mesh[b, 2] - mesh[a, 2]) ** 2)
            contour[n_contour] = e
            segments[n_contour] = max(int(np.ceil(length / spacing)), 1)
            total += segments[n_contour] + 1
            n_contour += 1
    ends = np.empty((total, 2), dtype=np.int64)
    along = np.empty(total)
    points = np.empty((total, 3))
    j = 0
    for i in range(n_contour):
        a, b = edges[contour[i], 0], edges[contour[i], 1]
        for step in range(segments[i] + 1):
            t = step / segments[i]
            ends[j, 0], ends[j, 1], along[j] = a, b, t
            for axis in range(3):
                points[j, axis] = (1.0 - t) * mesh[a, axis] + t * mesh[b, axis]
            j += 1
    return ends, along, points


@numba.njit(nogil=True, cache=True)
def _view_cost(points, source, projection, contour, ray_origins, ray_directions, runs):
    """One view's F for silhouette ``points`` (``inf`` where match_view returns None).

    ``runs``: :func:`femtrack_core._nearest.runs` of ``contour``.
    """
    if len(points) == 0:
        return np.inf
    # Project as XRayView.project does: the inverse detector frame (the
    # matrix's left block) applied to the offset from the source.
    pixels = np.empty((len(points), 2))
    for j in range(len(points)):
        dx, dy, dz = points[j, 0] - source[0], points[j, 1] - source[1], points[j, 2] - source[2]
        depth = projection[2, 0] * dx + projection[2, 1] * dy + projection[2, 2] * dz
        if not depth > _MIN_DEPTH:
            return np.inf
        pixels[j, 0] = (projection[0, 0] * dx + projection[0, 1] * dy + projection[0, 2] * dz) / depth
        pixels[j, 1] = (projection[1, 0] * dx + projection[1, 1] * dy + projection[1, 2] * dz) / depth
    nearest = np.empty(len(contour), dtype=np.int64)
    _nearest.match(_nearest.grid(pixels), contour, runs, nearest)
    total = 0.0
    for k in range(len(contour)):
        j = nearest[k]
        ox = points[j, 0] - ray_origins[k, 0]
        oy = points[j, 1] - ray_origins[k, 1]
        oz = points[j, 2] - ray_origins[k, 2]
        along = ox * ray_directions[k, 0] + oy * ray_directions[k, 1] + oz * ray_directions[k, 2]
        rx = ox - along * ray_directions[k, 0]
        ry = oy - along * ray_directions[k, 1]
        rz = oz - along * ray_directions[k, 2]
        total += np.sqrt(rx * rx + ry * ry + rz * rz)
    return total


@numba.njit(nogil=True, cache=True)
def _population_costs(vertices, faces, edges, edge_faces, sources, projections, contours, view_starts,
                      ray_origins, ray_directions, spacing):
    """Kernel of :func:`population_costs` (``spacing == 0``: contour-edge vertices)."""
    runs = [_nearest.runs(contours[view_starts[n]:view_starts[n + 1]]) for n in range(len(sources))]
    costs = np.empty(len(vertices))
    for p in range(len(vertices)):
        facing = _facing(vertices[p], faces, sources)
        cost = 0.0
        for n in range(len(sources)):
            first, last = view_starts[n], view_starts[n + 1]
            cost += _view_cost(_silhouette_points(vertices[p], edges, edge_faces, facing[n], spacing),
                               sources[n], projections[n], contours[first:last],
                               ray_origins[first:last], ray_directions[first:last], runs[n])
        costs[p] = cost
    return costs


def posed_vertices(vertices, rotations, scales, translations) -> np.ndarray:
    """``scales[p] * rotations[p] @ x + translations[p]`` for every vertex ``x`` and pose ``p``.

    The same multiplications and additions in the same order on every CPU
    (NumPy's ``@`` goes through BLAS, whose rounding depends on the CPU and
    the thread count; see :mod:`femtrack_core.reproducible`), and faster than
    ``einsum``.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    rotations : (P, 3, 3) float
    scales : (P,) float
    translations : (P, 3) float, mm

    Returns
    -------
    posed : (P, V, 3) float, mm
    """
    vertices = as_array("vertices", vertices, (None, 3))
    rotations = as_array("rotations", rotations, (None, 3, 3))
    scales = as_array("scales", scales, (len(rotations),))
    translations = as_array("translations", translations, (len(rotations), 3))
    return _posed_vertices(np.ascontiguousarray(vertices), np.ascontiguousarray(rotations), scales,
                           np.ascontiguousarray(translations))


@numba.njit(nogil=True, cache=True)
def _posed_vertices(vertices, rotations, scales, translations):
    posed = np.empty((len(rotations), len(vertices), 3))
    for p in range(len(rotations)):
        r = rotations[p]
        for i in range(len(vertices)):
            x, y, z = vertices[i, 0], vertices[i, 1], vertices[i, 2]
            for axis in range(3):
                posed[p, i, axis] = (scales[p] * (r[axis, 0] * x + r[axis, 1] * y + r[axis, 2] * z)
                                     + translations[p, axis])
    return posed


def gauss_newton_view(mesh, faces, edges, edge_faces, source, projection, contour, ray_origins, ray_directions,
                      spacing, centre, robust_scale, hessian, gradient):
    """One view's matching round of :func:`femtrack_core.local_optimiser.refine_pose`.

    Silhouette samples (as ``match_view`` with ``"contour_edges"``), the
    nearest sample of every contour pixel, its point-to-ray distance ``D_k``
    and the soft-L1 weighted Gauss--Newton terms of the normal residual
    ``r_k = m_k . (S_k - o_k)``, ``m_k = d_k x e_k / |d_k x e_k|``, added to
    ``hessian`` and ``gradient`` in place. It releases the GIL.

    The local optimiser calls it every round: the checks here are of shapes
    and dtypes only (no copies, no scans of the values); the values were
    checked where they entered (:class:`~femtrack_core.cost.ContourObservation`,
    :class:`~femtrack_core.silhouette.MeshTopology`, ``refine_pose``).

    Parameters
    ----------
    mesh : (V, 3) float64 C-contiguous, mm
        World vertices.
    faces, edges, edge_faces : (F, 3), (E, 2), (E, 2) uint64
        :class:`~femtrack_core.silhouette.MeshTopology` arrays.
    source : (3,) float64, mm
    projection : (3, 4) float64
    contour : (K, 2) float64, px
    ray_origins, ray_directions : (K, 3) float64
        The contour pixels' rays (unit directions).
    spacing : float, mm
        Sample spacing along the contour edges.
    centre : (3,) float64, mm
        Point the rotation is about (the model origin in the world).
    robust_scale : float, mm
        Soft-L1 scale.
    hessian : (n, n) float64, modified in place
    gradient : (n,) float64, modified in place
        ``n = 6`` (world-axes rotation and translation) or 7 (and scale).

    Returns
    -------
    ends, along, points, pixels, nearest, distances, weighted, used
        The samples (their edge's two vertices, the fraction along it, the
        world point), their projections, each pixel's nearest sample and
        ``D_k``, ``sum w r^2`` and the number of residuals used (pixels whose
        edge is parallel to the ray are skipped); ``used = -1`` if the view
        has no silhouette or a sample on or behind the source plane.
    """
    n = len(gradient)
    expected = {"mesh": (mesh, (len(mesh), 3), np.float64), "faces": (faces, (len(faces), 3), np.uint64),
                "edges": (edges, (len(edges), 2), np.uint64), "edge_faces": (edge_faces, (len(edges), 2), np.uint64),
                "source": (source, (3,), np.float64), "projection": (projection, (3, 4), np.float64),
                "contour": (contour, (len(contour), 2), np.float64),
                "ray_origins": (ray_origins, (len(contour), 3), np.float64),
                "ray_directions": (ray_directions, (len(contour), 3), np.float64),
                "centre": (centre, (3,), np.float64), "hessian": (hessian, (n, n), np.float64),
                "gradient": (gradient, (n,), np.float64)}
    for name, (array, shape, dtype) in expected.items():
        if not isinstance(array, np.ndarray) or array.shape != shape or array.dtype != dtype:
            raise ValueError(f"{name}: expected a {np.dtype(dtype).name} array of shape {shape}, got "
                             f"{getattr(array, 'dtype', type(array).__name__)} {np.shape(array)}")
    if n not in (6, 7):
        raise ValueError(f"gradient: expected 6 or 7 parameters, got {n}")
    return _gauss_newton_view(mesh, faces, edges, edge_faces, source, projection, contour, ray_origins,
                              ray_directions, float(spacing), centre, float(robust_scale), hessian, gradient)


@numba.njit(nogil=True, cache=True)
def _gauss_newton_view(mesh, faces, edges, edge_faces, source, projection, contour, ray_origins, ray_directions,
                       spacing, centre, robust_scale, hessian, gradient):
    """The compiled round of :func:`gauss_newton_view` (unchecked).

    Silhouette samples (as ``match_view`` with ``"contour_edges"``), the
    nearest sample of every contour pixel, its point-to-ray distance ``D_k``
    and the soft-L1 weighted Gauss--Newton terms of the normal residual
    ``r_k = m_k . (S_k - o_k)``, ``m_k = d_k x e_k / |d_k x e_k|``, added to
    ``hessian`` (n, n) and ``gradient`` (n,) in place (n = 6: world-axes
    rotation about ``centre`` and translation; n = 7: and scale).

    Returns ``(ends, along, points, pixels, nearest, distances, weighted, used)``:
    the samples (as :func:`_edge_samples`), their projections, each pixel's
    nearest sample and ``D_k``, ``sum w r^2`` and the number of residuals
    used (pixels whose edge is parallel to the ray are skipped); ``used = -1``
    if the view has no silhouette or a sample on or behind the source plane.
    """
    facing = _facing(mesh, faces, source.reshape(1, 3))[0]
    ends, along, points = _edge_samples(mesh, edges, edge_faces, facing, spacing)
    pixels = np.empty((len(points), 2))
    nearest = np.zeros(len(contour), dtype=np.int64)
    distances = np.full(len(contour), np.inf)
    if len(points) == 0:
        return ends, along, points, pixels, nearest, distances, 0.0, -1
    for j in range(len(points)):
        dx, dy, dz = points[j, 0] - source[0], points[j, 1] - source[1], points[j, 2] - source[2]
        depth = projection[2, 0] * dx + projection[2, 1] * dy + projection[2, 2] * dz
        if not depth > _MIN_DEPTH:
            return ends, along, points, pixels, nearest, distances, 0.0, -1
        pixels[j, 0] = (projection[0, 0] * dx + projection[0, 1] * dy + projection[0, 2] * dz) / depth
        pixels[j, 1] = (projection[1, 0] * dx + projection[1, 1] * dy + projection[1, 2] * dz) / depth
    _nearest.match(_nearest.grid(pixels), contour, _nearest.runs(contour), nearest)
    n_parameters = len(gradient)
    row = np.empty(7)
    weighted, used = 0.0, 0
    for k in range(len(contour)):
        j = nearest[k]
        ox, oy, oz = points[j, 0] - ray_origins[k, 0], points[j, 1] - ray_origins[k, 1], points[j, 2] - ray_origins[k, 2]
        dx, dy, dz = ray_directions[k, 0], ray_directions[k, 1], ray_directions[k, 2]
        t = ox * dx + oy * dy + oz * dz
        px, py, pz = ox - t * dx, oy - t * dy, oz - t * dz
        distances[k] = np.sqrt(px * px + py * py + pz * pz)
        # The residual's direction: normal to the ray and to the sample's contour edge.
        a, b = ends[j, 0], ends[j, 1]
        ex, ey, ez = mesh[b, 0] - mesh[a, 0], mesh[b, 1] - mesh[a, 1], mesh[b, 2] - mesh[a, 2]
        mx, my, mz = dy * ez - dz * ey, dz * ex - dx * ez, dx * ey - dy * ex
        norm = np.sqrt(mx * mx + my * my + mz * mz)
        if not norm > 1e-9 * np.sqrt(ex * ex + ey * ey + ez * ez):
            continue
        mx, my, mz = mx / norm, my / norm, mz / norm
        r = mx * ox + my * oy + mz * oz
        # Jacobian row: d r / d omega = lever x m, d r / d tau = m, d r / d scale = m . lever.
        lx, ly, lz = points[j, 0] - centre[0], points[j, 1] - centre[1], points[j, 2] - centre[2]
        row[0], row[1], row[2] = ly * mz - lz * my, lz * mx - lx * mz, lx * my - ly * mx
        row[3], row[4], row[5] = mx, my, mz
        row[6] = mx * lx + my * ly + mz * lz
        w = 1.0 / np.sqrt(1.0 + (r / robust_scale) ** 2)  # soft-L1 (IRLS) weight
        for p in range(n_parameters):
            gradient[p] += w * row[p] * r
            for q in range(n_parameters):
                hessian[p, q] += w * row[p] * row[q]
        weighted += w * r * r
        used += 1
    return ends, along, points, pixels, nearest, distances, weighted, used
