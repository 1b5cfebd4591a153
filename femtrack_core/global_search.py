"""Automatic initialisation: candidate poses of the model from the two images alone (no clicks, no prior pose).

What :class:`~femtrack_core.tracker.FemurTracker` runs with ``initialisation="auto"`` before its first
frame and after a loss; the candidates it returns are then fitted and checked as every frame 0 is
(GA, shape fit, local refinement, :mod:`~femtrack_core.loss_detection`).

1. **Edge field** per view (:func:`edge_field`): the image inside its field of view, read through a
   robust window and downsampled so that its long side has about :data:`COARSE_CELLS` cells; Canny
   edges (the strongest gradients, by quantile, so no threshold depends on the image's units) but for
   the skin (air against soft tissue), each carrying its unit gradient as a complex number
   ``g_u + i g_v``, blurred by a cell.
2. **Score** of a pose in a view: the mean over the model's projected contour-edge midpoints (outward
   normal ``n``) of ``-Re(conj(n) G)``: +1 where a bone-bright edge runs along the outline with the
   bone inside, -1 for a bone-dark one, about 0 beside the bone (edges of either sign and direction).
   An unknown polarity (``image_polarity: auto``) takes the magnitude per view: each view may be
   either.
3. **Orientations** per model (both knees for a model of known side). The femoral shaft first
   (:func:`~femtrack_core.shaft_axis.shaft_lines`): in each view, a Hough transform of the edges (each votes for the lines along
   it, its gradient's side kept) and pairs of long, about antiparallel lines whose gradients both point
   into the bone (or out of it), about the model's shaft width apart: their midline. The two views'
   midlines span two planes through their sources, which meet in the shaft's 3D direction
   (:func:`~femtrack_core.shaft_axis.shaft_directions`; views less than 15 deg apart about it, as L0-L10,
   measure only the plane it lies in: a fan of directions in it, 5 deg apart). The
   model's shaft axis laid along it either way and turned about it every 5 deg fixes the orientation
   but for those 2 x 72 turns: the femur turned 180 deg about its shaft, whose outline is nearly the
   same, is among them and is told apart by the finer scores that follow. Without a shaft (or a model's
   axis), a deterministic, uniform grid of SO(3) (:func:`orientation_grid`, a super-Fibonacci spiral).
   **Coarse search** (:func:`search_poses`): each orientation at the SSM mean's size and +-10 % together. For each orientation the outline is projected
   once, at a reference point seen by both views (the midpoint of the central rays); its score for
   *every* image position of the model origin is one FFT cross-correlation per view (the outline moves
   rigidly in the image for small moves of the bone). The best positions in each view are paired by
   triangulation (their rays must meet), which gives the 3D position.
4. **Local search**: the best distinct candidates are refined by a deterministic pattern search of
   the pose and scale (:func:`_local`) with the exact projected outline of each pose, on
   full-resolution fields whose edges reach 12, then 6, then 3 px (each pixel carries its nearest
   edge's gradient, weighted by distance).

The search only proposes: it says nothing about whether a pose is right. The tracker fits each
proposal and trusts it only if it passes the loss tests and no other proposal fits nearly as well.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numba
import numpy as np
import scipy.fft
from scipy import ndimage
from scipy.spatial.transform import Rotation
from skimage import feature

from femtrack_core._checks import as_array, as_image
from femtrack_core.geometry import XRayView, triangulate
from femtrack_core.imaging import IntensityWindow, _block_mean
from femtrack_core.shaft_axis import shaft_orientations
from femtrack_core.silhouette import MeshTopology, face_normals

#: Long side of the coarse search's grid, cells (the fine search uses cells half as large).
COARSE_CELLS = 64
#: Orientations of the coarse search (per model): a grid with about 20 deg between neighbours.
N_ORIENTATIONS = 1000
#: Best image positions per view and orientation that are paired into 3D positions.
PEAKS_PER_VIEW = 4
#: Relative size difference of the patient's bone to the model's that the coarse search tolerates.
SCALE_SPREAD = 0.1
#: Candidates refined by the local search, and how many of them are returned.
N_LOCAL, N_REFINED = 24, 8
#: Local search: how far from an edge a projected outline point still scores (Gaussian), px, per round.
FINE_REACH_PX = (12.0, 6.0, 3.0)
#: Local search: iterations at most per candidate and field.
_LOCAL_ITERATIONS = 40
#: Candidates closer than this (same model) count as one: deg, mm.
DISTINCT_DEG, DISTINCT_MM = 20.0, 15.0
#: Grey level (window-scaled) within which of 0 or 1 a region touching the border is air, not anatomy.
_BACKGROUND_LEVEL = 0.03
#: Canny hysteresis quantiles of the gradient magnitude: edges are the strongest gradients.
_EDGE_QUANTILES = (0.80, 0.92)


@dataclass(frozen=True)
class Candidate:
    """One proposed pose.

    Attributes
    ----------
    side : str or None
        Key of the model it is a pose of (the knee; ``None`` for a model of unknown side).
    rotation : scipy.spatial.transform.Rotation
        Model frame to world.
    translation : (3,) float, mm
    scale : float
    score : float
        Sum over the two views of the outline score (:func:`outline_scores`), in [-2, 2].
    """

    side: str | None
    rotation: Rotation
    translation: np.ndarray
    scale: float
    score: float


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`search_poses`.

    Attributes
    ----------
    candidates : tuple of Candidate
        Distinct candidates, best first.
    orientations : int
        Orientations scored by the coarse search (all models).
    shafts : int
        3D shaft directions the orientations turned about (all models; 0: the orientation grid only).
    elapsed : float, s
    """

    candidates: tuple
    orientations: int
    shafts: int
    elapsed: float


