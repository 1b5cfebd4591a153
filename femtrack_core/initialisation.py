"""Initialisation from clicked landmarks (paper Sect. 2.2, Eq. 3--4) and the choice of the knee.

Steps of :func:`initial_pose_from_clicks`:

1. **Triangulate** each landmark clicked in both views: the midpoint of its
   two rays' common perpendicular. A landmark clicked in one view only (hidden
   in the other, e.g. a condyle behind the other in a lateral view) keeps its ray.
2. **Register** each candidate knee's model landmarks to them with a
   similarity transform: Umeyama on the triangulated landmarks, then the
   paper's sum of distances (Eq. 3), which also minimises the distance of a
   one-view landmark to its ray.
3. **Check** the clicks: rays that do not meet (a mis-click in one view),
   residuals the model cannot reach (a swapped medial/lateral pair, the other
   knee's model), and knees that fit equally well (the clicks do not tell the knee).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from femtrack_core._checks import as_array
from femtrack_core.geometry import triangulate
from femtrack_core.transform import SimilarityTransform, refine_similarity_l1, register_similarity

#: Landmarks needed to initialise from clicks, and how many of them in both views (a similarity needs 3).
MIN_LANDMARKS, MIN_TRIANGULATED = 4, 3
#: ``side="auto"`` from clicks: the other knee's model must fit them this many times worse.
SIDE_MARGIN = 2.0

__all__ = ["MIN_LANDMARKS", "MIN_TRIANGULATED", "SIDE_MARGIN", "InitialPose", "initial_pose_from_clicks",
           "side_candidates"]


@dataclass(frozen=True)
class InitialPose:
    """Result of :func:`initial_pose_from_clicks` (and of ``FemurTracker.initialise``).

    Attributes
    ----------
    pose : SimilarityTransform
        Model frame to world.
    landmarks_3d : (L, 3) float, mm
        Triangulated landmarks.
    ray_gaps : (L,) float, mm
        Shortest distance between each landmark's two rays (click consistency).
    residuals : (L,) float, mm
        Distance of each registered model landmark to its triangulated point.
    side : str or None
        The knee of the model chosen (``None``: a model of unknown side).
    side_note : str
        How the side was chosen, e.g. ``"right (side auto: landmark RMS 1.2 mm; left model 9.8 mm)"``.
    names : tuple of str
        The model's landmark names (the order of the arrays).
    rms : float, mm
        RMS of the clicked landmarks' residuals: the similarity's residual.

    ``landmarks_3d`` and ``ray_gaps`` are NaN for a landmark not clicked in
    both views; ``residuals`` is its distance to its ray for one clicked in
    one view, NaN for one not clicked.
    """

    pose: SimilarityTransform
    landmarks_3d: np.ndarray
    ray_gaps: np.ndarray
    residuals: np.ndarray
    side: str | None = None
    side_note: str = ""
    names: tuple = ()
    rms: float = float("nan")


def side_candidates(model, side: str) -> dict:
    """The models to choose the knee from, ``{side: model}``, the model's own side first.

    Parameters
    ----------
    model : femtrack_core.ssm.ShapeModel
    side : {"auto", "left", "right"}
        ``"auto"``: the model and its mirror image (both knees); a knee: the
        model or its mirror image, whichever is that knee.

    Raises
    ------
    ValueError
        If ``side`` names a knee but the model's side is unknown.
    """
    if model.side is None:
        if side != "auto":
            raise ValueError(f"side: the model's knee is unknown (no metadata['anatomy']['side']), so it cannot be "
                             f"tracked as a {side} knee; expected side 'auto' (the model as it is), got {side!r}")
        return {None: model}
    if side == "auto":
        other = "right" if model.side == "left" else "left"
        return {model.side: model, other: model.mirrored()}
    return {side: model if side == model.side else model.mirrored()}


def initial_pose_from_clicks(candidates: dict, shape_weights, views, landmarks_a, landmarks_b, config, *,
                             with_scale: bool) -> InitialPose:
    """The initial pose from any :data:`MIN_LANDMARKS` or more clicked landmarks, and the knee they show.

    Parameters
    ----------
    candidates : dict of str or None to ShapeModel
        The knees' models (:func:`side_candidates`); they share their landmark order.
    shape_weights : (M,) float, mm
        The shape whose landmarks are registered.
    views : (XRayView, XRayView)
        The two calibrated views of the frame.
    landmarks_a, landmarks_b : (L, 2) float
        Clicked pixels ``(u, v)`` of the model's landmarks, in the order
        of ``model.landmark_names``, in view a and view b; a row of NaN
        where the landmark was not clicked in that view.
    config : TrackerConfig
        Its ``side`` (how the knee is chosen) and the click limits
        ``max_ray_gap_px``, ``max_landmark_rms_mm``, ``max_landmark_residual_mm``.
    with_scale : bool
        Fit the similarity's scale (False: a rigid transform, for a known shape).

    Returns
    -------
    InitialPose
        With the knee whose model fits the clicks best.

    Raises
    ------
    ValueError
        If too few landmarks are clicked (at least :data:`MIN_LANDMARKS`,
        :data:`MIN_TRIANGULATED` of them in both views), or the clicks are
        implausible: the message names the landmarks and says when swapping a
        medial/lateral pair or the mirrored model would fit them, or when
        both knees fit within :data:`SIDE_MARGIN` of each other.
    """
    names = tuple(next(iter(candidates.values())).landmark_names)
    pixels = []
    for name, value in (("landmarks_a", landmarks_a), ("landmarks_b", landmarks_b)):
        array = as_array(name, value, (len(names), 2), finite=False)
        if np.any(np.isnan(array).any(axis=1) & ~np.isnan(array).all(axis=1)) or np.any(np.isinf(array)):
            raise ValueError(f"{name}: expected finite (u, v) or a NaN row (not clicked in that view) per "
                             f"landmark, got {array.tolist()}")
        pixels.append(array)
    seen = ~np.isnan(np.stack(pixels)[..., 0])                    # (2, L)
    both, clicked = seen.all(axis=0), seen.any(axis=0)
    if clicked.sum() < MIN_LANDMARKS or both.sum() < MIN_TRIANGULATED:
        raise ValueError(f"landmarks: expected at least {MIN_LANDMARKS} landmarks, {MIN_TRIANGULATED} of them "
                         f"in both views, got {int(clicked.sum())} ({int(both.sum())} in both views: "
                         f"{', '.join(n for n, b in zip(names, both) if b) or 'none'})")
    register = _Registration(candidates, shape_weights, views, with_scale)
    fit, fits = register(pixels, seen)
    side, pose, points, gaps, residuals = fit
    gaps_px = np.full(len(names), np.nan)
    gaps_px[both] = gaps[both] / _footprints(points[both], views)
    _check_clicks(register, pixels, seen, gaps_px, residuals, side, config)
    rms = {s: float(np.sqrt(np.nanmean(r ** 2))) for s, (_, r) in fits.items()}
    if len(rms) > 1 and min(v for s, v in rms.items() if s != side) < SIDE_MARGIN * rms[side]:
        raise ValueError(f"landmarks: these {int(clicked.sum())} landmarks do not tell the knee ("
                         + ", ".join(f"{s} model RMS {v:.1f} mm" for s, v in rms.items())
                         + "): click more of them (e.g. trochlear_groove), or set the side parameter")
    return InitialPose(pose, points, gaps, residuals, side, _side_note(side, fits, config.side), names,
                       float(np.sqrt(np.nanmean(residuals ** 2))))


@dataclass(frozen=True)
class _Registration:
    """Each knee's similarity to a set of clicks (steps 1--2 of the module)."""

    candidates: dict
    shape_weights: np.ndarray
    views: tuple
    with_scale: bool

    def __call__(self, pixels, seen):
        """``((side, pose, points, gaps, residuals) of the best knee, fits)``.

        ``points`` (L, 3) mm are the triangulated landmarks (NaN where not in
        both views), ``gaps`` (L,) their rays' distance (NaN likewise),
        ``residuals`` (L,) the registered model landmark's distance to its
        point, or to its ray for a landmark seen in one view (NaN: not
        clicked); ``fits`` maps each knee to its ``(pose, residuals)``.
        """
        views = self.views
        both = seen.all(axis=0)
        points, gaps = np.full((len(both), 3), np.nan), np.full(len(both), np.nan)
        points[both], gaps[both] = triangulate(views[0].back_project(pixels[0][both]),
                                               views[1].back_project(pixels[1][both]))
        single = seen.any(axis=0) & ~both
        ray_view = np.where(seen[0], 0, 1)[single]
        rays = [views[v].back_project(pixels[v][i][None]) for v, i in zip(ray_view, np.flatnonzero(single))]
        origins = np.array([r.origins[0] for r in rays]).reshape(-1, 3)
        directions = np.array([r.directions[0] for r in rays]).reshape(-1, 3)
        fits = {}
        for side, candidate in self.candidates.items():
            model_landmarks = candidate.instance(self.shape_weights)[candidate.landmark_vertices]
            pose = refine_similarity_l1(
                model_landmarks[both], points[both],
                register_similarity(model_landmarks[both], points[both], with_scale=self.with_scale),
                with_scale=self.with_scale, ray_source=model_landmarks[single], ray_origins=origins,
                ray_directions=directions)
            residuals = np.full(len(both), np.nan)
            moved = pose.apply(model_landmarks)
            residuals[both] = np.linalg.norm(moved[both] - points[both], axis=1)
            if single.any():
                offset = moved[single] - origins
                along = np.einsum("ij,ij->i", offset, directions)
                residuals[single] = np.linalg.norm(offset - along[:, None] * directions, axis=1)
            fits[side] = (pose, residuals)
        side = min(fits, key=lambda s: float(np.sqrt(np.nanmean(fits[s][1] ** 2))))
        return (side, fits[side][0], points, gaps, fits[side][1]), fits


