"""The femoral shaft's 3D direction from two views: what fixes 2 of 3 rotations of the automatic initialisation.

1. **Midlines** per view (:func:`shaft_lines`): a Hough transform of the edges (each pixel votes for
   the lines along it, its gradient's side kept) and pairs of long, about antiparallel lines whose
   gradients both point into the bone (or out of it), about the model's shaft width apart.
2. **Direction** (:func:`shaft_directions`): each view's midline and source span a plane; the two
   planes meet in the shaft's direction. Views less than 15 deg apart about it (as L0-L10) do not
   measure its tilt towards them: a fan of directions in their planes' mean, 5 deg apart.
3. **Orientations** (:func:`spin_orientations`): the model's shaft axis laid along it, either way, turned
   about it every 5 deg (the femur turned 180 deg about its shaft, whose outline is nearly the same,
   is among them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

#: Shaft stage: midline candidates per view, and turns about each 3D shaft axis (5 deg apart).
SHAFT_LINES, N_SPIN = 2, 72
#: Shaft stage: a shaft's two edges are antiparallel within this (deg); plausible widths, times the model's.
_SHAFT_PARALLEL_DEG, _SHAFT_WIDTHS = 12.0, (0.5, 1.5)
#: Hough of the shaft edges: an edge pixel votes for lines whose normal is within this of its gradient (deg);
#: the accumulator's best peaks that are paired.
_HOUGH_SPREAD_DEG, _HOUGH_PEAKS = 6.0, 24
#: Shaft stage: views closer than this about the shaft do not measure its tilt towards them (deg).
_SHAFT_BASELINE_DEG = 15.0
#: Views closer than that: a fan of directions in the midlines' mean plane, tilted towards the sources by up to
#: this, this far apart (deg).
_FAN_TILT_DEG, _FAN_STEP_DEG = 40.0, 5.0

__all__ = ["N_SPIN", "SHAFT_LINES", "ShaftLine", "shaft_directions", "shaft_lines", "shaft_orientations",
           "spin_orientations"]


def shaft_orientations(views, units, polarities, vertices, model_axis, scale: float, centre) -> tuple:
    """Model orientations with its shaft axis along the images' shaft: ``((N, 3, 3) rotations, directions found)``.

    Parameters
    ----------
    views : (XRayView, XRayView)
    units : ((H, W) complex, (H, W) complex)
        Each view's unit edge gradients at full resolution
        (:func:`~femtrack_core.global_search.unit_edges`).
    polarities : (str or None, str or None)
    vertices : (V, 3) float, mm
        The model's vertices (model frame).
    model_axis : (3,) float
        Its shaft axis (model frame).
    scale : float
        The model's scale in the search.
    centre : (3,) float, mm
        A point both views see (where the shaft's width in pixels is taken).

    Returns
    -------
    rotations : (N, 3, 3) float
        ``2 x N_SPIN`` per shaft direction found (none: (0, 3, 3)).
    directions : int
        Shaft directions found (0: the views do not measure one).
    """
    model_axis = np.asarray(model_axis, dtype=float) / np.linalg.norm(model_axis)
    pixels_per_mm = [view.source_to_detector_distance / np.linalg.norm(centre - view.source)
                     / np.mean(view.pixel_spacing) for view in views]
    width = scale * _shaft_width(vertices, model_axis)
    lines = [shaft_lines(unit, (_SHAFT_WIDTHS[0] * width * k, _SHAFT_WIDTHS[1] * width * k), polarity)
             for unit, k, polarity in zip(units, pixels_per_mm, polarities)]
    directions = shaft_directions(views, *lines)
    return spin_orientations(directions, model_axis, N_SPIN), len(directions)


@dataclass(frozen=True)
class ShaftLine:
    """The midline of a bone shaft's two straight edges in one view.

    Attributes
    ----------
    point : (2,) float, px
        The midline's point nearest the image origin.
    direction : (2,) float, unit
    votes : float
        Edge pixels along the weaker of the two edges.
    width : float, px
        Distance between the edges.
    """

    point: np.ndarray
    direction: np.ndarray
    votes: float
    width: float


def shaft_lines(unit, widths_px, polarity: str | None = None, n: int = SHAFT_LINES) -> list:
    """A view's candidate shaft midlines: pairs of long, straight, facing edges (module docstring, step 1).

    Each edge pixel votes in a Hough accumulator over the lines through it whose normal is within
    :data:`_HOUGH_SPREAD_DEG` of its gradient (the gradient's side is kept: angles over 360 deg). A
    shaft is two lines about antiparallel (within :data:`_SHAFT_PARALLEL_DEG`) whose gradients both point
    in to the bone (bone bright) or out of it (bone dark; either if ``polarity`` is unknown), ``widths_px``
    apart; pairs are ranked by the votes of their weaker line.

    Parameters
    ----------
    unit : (H, W) complex
        :func:`~femtrack_core.global_search.unit_edges` at full resolution.
    widths_px : (float, float), px
        Plausible shaft widths.
    polarity : str or None
        ``"bright"``, ``"dark"`` or ``None``.
    n : int
        Midlines returned at most, best first, none within 10 deg and half the smaller width of another.

    Returns
    -------
    list of ShaftLine
    """
    rows, cols = np.nonzero(unit)
    if len(rows) == 0:
        return []
    spread = np.radians(np.arange(-_HOUGH_SPREAD_DEG, _HOUGH_SPREAD_DEG + 1.0))
    theta = (np.angle(unit[rows, cols])[:, None] + spread[None, :]) % (2.0 * np.pi)
    diagonal = int(np.ceil(np.hypot(*unit.shape)))
    angle_bins = np.rint(np.degrees(theta)).astype(np.int64) % 360
    rho_bins = np.rint(cols[:, None] * np.cos(theta) + rows[:, None] * np.sin(theta)).astype(np.int64) + diagonal
    accumulator = np.bincount((angle_bins * (2 * diagonal + 1) + rho_bins).ravel(),
                              minlength=360 * (2 * diagonal + 1)).reshape(360, -1).astype(float)
    peak = accumulator == ndimage.maximum_filter(accumulator, size=(7, 7), mode=("wrap", "constant"))
    # A shaft's edges have a straight stretch of at least half its width.
    angles, rhos = np.nonzero(peak & (accumulator >= 0.5 * widths_px[0]))
    votes = accumulator[angles, rhos]
    order = np.argsort(-votes)[:_HOUGH_PEAKS]
    angles, rhos, votes = np.radians(angles[order]), (rhos[order] - diagonal).astype(float), votes[order]
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    pairs = []
    for i in range(len(angles)):
        for j in range(i + 1, len(angles)):
            off = (angles[j] - angles[i] - np.pi + np.pi) % (2.0 * np.pi) - np.pi
            if abs(off) > np.radians(_SHAFT_PARALLEL_DEG):
                continue
            # Bone between the lines on their gradients' sides (bright) has n_i.x > rho_i and n_j.x > rho_j.
            width = -rhos[j] - rhos[i]
            width = {"bright": width, "dark": -width}.get(polarity, abs(width))
            if widths_px[0] <= width <= widths_px[1]:
                pairs.append((min(votes[i], votes[j]), i, j, width))
    pairs.sort(key=lambda pair: -pair[0])
    found = []
    for weight, i, j, width in pairs:
        # The bisector: points equally far from both lines, (n_i - n_j).x = rho_i - rho_j.
        normal = normals[i] - normals[j]
        length = np.linalg.norm(normal)
        normal, rho = normal / length, (rhos[i] - rhos[j]) / length
        line = ShaftLine(rho * normal, np.array([-normal[1], normal[0]]), float(weight), float(width))
        if all(abs(line.direction @ other.direction) < np.cos(np.radians(10.0))
               or abs(line.direction[0] * (line.point - other.point)[1] - line.direction[1] * (line.point - other.point)[0])
               > 0.5 * widths_px[0] for other in found):
            found.append(line)
        if len(found) == n:
            break
    return found


def shaft_directions(views, lines_a, lines_b) -> list:
    """Candidate 3D directions (unit, either way) of the shaft whose midlines are ``lines_a`` and ``lines_b``.

    A midline and its view's source span a plane, and the shaft's axis lies in both views' planes: their
    intersection is its direction (one per pair of midlines). Views closer than :data:`_SHAFT_BASELINE_DEG`
    about the axis (e.g. L0-L10's 10 deg) leave its tilt towards them unmeasured: if their beams are that
    close, that pair gives the fan of directions in the two planes' mean, tilted towards the sources by
    up to :data:`_FAN_TILT_DEG` every :data:`_FAN_STEP_DEG` (measured on S05's L0-L10 squat: with 10 deg
    steps the nearest missed the femur's basin for the CT shape, with 5 deg the search found it 0.4 deg
    off).
    """
    planes = []
    for view, lines in zip(views, (lines_a, lines_b)):
        planes.append([])
        for line in lines:
            rays = view.back_project(np.array([line.point - 100.0 * line.direction, line.point + 100.0 * line.direction]))
            planes[-1].append(np.cross(rays.directions[0], rays.directions[1]))
    # Beams this close are this close about any axis: only then is a pair of nearly equal planes the shaft's
    # (views farther apart see it so only when it runs nearly along the line between their sources).
    beams_close = abs(views[0].normal @ views[1].normal) > np.cos(np.radians(_SHAFT_BASELINE_DEG))
    directions = []
    for normal_a in planes[0]:
        for normal_b in planes[1]:
            crossing = np.cross(_unit(normal_a), _unit(normal_b))
            if np.linalg.norm(crossing) >= np.sin(np.radians(_SHAFT_BASELINE_DEG)):
                directions.append(_unit(crossing))
            elif beams_close:
                directions.extend(_fan(views, normal_a, normal_b))
    return directions


def _fan(views, normal_a, normal_b) -> list:
    """Unit directions in the mean of the two midlines' planes, from across the beams to :data:`_FAN_TILT_DEG`
    towards the sources either way, every :data:`_FAN_STEP_DEG`."""
    normal = _unit(_unit(normal_a) + np.sign(normal_a @ normal_b) * _unit(normal_b))
    towards = np.mean([view.normal for view in views], axis=0)
    tilt = _unit(towards - (towards @ normal) * normal)
    across = np.cross(normal, tilt)
    return [np.cos(a) * across + np.sin(a) * tilt
            for a in np.radians(np.arange(-_FAN_TILT_DEG, _FAN_TILT_DEG + 1e-9, _FAN_STEP_DEG))]


def _unit(vector) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def spin_orientations(directions, model_axis, n_spin: int) -> np.ndarray:
    """Rotations taking ``model_axis`` onto each direction, either way along it, at ``n_spin`` turns about it: (N, 3, 3)."""
    spins = np.arange(n_spin) * 2.0 * np.pi / n_spin
    rotations = []
    for direction in directions:
        for sign in (1.0, -1.0):
            align = Rotation.align_vectors([sign * direction], [model_axis])[0]
            rotations.append((Rotation.from_rotvec(np.outer(spins, direction)) * align).as_matrix())
    return np.concatenate(rotations) if rotations else np.zeros((0, 3, 3))


def _shaft_width(vertices, axis) -> float:
    """The model's shaft diameter (mm): twice the mean distance from the axis of its top 15 mm (the cut shaft)."""
    height = vertices @ axis
    top = vertices[height > height.max() - 15.0]
    offsets = top - top.mean(axis=0)
    return 2.0 * float(np.mean(np.linalg.norm(offsets - np.outer(offsets @ axis, axis), axis=1)))