@dataclass(frozen=True)
class _Outline:
    """What the outline of a mesh needs, in the model frame: faces' normals and centres, edges' midpoints."""

    face_normals: np.ndarray       # (F, 3) unit
    face_offsets: np.ndarray       # (F,) n_f . c_f
    edge_faces: np.ndarray         # (E, 2)
    edge_middles: np.ndarray       # (E, 3)
    edge_normals: np.ndarray       # (E, 3) sum of the two faces' unit normals

    @classmethod
    def of(cls, vertices, topology: MeshTopology) -> _Outline:
        vertices = as_array("vertices", vertices, (topology.n_vertices, 3))
        corners = vertices[topology.faces]
        normals = face_normals(corners)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        offsets = np.einsum("fi,fi->f", normals, corners.mean(axis=1))
        middles = 0.5 * (vertices[topology.edges[:, 0]] + vertices[topology.edges[:, 1]])
        return cls(normals, offsets, topology.edge_faces, middles, normals[topology.edge_faces].sum(axis=1))


def orientation_grid(n: int) -> Rotation:
    """``n`` rotations spread uniformly over SO(3): the super-Fibonacci spiral (Alexa, CVPR 2022), deterministic."""
    if n < 1:
        raise ValueError(f"n: expected a positive number of rotations, got {n!r}")
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, big_r = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2.0 * np.pi * s / phi, 2.0 * np.pi * s / psi
    return Rotation.from_quat(np.column_stack([r * np.sin(alpha), r * np.cos(alpha),
                                               big_r * np.sin(beta), big_r * np.cos(beta)]))


def edge_field(image, mask, factor: int, window: IntensityWindow | None = None, *, reach_px=None):
    """One view's edge field on cells of ``factor`` x ``factor`` pixels (module docstring, step 1).

    Parameters
    ----------
    image : (H, W) array
    mask : (H, W) bool
        Field of view (edges only inside it).
    factor : int, px
        Cell size.
    window : IntensityWindow, optional
        The bone-bright window to read the image through (default: from the image inside ``mask``).
    reach_px : sequence of float, optional
        Instead of blurring the edges by a cell, give every pixel the gradient of its nearest edge
        weighted by ``exp(-d^2 / (2 reach^2))`` of its distance ``d``, one field per reach (px): for the
        local search at full resolution, coarse to fine.

    Returns
    -------
    field : (ceil(H / factor), ceil(W / factor)) complex, or a list of them (one per ``reach_px``)
        Blurred unit gradients ``g_u + i g_v`` of the bone-bright reading at its edges (0 elsewhere).
    """
    unit = unit_edges(image, mask, factor, window, fine=reach_px is not None)
    if reach_px is None:
        return ndimage.gaussian_filter(unit.real, 1.0) + 1j * ndimage.gaussian_filter(unit.imag, 1.0)
    return _reach_fields(unit, reach_px)