def _check_clicks(register: _Registration, pixels, seen, gaps_px, residuals, side, config) -> None:
    """Refuse implausible clicks (step 3); ray gaps in pixel footprints, NaN where not measured."""
    names = register.candidates[side].landmark_names
    wide = np.nan_to_num(gaps_px, nan=0.0) > config.max_ray_gap_px
    if wide.any():
        worst = [f"{names[i]} {gaps_px[i]:.0f} px" for i in np.argsort(-np.nan_to_num(gaps_px)) if wide[i]]
        raise ValueError(f"landmarks: the two views' clicks of {', '.join(worst)} do not meet in 3D (ray gap > "
                         f"max_ray_gap_px {config.max_ray_gap_px:g}): a mis-click in one view?")
    rms = float(np.sqrt(np.nanmean(residuals ** 2)))
    finite = np.nan_to_num(residuals, nan=0.0)
    if rms <= config.max_landmark_rms_mm and finite.max() <= config.max_landmark_residual_mm:
        return
    far = [names[i] for i in np.argsort(-finite) if finite[i] > config.max_landmark_residual_mm] \
        or [names[i] for i in np.argsort(-finite)[:2]]
    text = (f"landmarks: the clicks do not fit the model (RMS {rms:.1f} mm; "
            f"{', '.join(f'{n} {residuals[names.index(n)]:.1f} mm' for n in far)}; limits "
            f"{config.max_landmark_rms_mm:g} / {config.max_landmark_residual_mm:g} mm)")
    swapped = _swapped_pair(register, pixels, seen, config)
    if swapped:
        text += f"; {swapped[0]} and {swapped[1]} look swapped (they fit with their clicks exchanged)"
    elif side is not None and config.side != "auto":
        text += f"; a {side} knee's model on the other knee? (side {config.side})"
    elif side is not None:
        text += "; a medial/lateral pair swapped?"
    raise ValueError(text)


