"""Errors of tracked femur poses and shapes against the truth (paper Sect. 3).

Pose errors are read in the femur's anatomical frame (Grood & Suntay 1983,
see :mod:`femtrack_core.anatomy`: X transepicondylar lateral -> medial, Y
anterior, Z epicondylar midpoint -> femoral-head centre, origin
mid-epicondylar). The *true* frame is the CT shape's (its landmarks, the long
axis of the subject's whole femur); the *tracked* frame is the tracked pose
applied to the anatomical frame of the tracked shape (for an SSM instance: its
landmarks and its own long axis, to the femoral head the SSM places from its
weights). The error is the motion taking the
true anatomical frame to the tracked one, read in the true frame's axes:
rotations about X, Y, Z (extrinsic ``"xyz"`` Euler angles, deg; for errors of
a few degrees the order hardly matters) and the displacement of the origin
along X, Y, Z (mm). Frame-definition differences between shapes therefore
show up as a constant offset per sequence, which the paper's *precision*
removes.

Statistics (per axis): bias = mean error; precision = SD of the errors
after subtracting each sequence's mean error (paper ref. [29]; the residuals
of all sequences pooled, ``ddof = 1``); median, IQR and 95th percentile of
``|error|``; Kruskal--Wallis tests between set-ups (``scipy.stats.kruskal``).

Shape: signed distances from the fitted mesh's vertices (posed, world) to the
true femur surface (the paper's CloudCompare point-to-facet distances):
positive outside the true bone, negative inside.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.stats import kruskal

from femtrack_core._checks import as_array
from femtrack_core.transform import SimilarityTransform

#: Names of the six error components, in column order.
AXES = ("rot_X", "rot_Y", "rot_Z", "trans_X", "trans_Y", "trans_Z")
#: Units of :data:`AXES`.
UNITS = ("deg", "deg", "deg", "mm", "mm", "mm")

#: Candidate triangles per query point in :func:`signed_surface_distances`.
_CANDIDATE_TRIANGLES = 24


def pose_error(estimate: SimilarityTransform, truth: SimilarityTransform, *,
               estimate_frame: SimilarityTransform | None = None,
               truth_frame: SimilarityTransform | None = None) -> np.ndarray:
    """Error of a pose in the true body frame (module docstring).

    The error is the motion taking the true body frame to the estimated one,
    read in the true frame's axes.

    Parameters
    ----------
    estimate, truth : SimilarityTransform
        Model frame -> world of the tracked and the true shape.
    estimate_frame, truth_frame : SimilarityTransform, optional
        Body frame -> model frame of each shape, e.g. the anatomical frames
        (:func:`~femtrack_core.anatomy.model_anatomical_frame`); default: the
        model frame itself.

    Returns
    -------
    error : (6,) float
        Rotations about X, Y, Z (deg, extrinsic ``"xyz"`` Euler angles), then
        the displacement of the origin along X, Y, Z (mm). A tracked pose's
        scale moves the tracked origin (counted in the translation) but is
        not a rotation.
    """
    identity = SimilarityTransform.identity()
    estimate_frame = identity if estimate_frame is None else estimate_frame
    truth_frame = identity if truth_frame is None else truth_frame
    for name, value in (("estimate", estimate), ("truth", truth), ("estimate_frame", estimate_frame),
                        ("truth_frame", truth_frame)):
        if not isinstance(value, SimilarityTransform):
            raise ValueError(f"{name}: expected SimilarityTransform, got {type(value).__name__}")
    true_axes = truth * truth_frame
    tracked_axes = estimate * estimate_frame
    rotation = true_axes.rotation.inv() * tracked_axes.rotation
    translation = true_axes.rotation.inv().apply(tracked_axes.translation - true_axes.translation)
    return np.concatenate([rotation.as_euler("xyz", degrees=True), translation])


def outline_edge_distances(image, view, world_vertices, topology, *, polarity: str, field_of_view=None,
                           band_px: float = 15.0, sigma: float = 2.0, low_threshold: float = 0.02,
                           high_threshold: float = 0.05, min_cosine: float = 0.5) -> np.ndarray:
    """How far a posed model's outline is from the image's edges: a fit measure that needs no segmentation.

    For each point of the model's projected *outer* outline
    (:func:`~femtrack_core.silhouette.outer_contour_edges`), the distance to
    the nearest Canny edge pixel within ``band_px`` whose gradient agrees with
    the outline's polarity (:func:`~femtrack_core.contours.band_edges` on the
    image read through its robust window). It scores any pose (ours, another
    tracker's) against the same image, with no threshold on grey levels.

    Parameters
    ----------
    image : (H, W) array
    view : XRayView
    world_vertices : (V, 3) float, mm
    topology : MeshTopology
    polarity : {"bright", "dark"}
        How the image shows the object.
    field_of_view : (H, W) bool, optional
    band_px, sigma, low_threshold, high_threshold, min_cosine
        The edge detector's settings (the tracker's defaults).

    Returns
    -------
    distances : (J,) float, px
        ``inf`` where no such edge lies within the band.
    """
    from femtrack_core.contours import band_edges
    from femtrack_core.imaging import IntensityWindow
    from femtrack_core.kernels import nearest_neighbours
    from femtrack_core.silhouette import outer_outline

    pixels, normals = outer_outline(world_vertices, topology, view)
    if len(pixels) == 0:
        raise ValueError("world_vertices: the model has no outline in the view")
    window = IntensityWindow.from_image(image, field_of_view, polarity=polarity)
    edges, _ = band_edges(image, pixels, normals, band_px=band_px, sigma=sigma, low_threshold=low_threshold,
                          high_threshold=high_threshold, min_cosine=min_cosine, mask=field_of_view,
                          intensity_window=window.as_endpoints())
    if len(edges) == 0:
        return np.full(len(pixels), np.inf)
    distances = np.linalg.norm(edges[nearest_neighbours(edges, pixels)] - pixels, axis=1)
    return np.where(distances <= band_px, distances, np.inf)


def precision(errors, sequence_ids) -> np.ndarray:
    """The paper's precision: SD of the errors after removing each sequence's mean.

    Parameters
    ----------
    errors : (N, C) float
        Per-frame errors (e.g. the six of :func:`pose_error`).
    sequence_ids : (N,) hashable
        Sequence (patient) of each row.

    Returns
    -------
    precision : (C,) float
        Pooled SD (``ddof = 1``) of the re-meaned errors; NaN with fewer than 2 rows.
    """
    residuals = remeaned(errors, sequence_ids)
    if len(residuals) < 2:
        return np.full(residuals.shape[1], np.nan)
    return residuals.std(axis=0, ddof=1)


def remeaned(errors, sequence_ids) -> np.ndarray:
    """Errors minus the mean error of their sequence, (N, C)."""
    errors = as_array("errors", errors, (None, None))
    sequence_ids = np.asarray(sequence_ids)
    if sequence_ids.shape != (len(errors),):
        raise ValueError(f"sequence_ids: expected shape ({len(errors)},), got {sequence_ids.shape}")
    residuals = errors.copy()
    for sequence in np.unique(sequence_ids):
        rows = sequence_ids == sequence
        residuals[rows] -= errors[rows].mean(axis=0)
    return residuals


def summarise_errors(errors, sequence_ids) -> dict:
    """Per-axis statistics of pose errors (module docstring).

    Parameters
    ----------
    errors : (N, 6) float
        :func:`pose_error` rows (deg, deg, deg, mm, mm, mm).
    sequence_ids : (N,) hashable

    Returns
    -------
    summary : dict
        Keys ``n``, and per statistic (``bias``, ``precision``,
        ``median_abs``, ``iqr_abs`` (q75 - q25), ``q25_abs``, ``q75_abs``,
        ``p95_abs``, ``max_abs``) a dict from :data:`AXES` to float.
    """
    errors = as_array("errors", errors, (None, len(AXES)))
    if len(errors) == 0:
        raise ValueError("errors: expected at least one row, got 0")
    magnitude = np.abs(errors)
    q25, median, q75, p95 = np.percentile(magnitude, [25, 50, 75, 95], axis=0)
    statistics = {"bias": errors.mean(axis=0), "precision": precision(errors, sequence_ids),
                  "median_abs": median, "iqr_abs": q75 - q25, "q25_abs": q25, "q75_abs": q75,
                  "p95_abs": p95, "max_abs": magnitude.max(axis=0)}
    return {"n": int(len(errors)),
            **{name: {axis: float(value) for axis, value in zip(AXES, values)} for name, values in statistics.items()}}


def kruskal_between(groups: dict) -> dict:
    """Kruskal--Wallis p-value per axis between groups of per-frame values.

    Parameters
    ----------
    groups : dict of str to (N_g, C) float
        E.g. set-up name -> re-meaned errors; at least two groups.

    Returns
    -------
    p_values : dict of int to float
        Column -> p-value; 1.0 where every value of every group is identical
        (no evidence of a difference; scipy returns NaN there).
    """
    if len(groups) < 2:
        raise ValueError(f"groups: expected at least 2 groups, got {len(groups)}")
    arrays = [as_array(f"groups[{name!r}]", values, (None, None)) for name, values in groups.items()]
    if any(len(a) == 0 for a in arrays) or len({a.shape[1] for a in arrays}) != 1:
        raise ValueError(f"groups: expected non-empty groups with equal column counts, got "
                         f"{[a.shape for a in arrays]}")
    p_values = {}
    for column in range(arrays[0].shape[1]):
        samples = [a[:, column] for a in arrays]
        pooled = np.concatenate(samples)
        p_values[column] = 1.0 if np.all(pooled == pooled[0]) else float(kruskal(*samples).pvalue)
    return p_values


def signed_surface_distances(points, true_mesh: trimesh.Trimesh) -> np.ndarray:
    """Signed distance of points to a closed surface: > 0 outside, < 0 inside, mm.

    Exact point-to-triangle distances to the triangles whose centroids are
    nearest to each point (:data:`_CANDIDATE_TRIANGLES` of them, ample for a
    regular mesh); the sign is that of the offset along the closest
    triangle's outward normal, or, where the closest point is on an edge or
    vertex shared by several candidate triangles, along the mean normal of
    the triangles within 1e-9 mm of the minimum (the pseudo-normal idea of
    Baerentzen & Aanaes 2005).

    Parameters
    ----------
    points : (N, 3) float, mm
    true_mesh : trimesh.Trimesh
        Closed, outward-oriented surface.

    Returns
    -------
    distances : (N,) float, mm
    """
    points = as_array("points", points, (None, 3))
    if not isinstance(true_mesh, trimesh.Trimesh):
        raise ValueError(f"true_mesh: expected trimesh.Trimesh, got {type(true_mesh).__name__}")
    triangles = np.asarray(true_mesh.triangles)
    normals = np.asarray(true_mesh.face_normals)
    k = min(_CANDIDATE_TRIANGLES, len(triangles))
    _, candidates = cKDTree(triangles.mean(axis=1)).query(points, k=k)
    candidates = candidates.reshape(len(points), k)
    closest = _closest_on_triangles(np.repeat(points, k, axis=0), triangles[candidates.ravel()]).reshape(
        len(points), k, 3)
    offsets = points[:, None, :] - closest
    lengths = np.linalg.norm(offsets, axis=2)
    nearest = lengths.min(axis=1)
    ties = lengths <= nearest[:, None] + 1e-9
    pseudo_normal = np.einsum("nk,nkd->nd", ties.astype(float), normals[candidates])
    nearest_offset = offsets[np.arange(len(points)), lengths.argmin(axis=1)]
    side = np.sign(np.einsum("nd,nd->n", nearest_offset, pseudo_normal))
    return np.where(side < 0, -nearest, nearest)


def summarise_distances(distances) -> dict:
    """Table 1 statistics of signed distances: mean, SD, RMS, mean |d|, p95 |d|, max |d| (mm)."""
    distances = as_array("distances", distances, (None,))
    if len(distances) == 0:
        raise ValueError("distances: expected at least one value, got 0")
    magnitude = np.abs(distances)
    return {"n": int(len(distances)), "mean": float(distances.mean()), "sd": float(distances.std(ddof=1))
            if len(distances) > 1 else float("nan"), "rms": float(np.sqrt(np.mean(distances ** 2))),
            "mean_abs": float(magnitude.mean()), "median_abs": float(np.median(magnitude)),
            "p95_abs": float(np.percentile(magnitude, 95)), "max_abs": float(magnitude.max())}


def _closest_on_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Closest point of each triangle (N, 3, 3) to each point (N, 3) (Ericson, Real-Time Collision Detection 5.1.5)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, ac, ap = b - a, c - a, points - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = points - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = points - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = va + vb + vc
        v_in, w_in = vb / denominator, vc / denominator
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    result = a + v_in[:, None] * ab + w_in[:, None] * ac
    # Voronoi regions, assigned in the reverse of Ericson's test order so that
    # the later (his earlier) tests win where the conditions overlap.
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    result[on_bc] = (b + w_bc[:, None] * (c - b))[on_bc]
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    result[on_ac] = (a + w_ac[:, None] * ac)[on_ac]
    at_c = (d6 >= 0) & (d5 <= d6)
    result[at_c] = c[at_c]
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    result[on_ab] = (a + v_ab[:, None] * ab)[on_ab]
    at_b = (d3 >= 0) & (d4 <= d3)
    result[at_b] = b[at_b]
    at_a = (d1 <= 0) & (d2 <= 0)
    result[at_a] = a[at_a]
    return result


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nd,nd->n", u, v)