def _reach_fields(unit, reach_px) -> list:
    """Every cell given its nearest edge's unit gradient, weighted by a Gaussian of its distance: one per reach."""
    if not np.any(unit):
        return [unit for _ in reach_px]
    distance, (rows, cols) = ndimage.distance_transform_edt(unit == 0, return_indices=True)
    nearest = unit[rows, cols]
    return [nearest * np.exp(-0.5 * (distance / reach) ** 2) for reach in reach_px]


def unit_edges(image, mask, factor: int, window: IntensityWindow | None = None, *, fine: bool = False) -> np.ndarray:
    """Canny edges of the bone-bright reading on cells of ``factor`` px, skin removed, as unit gradients.

    Parameters
    ----------
    image : (H, W) array
    mask : (H, W) bool
        Field of view (edges only inside it).
    factor : int, px
    window : IntensityWindow, optional
        As :func:`edge_field`'s.
    fine : bool
        Smooth more before Canny (sigma 2 cells instead of 1) and reach further for the skin: for
        cells of a pixel or two.

    Returns
    -------
    (ceil(H / factor), ceil(W / factor)) complex
        ``g_u + i g_v`` of unit length at the edges (pointing to the brighter side), 0 elsewhere.
    """
    image = as_image("image", image)
    mask = np.asarray(mask, dtype=bool)
    window = IntensityWindow.from_image(image, mask) if window is None else window.with_polarity("bright")
    small = _block_mean(window.apply(image).astype(np.float64), factor)
    exposed = _block_mean(mask.astype(np.float64), factor) > 0.999
    if not np.any(exposed):
        return np.zeros(small.shape, dtype=complex)
    # Not across the field of view's border: it would be the strongest edge. Outside the field every
    # cell takes its nearest exposed one's value, so that no gradient is there either: Canny's
    # quantiles are of the whole grid's gradients (scikit-image's, mask or not), and a disc's rim
    # would set them above every bone edge on a coarse grid.
    nearest = ndimage.distance_transform_edt(~exposed, return_distances=False, return_indices=True)
    small = small[tuple(nearest)]
    inside = ndimage.binary_erosion(exposed, iterations=2)
    edges = inside & feature.canny(small, sigma=2.0 if fine else 1.0, low_threshold=_EDGE_QUANTILES[0],
                                   high_threshold=_EDGE_QUANTILES[1], use_quantiles=True)
    smooth = ndimage.gaussian_filter(small, 1.0)
    gradient = ndimage.sobel(smooth, axis=1) + 1j * ndimage.sobel(smooth, axis=0)
    unit = np.where(edges, gradient / np.maximum(np.abs(gradient), 1e-12), 0.0)
    unit[_skin_edges(small, unit, 8.0 if fine else 2.0, exposed)] = 0.0
    return unit