def _swapped_pair(register: _Registration, pixels, seen, config):
    """The medial/lateral pair of landmarks whose clicks, exchanged, fit the model (``None``: none does)."""
    names = list(next(iter(register.candidates.values())).landmark_names)
    for name in names:
        other = name.replace("medial_", "lateral_")
        if not name.startswith("medial_") or other not in names:
            continue
        i, j = names.index(name), names.index(other)
        order = np.arange(len(names))
        order[[i, j]] = [j, i]
        try:
            fit, _ = register([p[order] for p in pixels], seen[:, order])
        except ValueError:
            continue
        residuals = fit[4]
        if (np.sqrt(np.nanmean(residuals ** 2)) <= config.max_landmark_rms_mm
                and np.nanmax(residuals) <= config.max_landmark_residual_mm):
            return name, other
    return None


def _side_note(side, fits, rule: str) -> str:
    """How the side was chosen, for the initialising state."""
    if side is None:
        return "the model's (unknown side)"
    rms = {s: float(np.sqrt(np.nanmean(residuals ** 2))) for s, (_, residuals) in fits.items()}
    if rule != "auto":
        return f"{side} (side parameter; landmark RMS {rms[side]:.1f} mm)"
    others = "; ".join(f"{s} model {value:.1f} mm" for s, value in rms.items() if s != side)
    return f"{side} (side auto: landmark RMS {rms[side]:.1f} mm; {others})"


def _footprints(points, views) -> np.ndarray:
    """Mean size of a pixel at each point, over the views (the detector pitch scaled by depth), (L,) mm."""
    sizes = [np.mean(view.pixel_spacing) * np.linalg.norm(points - view.source, axis=1)
             / view.source_to_detector_distance for view in views]
    return np.mean(sizes, axis=0)