def _skin_edges(small, unit, reach_cells: float = 2.0, exposed=None) -> np.ndarray:
    """Edges between the air around the limb and soft tissue: the strongest of a radiograph, never a bone's.

    The air is the larger of the regions at either end of the window, inside the field of view
    (``exposed``, default: everywhere), that touch its border (dark on a bone-bright image, bright on a
    bone-dark one): the border of an image intensifier's disc, not the image's, when the disc is all
    that is exposed (the unexposed corners read as the other end of the window). An edge with air on
    one side and anything but the other end of the window on the other is skin; one with the other end
    there (a bone against air, as on a silhouette image) is kept.
    """
    exposed = np.ones(small.shape, dtype=bool) if exposed is None else exposed
    # The field's rim: its cells next to an unexposed one or to the image border.
    rim = exposed & ~ndimage.binary_erosion(exposed, border_value=0)
    ends = (small <= _BACKGROUND_LEVEL, small >= 1.0 - _BACKGROUND_LEVEL)
    regions = []
    for extreme in ends:
        labels, _ = ndimage.label(extreme & exposed)
        border = np.unique(labels[rim])
        regions.append(np.isin(labels, border[border > 0]))
    air_end = int(np.argmax([np.count_nonzero(region) for region in regions]))
    air, other = regions[air_end], ends[1 - air_end]
    rows, cols = np.nonzero(unit)
    # The gradient points to the brighter side: air is behind it (dark air) or ahead of it (bright air).
    step = reach_cells * unit[rows, cols] * (1.0 if air_end == 0 else -1.0)

    def sample(mask, sign):
        r = np.clip(np.rint(rows + sign * step.imag).astype(np.int64), 0, small.shape[0] - 1)
        c = np.clip(np.rint(cols + sign * step.real).astype(np.int64), 0, small.shape[1] - 1)
        return mask[r, c]

    skin = np.zeros(small.shape, dtype=bool)
    skin[rows, cols] = sample(air, -1.0) & ~sample(other, 1.0)
    return skin


def outline_scores(outline: _Outline, rotations, translations, view: XRayView, field, factor: int,
                   polarity: str | None, scales=None) -> np.ndarray:
    """Each pose ``x -> scale R x + t``'s score in one view (module docstring, step 2), (B,) in [-1, 1].

    ``polarity`` ``"bright"`` or ``"dark"`` signs it; ``None`` (unknown) takes its magnitude.
    """
    rotations = np.ascontiguousarray(rotations, dtype=np.float64)
    translations = np.ascontiguousarray(translations, dtype=np.float64)
    scales = np.ones(len(rotations)) if scales is None else np.ascontiguousarray(scales, dtype=np.float64)
    scores = _outline_scores(rotations, translations, scales, outline.face_normals, outline.face_offsets,
                             outline.edge_faces, outline.edge_middles, outline.edge_normals,
                             view.as_projection_matrix(), view.source, np.ascontiguousarray(field, dtype=np.complex128),
                             float(factor))
    return _signed(scores, polarity)


@numba.njit(nogil=True, cache=True)
def _outline_scores(rotations, translations, scales, face_normals, face_offsets, edge_faces, edge_middles,
                    edge_normals, projection, source, field, factor):
    """:func:`outline_scores` before its polarity: the mean of ``-n . field`` over each pose's contour-edge midpoints.

    A contour edge joins a face towards the source and one away from it; its midpoint projects to a
    pixel and its faces' summed normal to the outline's outward normal ``n`` there. Points outside the
    field count (as 0).
    """
    rows, cols = field.shape
    n_faces, n_edges = face_normals.shape[0], edge_faces.shape[0]
    facing = np.empty(n_faces, dtype=np.bool_)
    scores = np.zeros(rotations.shape[0])
    towards = np.empty(3)
    for b in range(rotations.shape[0]):
        r, t, scale = rotations[b], translations[b], scales[b]
        for i in range(3):
            towards[i] = r[0, i] * (t[0] - source[0]) + r[1, i] * (t[1] - source[1]) + r[2, i] * (t[2] - source[2])
        for f in range(n_faces):
            facing[f] = scale * face_offsets[f] + (face_normals[f, 0] * towards[0] + face_normals[f, 1] * towards[1]
                                                   + face_normals[f, 2] * towards[2]) < 0.0
        total, count = 0.0, 0
        for e in range(n_edges):
            if facing[edge_faces[e, 0]] == facing[edge_faces[e, 1]]:
                continue
            hp0, hp1, hp2 = projection[0, 3], projection[1, 3], projection[2, 3]
            ht0, ht1, ht2 = hp0, hp1, hp2
            for i in range(3):
                point = scale * (r[i, 0] * edge_middles[e, 0] + r[i, 1] * edge_middles[e, 1]
                                 + r[i, 2] * edge_middles[e, 2]) + t[i]
                tip = point + r[i, 0] * edge_normals[e, 0] + r[i, 1] * edge_normals[e, 1] + r[i, 2] * edge_normals[e, 2]
                hp0 += projection[0, i] * point
                hp1 += projection[1, i] * point
                hp2 += projection[2, i] * point
                ht0 += projection[0, i] * tip
                ht1 += projection[1, i] * tip
                ht2 += projection[2, i] * tip
            if hp2 <= 0.0 or ht2 <= 0.0:
                continue
            u, v = hp0 / hp2, hp1 / hp2
            du, dv = ht0 / ht2 - u, ht1 / ht2 - v
            norm = max(np.sqrt(du * du + dv * dv), 1e-300)
            count += 1
            col, row = int(np.floor((u + 0.5) / factor)), int(np.floor((v + 0.5) / factor))
            if 0 <= col < cols and 0 <= row < rows:
                value = field[row, col]
                total -= (du * value.real + dv * value.imag) / norm
        scores[b] = total / max(count, 1)
    return scores


def search_poses(models: dict, views, images, masks, polarities=(None, None), *, scale: float = 1.0,
                 fit_scale: bool = True, n_orientations: int = N_ORIENTATIONS) -> SearchResult:
    """Candidate poses of the models from the two images (module docstring, steps 1-4).

    Parameters
    ----------
    models : dict of (str or None) to ((V, 3) float mm, MeshTopology, (3,) float or None)
        Per model (e.g. each knee), its model-frame vertices, topology and shaft axis (unit, model frame:
        the long axis of the femur's shaft; ``None``: the orientation grid).
    views : (XRayView, XRayView)
    images : ((H, W) array, (H, W) array)
    masks : ((H, W) bool, (H, W) bool)
        Fields of view.
    polarities : (str or None, str or None)
        Per view ``"bright"``, ``"dark"`` or ``None`` (unknown).
    scale : float
        The models' scale in the coarse search.
    fit_scale : bool
        The local search adjusts the scale too (a shape model's mean is not the patient's size; a known
        shape keeps ``scale``).
    n_orientations : int
        Orientations of the coarse grid per model.

    Returns
    -------
    SearchResult
    """
    started = time.perf_counter()
    views, images, masks = tuple(views), tuple(images), tuple(masks)
    factor = max(1, int(np.ceil(max(images[0].shape + images[1].shape) / COARSE_CELLS)))
    windows = [IntensityWindow.from_image(image, mask) for image, mask in zip(images, masks)]
    coarse = [edge_field(image, mask, factor, w) for image, mask, w in zip(images, masks, windows)]
    units = [unit_edges(image, mask, 1, w, fine=True) for image, mask, w in zip(images, masks, windows)]
    # Per view, the full-resolution fields of each reach; then per reach, the two views' fields.
    fine = [_reach_fields(unit, FINE_REACH_PX) for unit in units]
    fine = [tuple(view_fields[i] for view_fields in fine) for i in range(len(FINE_REACH_PX))]
    centre = _reference_point(views)
    outlines = {side: _Outline.of(vertices, topology) for side, (vertices, topology, _) in models.items()}
    found, orientations, shafts = [], 0, 0
    for side, outline in outlines.items():
        vertices, _, model_axis = models[side]
        rotations, directions = None, 0
        if model_axis is not None:
            rotations, directions = shaft_orientations(views, units, polarities, vertices, model_axis, scale, centre)
            shafts += directions
        if not directions:
            rotations = orientation_grid(n_orientations).as_matrix()
        orientations += len(rotations)
        radius = float(np.max(np.linalg.norm(outline.edge_middles, axis=1)))
        found += _coarse(side, outline, rotations, views, coarse, factor, polarities, centre, scale * radius, scale)
    found.sort(key=lambda c: -c.score)
    # Two rounds: a short search of many candidates, then a longer one of the best of them.
    refined = [_local(c, outlines[c.side], views, fine[0], polarities, fit_scale, 4.0, 1.0)
               for c in _distinct(found, N_LOCAL)]
    refined.sort(key=lambda c: -c.score)
    refined = _distinct(refined, N_REFINED)
    for fields, (step, min_step) in zip(fine[1:], ((1.0, 0.5), (0.5, 0.25))):
        refined = [_local(c, outlines[c.side], views, fields, polarities, fit_scale, step, min_step) for c in refined]
    refined.sort(key=lambda c: -c.score)
    return SearchResult(tuple(_distinct(refined, N_REFINED)), orientations, shafts, time.perf_counter() - started)


# ----------------------------------------------------------------- internals
def _signed(scores, polarity):
    if polarity is None:
        return np.abs(scores)
    return scores if polarity == "bright" else -scores


def _reference_point(views) -> np.ndarray:
    """Where the two views' central rays pass closest: a point both views see."""
    rays = [view.back_project(np.array([[(view.image_size[0] - 1) / 2.0, (view.image_size[1] - 1) / 2.0]]))
            for view in views]
    return triangulate(*rays)[0][0]


def _coarse(side, outline: _Outline, matrices, views, fields, factor, polarities, centre, radius_mm, scale,
            batch: int = 100) -> list:
    """Best (pose, score) of each orientation (``matrices`` (N, 3, 3)): FFT correlation per view, peaks paired in 3D."""
    candidates = []
    shapes, spectra, extents = [], [], []
    for view, field in zip(views, fields):
        magnification = view.source_to_detector_distance / np.linalg.norm(centre - view.source)
        reach = int(np.ceil(radius_mm * magnification / np.mean(view.pixel_spacing) / factor)) + 2
        shape = tuple(scipy.fft.next_fast_len(n + reach) for n in field.shape)
        padded = np.zeros(shape, dtype=np.complex64)
        padded[:field.shape[0], :field.shape[1]] = field
        shapes.append(shape)
        spectra.append(scipy.fft.fft2(padded))
        extents.append(field.shape)
    origins = [view.project(centre[None])[0] for view in views]
    for start in range(0, len(matrices), batch):
        rotations = matrices[start:start + batch]
        maps = []
        for view, shape, spectrum, extent, origin, polarity in zip(views, shapes, spectra, extents, origins,
                                                                    polarities):
            # The outline at the scale and +-SCALE_SPREAD together: a patient's femur is not the SSM's mean size.
            # Weights -n (complex): +1 where a bone-bright edge's gradient points into the outline.
            weights = np.zeros((len(rotations), *shape), dtype=np.complex64)
            count = np.zeros(len(rotations))
            _splat_outlines(np.ascontiguousarray(rotations), centre, scale, outline.face_normals,
                            outline.face_offsets, outline.edge_faces, outline.edge_middles, outline.edge_normals,
                            view.as_projection_matrix(), origin, float(factor),
                            np.array([1.0 - SCALE_SPREAD, 1.0, 1.0 + SCALE_SPREAD]), view.source, weights, count)
            count = np.maximum(count, 1.0)
            # Cross-correlation: C(s) = sum_x Re(conj(w(x)) G(x + s)), the outline's origin at cell s.
            correlation = scipy.fft.ifft2(np.conj(scipy.fft.fft2(weights, workers=2)) * spectrum, workers=2).real
            maps.append(_signed(correlation[:, :extent[0], :extent[1]] / count[:, None, None], polarity))
        candidates += _paired(side, rotations, maps, views, factor, scale)
    return candidates


@numba.njit(nogil=True, cache=True)
def _splat_outlines(rotations, translation, scale, face_normals, face_offsets, edge_faces, edge_middles,
                    edge_normals, projection, origin, factor, factors, source, weights, count):
    """:func:`_outline_scores`' points of each rotation at ``translation``, splatted as ``-n`` into ``weights``' cells.

    The cell of a point is its pixel offset from ``origin`` divided by ``factor`` (wrapped into the grid);
    ``count`` gets the points per rotation.
    """
    rows, cols = weights.shape[1], weights.shape[2]
    n_faces, n_edges = face_normals.shape[0], edge_faces.shape[0]
    facing = np.empty(n_faces, dtype=np.bool_)
    for b in range(rotations.shape[0]):
        r = rotations[b]
        towards = np.empty(3)
        for i in range(3):
            towards[i] = (r[0, i] * (translation[0] - source[0]) + r[1, i] * (translation[1] - source[1])
                          + r[2, i] * (translation[2] - source[2]))
        for f in range(n_faces):
            facing[f] = scale * face_offsets[f] + (face_normals[f, 0] * towards[0] + face_normals[f, 1] * towards[1]
                                                   + face_normals[f, 2] * towards[2]) < 0.0
        for e in range(n_edges):
            if facing[edge_faces[e, 0]] == facing[edge_faces[e, 1]]:
                continue
            rotated = np.empty(3)
            direction = np.empty(3)
            for i in range(3):
                rotated[i] = r[i, 0] * edge_middles[e, 0] + r[i, 1] * edge_middles[e, 1] + r[i, 2] * edge_middles[e, 2]
                direction[i] = r[i, 0] * edge_normals[e, 0] + r[i, 1] * edge_normals[e, 1] + r[i, 2] * edge_normals[e, 2]
            for k in range(factors.shape[0]):
                point = np.empty(3)
                tip = np.empty(3)
                for i in range(3):
                    point[i] = factors[k] * scale * rotated[i] + translation[i]
                    tip[i] = point[i] + direction[i]
                hp = np.empty(3)
                ht = np.empty(3)
                for j in range(3):
                    hp[j] = (projection[j, 0] * point[0] + projection[j, 1] * point[1] + projection[j, 2] * point[2]
                             + projection[j, 3])
                    ht[j] = projection[j, 0] * tip[0] + projection[j, 1] * tip[1] + projection[j, 2] * tip[2] + projection[j, 3]
                if hp[2] <= 0.0 or ht[2] <= 0.0:
                    continue
                u, v = hp[0] / hp[2], hp[1] / hp[2]
                du, dv = ht[0] / ht[2] - u, ht[1] / ht[2] - v
                norm = np.sqrt(du * du + dv * dv)
                if norm < 1e-300:
                    continue
                col = int(np.floor((u - origin[0]) / factor + 0.5)) % cols
                row = int(np.floor((v - origin[1]) / factor + 0.5)) % rows
                weights[b, row, col] += complex(-du / norm, -dv / norm)
                count[b] += 1.0


def _peaks(maps, k: int):
    """Top-k local maxima of each map: ``(cells (B, k, 2) as (u, v), values (B, k))``."""
    peak = maps == ndimage.maximum_filter(maps, size=(1, 3, 3), mode="constant", cval=-np.inf)
    values = np.where(peak, maps, -np.inf).reshape(len(maps), -1)
    top = np.argpartition(-values, k - 1, axis=1)[:, :k]
    rows, cols = np.divmod(top, maps.shape[2])
    return np.stack([cols, rows], axis=2), np.take_along_axis(values, top, axis=1)


def _paired(side, rotations, maps, views, factor, scale) -> list:
    """Per orientation, the best pair of a peak in each view whose rays meet: a Candidate."""
    k = PEAKS_PER_VIEW
    (cells_a, values_a), (cells_b, values_b) = (_peaks(m, k) for m in maps)
    pixels_a = np.repeat(cells_a, k, axis=1).reshape(-1, 2) * factor + (factor - 1) / 2.0
    pixels_b = np.tile(cells_b, (1, k, 1)).reshape(-1, 2) * factor + (factor - 1) / 2.0
    points, gaps = triangulate(views[0].back_project(pixels_a), views[1].back_project(pixels_b))
    # The rays of one point meet within a few cells' footprint (the cells quantise the position).
    footprint = factor * np.mean([np.mean(v.pixel_spacing) * np.linalg.norm(points - v.source, axis=1)
                                  / v.source_to_detector_distance for v in views], axis=0)
    scores = (np.repeat(values_a, k, axis=1) + np.tile(values_b, (1, k))).reshape(-1)
    scores = np.where(np.isfinite(scores) & (gaps <= 2.0 * footprint), scores, -np.inf).reshape(len(rotations), -1)
    best = np.argmax(scores, axis=1)
    points = points.reshape(len(rotations), -1, 3)
    return [Candidate(side, rotations[b], points[b, best[b]], scale, float(scores[b, best[b]]))
            for b in range(len(rotations)) if np.isfinite(scores[b, best[b]])]


def _distinct(candidates, n: int) -> list:
    """The first ``n`` candidates none of which is within DISTINCT_DEG and DISTINCT_MM of an earlier one."""
    kept = []
    for candidate in candidates:
        if not isinstance(candidate.rotation, Rotation):
            candidate = dataclasses.replace(candidate, rotation=Rotation.from_matrix(candidate.rotation))
        if all(other.side != candidate.side
               or np.degrees((other.rotation.inv() * candidate.rotation).magnitude()) > DISTINCT_DEG
               or np.linalg.norm(other.translation - candidate.translation) > DISTINCT_MM for other in kept):
            kept.append(candidate)
        if len(kept) == n:
            break
    return kept


def _local(candidate: Candidate, outline: _Outline, views, fields, polarities, fit_scale: bool, step: float,
           min_step: float) -> Candidate:
    """A pattern search of the pose (and scale) around ``candidate`` on full-resolution fields: deterministic.

    The pose's coordinates are a rotation vector (deg, about the model's origin), the translation (mm)
    and the log scale (%), about equally felt by the outline. Each iteration scores, in one batch, the
    pose moved by ``step`` either way along each coordinate and by 1, 2, 4 and 8 ``step`` along the
    finite-difference gradient those moves give; it moves to the best if that is better, and halves
    ``step`` otherwise, until ``step`` falls below ``min_step`` (or after :data:`_LOCAL_ITERATIONS`).
    """
    rotation, translation, scale = candidate.rotation, np.asarray(candidate.translation, dtype=float), candidate.scale
    n = 7 if fit_scale else 6
    best = None
    for _ in range(_LOCAL_ITERATIONS):
        basis = np.vstack([np.eye(n), -np.eye(n)]) * step
        moves = np.vstack([np.zeros((1, n)), basis])
        values = _pose_scores(outline, views, fields, polarities, rotation, translation, scale, moves)
        if best is None:
            best = values[0]
        gradient = (values[1:n + 1] - values[n + 1:]) / (2.0 * step)
        norm = np.linalg.norm(gradient)
        if norm > 0.0:
            along = np.outer([1.0, 2.0, 4.0, 8.0], gradient / norm * step)
            moves = np.vstack([moves, along])
            values = np.concatenate([values, _pose_scores(outline, views, fields, polarities, rotation, translation,
                                                          scale, along)])
        index = int(np.argmax(values))
        if values[index] > best:
            best = float(values[index])
            rotation, translation, scale = _moved(rotation, translation, scale, moves[index])
        else:
            step /= 2.0
            if step < min_step:
                break
    return Candidate(candidate.side, rotation, translation, scale, float(best))


def _moved(rotation, translation, scale, move):
    """The pose moved by ``move`` = (rotation vector deg, translation mm[, log scale %])."""
    scale = scale * np.exp(move[6] / 100.0) if len(move) > 6 else scale
    return Rotation.from_rotvec(np.radians(move[:3])) * rotation, translation + move[3:6], scale


def _pose_scores(outline, views, fields, polarities, rotation, translation, scale, moves) -> np.ndarray:
    """Scores summed over the views of the pose moved by each of ``moves`` (M, 6 or 7): (M,)."""
    rotations = (Rotation.from_rotvec(np.radians(moves[:, :3])) * rotation).as_matrix()
    scales = scale * np.exp(moves[:, 6] / 100.0) if moves.shape[1] > 6 else np.full(len(moves), scale)
    return sum(outline_scores(outline, rotations, translation + moves[:, 3:6], view, field, 1, polarity, scales)
               for view, field, polarity in zip(views, fields, polarities))
