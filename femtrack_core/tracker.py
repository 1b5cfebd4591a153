"""Femur tracking: landmark initialisation, pose and shape optimisation, tracking.

The paper's pipeline (Sect. 2.2--2.3):

1. **Initialisation** at t = 0: triangulate the landmarks clicked in both
   views (midpoints of the rays' common perpendiculars) and register the mean
   model's landmarks to them with a similarity transform (Eq. 3;
   :mod:`femtrack_core.initialisation`).
2. **Pose** at t = 0 by minimising F_pose (Eq. 5), then **shape**: the SSM
   weights minimising F_shape (Eq. 6) at that pose, then the pose again. The
   shape is then fixed.
3. **Tracking**: frame t starts from frame t-1's pose.

Two modes share every step but the optimiser:

* ``"paper"``: the published method. Silhouette points = vertices of the
  contour edges; each frame a genetic algorithm (40 x 100, initial spread
  +-10 deg, +-10 mm, +-0.1 scale). Its pose is published as the GA leaves
  it, and trusted only where the default mode's fit from it stays within
  ``ok_max_error_deg`` / ``ok_max_error_mm`` less 1 deg / 1 mm.
* ``"default"``: faster and more accurate. Silhouette points sampled every
  0.5 mm along the contour edges (the outline between vertices too); edges
  kept only where their polarity agrees with the predicted outline; each
  frame a robust Gauss--Newton refinement of the same point-to-ray distances
  (their component normal to the silhouette, analytic Jacobian, one compiled
  matching round per view), warm-started from the previous pose, with
  correspondences re-matched ICP-style. The paper's GA (on the paper's
  silhouette points: it only has to reach the refinement's basin) runs only
  at t = 0 (the landmark pose can be several mm and degrees off) and, wider,
  when a frame is lost (:attr:`FrameResult.lost_reason`). The converged pose is
  refined once more on the edges within ``fine_band_px`` of its own outline,
  where the edges of neighbouring structures no longer pull. After a lost
  frame the recovered pose is fitted again from itself until it stops moving
  (``recovery_fits``): a fit from a wrong start can stop half-way where the
  image tests pass. A bone does not change
  size: the scale is fitted with the shape at t = 0 and then fixed (a known
  shape keeps scale 1), so frames are tracked with the 6 rigid degrees of
  freedom. Each pose comes with a covariance (:class:`Refinement`).

Around both: the images are read as real radiographs need
(:mod:`femtrack_core.imaging`: field of view, intensity window, bone-bright
or bone-dark polarity), a right knee is tracked with the mirrored model
(``side``), and every pose is checked against its images before it is
trusted (:mod:`femtrack_core.loss_detection`).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from femtrack_core._checks import as_array
from femtrack_core.acquisition import AutomaticInitialisation
from femtrack_core.frame_fit import FrameFitting, ShapeTrust, TrackStart, pose_step
from femtrack_core.frame_result import FrameResult
from femtrack_core.geometry import XRayView
from femtrack_core.imaging import ImagePreparation
from femtrack_core.initialisation import InitialPose, initial_pose_from_clicks, side_candidates
from femtrack_core.local_optimiser import Refinement
from femtrack_core.loss_detection import check_shape
from femtrack_core.silhouette import MeshTopology
from femtrack_core.tracker_config import AUTO_MAX_WAIT_FRAMES, MODES, PAPER_HALF_RANGE, TrackerConfig
from femtrack_core.transform import SimilarityTransform

#: Two fits of a frame agree within this (deg, mm): see ``TrackerConfig.confirm_step``.
STEP_AGREEMENT = 2.0

__all__ = ["MODES", "PAPER_HALF_RANGE", "FemurTracker", "FrameResult", "Refinement", "TrackerConfig"]


class FemurTracker(FrameFitting, AutomaticInitialisation):
    """Tracks one femur through a sequence of biplane frames.

    Parameters
    ----------
    model : femtrack_core.ssm.ShapeModel
        Shape model (its mean, modes, variances, faces and landmark vertices).
    config : TrackerConfig
    shape_weights : (M,) float, optional
        A known shape (then not optimised); default: the mean shape, optimised
        at t = 0 if ``config.optimise_shape``.

    Raises
    ------
    ValueError
        If ``config.side`` names a knee but the model's side is unknown.
    """

    def __init__(self, model, config: TrackerConfig = TrackerConfig(), *, shape_weights=None):
        if not isinstance(config, TrackerConfig):
            raise ValueError(f"config: expected TrackerConfig, got {type(config).__name__}")
        self._config = config
        self._candidates = side_candidates(model, config.side)
        self._topologies: dict = {}
        n_modes = len(model.variances)
        if shape_weights is None:
            self._weights = np.zeros(n_modes)
            self._shape_fixed = not config.optimise_shape or n_modes == 0
        else:
            self._weights = as_array("shape_weights", shape_weights, (n_modes,))
            self._shape_fixed = True
        self._shape_known = self._shape_fixed
        self._use_model(next(iter(self._candidates)))
        self._imaging = ImagePreparation(config.image_polarity, config.field_of_view)
        self._rng = np.random.default_rng(config.seed)
        self._pose: SimilarityTransform | None = None
        # What this track started from (None: neither clicks nor an initial pose, the automatic initialisation).
        self._start: TrackStart | None = None
        # Why the poses of a shape fitted at frame 0 are not trusted (see FrameFitting._judge_track).
        self._shape_trust = ShapeTrust()
        self._frame_index = 0
        self._executor: ThreadPoolExecutor | None = None
        # Per view, the interior edges the local optimiser fits this frame (None: all).
        self._edge_masks: list = [None, None]
        # initialisation "auto": lost frames in a row, and whether a track was started (then re-acquisition
        # keeps its knee and shape).
        self._lost_in_row = 0
        self._started = False
        self._scale = 1.0
        # initialisation "auto": why an earlier fit of this femur is not trusted (its shape implausible, or the
        # clicks disagreeing with it): then not searched again.
        self._distrusted_fit = ""
        # initialisation "auto": searches in a row that found nothing, and frames to wait before the next.
        self._failed_searches = 0
        self._search_wait = 0
        # Whether the current pose is a start the last frame did not trust (default mode: recovery_fits).
        self._start_untrusted = False

    @property
    def config(self) -> TrackerConfig:
        return self._config

    def reconfigure(self, config: TrackerConfig) -> None:
        """Track with ``config`` from the next frame on, keeping the pose, the shape and the random state.

        For the settings read per frame (edge detection, band, loss thresholds).
        ``mode``, ``seed`` and ``optimise_shape`` decide how the track was
        started and cannot change: ValueError.
        """
        if not isinstance(config, TrackerConfig):
            raise ValueError(f"config: expected TrackerConfig, got {type(config).__name__}")
        for name in ("mode", "seed", "optimise_shape"):
            if getattr(config, name) != getattr(self._config, name):
                raise ValueError(f"config.{name}: expected {getattr(self._config, name)!r} (fixed while tracking), "
                                 f"got {getattr(config, name)!r}")
        self._config = config

    @property
    def model(self):
        """The shape model tracked (:class:`~femtrack_core.ssm.ShapeModel`; mirrored for the other knee)."""
        return self._model

    @property
    def pose(self) -> SimilarityTransform | None:
        """Pose of the last frame (or the initial pose); ``None`` before initialisation."""
        return self._pose

    @property
    def shape_weights(self) -> np.ndarray:
        return self._weights.copy()

    @property
    def vertices(self) -> np.ndarray:
        """Model-frame vertices of the current shape, (V, 3) mm."""
        return self._vertices.copy()

    @property
    def topology(self) -> MeshTopology:
        return self._topology

    def reset(self) -> None:
        """Forget the pose, a fitted shape, the polarity and field-of-view decisions: the next frame needs :meth:`initialise`.

        (With ``initialisation="auto"`` the next frame of :meth:`track_images` finds the femur itself.)
        """
        self._pose = None
        self._start = None
        # A known shape is never fitted, so nothing ever distrusts it; a fitted one belongs to this track.
        self._shape_trust = ShapeTrust()
        self._frame_index = 0
        self._lost_in_row = 0
        self._started = False
        self._start_untrusted = False
        self._distrusted_fit = ""
        self._failed_searches = self._search_wait = 0
        self._rng = np.random.default_rng(self._config.seed)
        self._imaging.reset()
        if not self._shape_known:
            # A shape fitted at frame 0 belongs to that track (the next frame 0 fits it again).
            self._weights, self._shape_fixed = np.zeros(len(self._model.variances)), False
            self._vertices = self._model.instance(self._weights)

    def initialise(self, views, landmarks_a, landmarks_b) -> InitialPose:
        """Landmark initialisation (paper Sect. 2.2, Eq. 3--4), from any 4 or more of the model's landmarks.

        :func:`~femtrack_core.initialisation.initial_pose_from_clicks`: a
        landmark clicked in both views is triangulated, one clicked in one view
        only adds its ray, the model's landmarks are registered to them with a
        similarity transform, and implausible clicks are refused. With
        ``side="auto"`` and a model of known side, both the model and its
        mirror image are registered and the one with the smaller residual is
        tracked from then on.

        Parameters
        ----------
        views : (XRayView, XRayView)
            The two calibrated views of the frame.
        landmarks_a, landmarks_b : (L, 2) float
            Clicked pixels ``(u, v)`` per view in the order of
            ``model.landmark_names`` (NaN rows: not clicked), as
            :func:`~femtrack_core.initialisation.initial_pose_from_clicks` takes them.

        Returns
        -------
        InitialPose

        Raises
        ------
        ValueError
            If too few landmarks are clicked, or the clicks are implausible
            (``max_ray_gap_px``, ``max_landmark_rms_mm``,
            ``max_landmark_residual_mm``): the message names the landmarks
            and says when swapping a medial/lateral pair or the mirrored model
            would fit them. The tracker's state is left as it was.
        """
        view_a, view_b = _check_views(views)
        # Default mode keeps a known shape's scale at 1 (the paper always fits it).
        initial = initial_pose_from_clicks(self._candidates, self._weights, (view_a, view_b), landmarks_a,
                                           landmarks_b, self._config,
                                           with_scale=self._config.mode == "paper" or not self._shape_known)
        self._use_model(initial.side)
        self.reset()
        self._pose = initial.pose
        self._start = TrackStart(initial.landmarks_3d)
        self._started = True
        return initial

    def initialise_from_pose(self, pose: SimilarityTransform) -> None:
        """Initialise from a known pose instead of landmarks.

        E.g. the last good pose of an interrupted session or a reference
        tracker's pose. The next frame is treated as frame 0 (global search
        around ``pose`` and, if enabled, the shape fit). The side stays the
        one tracked last (the model's own at first).

        Parameters
        ----------
        pose : SimilarityTransform
            Model frame to world (mm).
        """
        if not isinstance(pose, SimilarityTransform):
            raise ValueError(f"pose: expected SimilarityTransform, got {type(pose).__name__}")
        self.reset()
        self._pose = pose
        # The pose vouches for the turn about the long axis, but has no landmarks to measure a refitted shape's by:
        # its model's are the mean shape's (measured: 2-3 deg from a refitted shape's frame on a restart).
        self._start = TrackStart(None)
        self._started = True

    def track_images(self, views, images, masks=(None, None)) -> FrameResult:
        """Track one frame from its two radiographs.

        Each image is read as :mod:`femtrack_core.imaging` describes (field
        of view, this frame's intensity window, the view's polarity, decided
        at frame 0 when ``image_polarity`` is ``"auto"``); Canny edges in a
        band around the outline predicted by the last pose are the contours
        (default mode: only those of the outline's polarity). In default
        mode a frame lost within the band (the bone moved further than
        ``band_px``, or a wrong local minimum) is tried once more with the
        edges of the wider ``recovery_band_px`` band and the wider global
        search; if that is lost too, the first attempt's result is returned
        (flagged lost).

        Parameters
        ----------
        views : (XRayView, XRayView)
        images : ((H, W) array, (H, W) array)
            The radiographs, any real dtype, either polarity.
        masks : ((H, W) bool or None, (H, W) bool or None)
            Fields of view given by the user (``None``: by ``field_of_view``).

        Returns
        -------
        FrameResult

        With ``initialisation="auto"`` in default mode a tracker without a pose (before the
        first frame, after :meth:`reset`, after ``reacquire_after_lost``
        lost frames in a row, or after a frame 0 of landmarks or a pose lost
        with the shape it fitted) finds the femur itself (:mod:`femtrack_core.acquisition`): the
        candidates of :func:`~femtrack_core.global_search.search_poses` are
        each fitted as a frame 0 (GA, shape fit, refinement, loss tests), and
        the best is kept only if it passes the loss tests and no distinct
        candidate fits nearly as well; otherwise the frame is lost with the
        reason and the next frame searches again (after ``auto_backoff_after``
        such frames in a row, the next searches wait 1, 3, 7, ... frames).
        """
        views = _check_views(views)
        images, masks = tuple(images), tuple(masks)
        if len(images) != 2 or len(masks) != 2:
            raise ValueError(f"images, masks: expected two of each (view a, view b), got {len(images)}, {len(masks)}")
        for view, image in zip(views, images):
            if np.shape(image) != (view.image_size[1], view.image_size[0]):
                raise ValueError(f"images: expected shape {(view.image_size[1], view.image_size[0])} "
                                 f"(the calibration's height x width), got {np.shape(image)}")
        if self._pose is None:
            if not self._config.searches_images:
                raise RuntimeError("track_images: the tracker is not initialised; call initialise() first")
            return self._verified(self._search(views, images, masks))
        result = self._track_frame(views, images, masks)
        if not self._config.searches_images:
            return self._verified(result)
        if self._frame_index == 1 and self._shape_trust.frame0_lost and not self._shape_known:
            # Frame 0 of landmarks or a pose was lost with the shape it fitted (e.g. clicks off by 5 px, the
            # shape absorbing the error): no later frame could be OK with that shape. Start again as without
            # them: the next frame is searched for, the shape fitted again from the mean. Unless the shape
            # was implausible: as after a search, a femur the model fits only at times is not trusted
            # (measured: a held-out femur fitted implausibly from clicks, then plausibly by the search of
            # frame 1, with every later frame OK 4.4 deg and 4 mm off). Nor if the fit disagreed with the
            # clicked epicondyles: a search, without them, would find the same turned fit and pass it.
            distrusted = check_shape(self._weights, self._model.variances, self._config) or (
                self._shape_trust.refused_by_start)
            self.reset()
            self._distrusted_fit = distrusted
        elif self._frame_index > 1:
            self._lost_in_row = self._lost_in_row + 1 if result.lost and not result.passed_image_tests else 0
            if self._lost_in_row >= self._config.reacquire_after_lost:
                # Re-acquire at the next frame: the knee, the shape, its scale and the polarity stay.
                self._scale = float(self._pose.scale)
                self._pose, self._frame_index, self._lost_in_row = None, 0, 0
        return self._verified(result)

    def _verified(self, result: FrameResult) -> FrameResult:
        """``result``, LOST (its image tests passed) if it would be trusted with a shape nothing verified.

        Not a reason to search again: the pose is the images' best, the track
        goes on from it; its rotation about the long axis is what nothing checked.
        """
        if result.lost or not self._shape_trust.unverified:
            return result
        return dataclasses.replace(result, lost_reason=self._shape_trust.unverified, passed_image_tests=True)

    def _search(self, views, images, masks) -> FrameResult:
        """A frame without a pose: :meth:`_acquire`, unless waiting after searches that found nothing."""
        config = self._config
        if self._distrusted_fit:
            # Not searched at all ("not tried again"): not a search that found nothing, nothing to back off from.
            return self._acquire(views, images, masks)
        if self._search_wait > 0:
            self._search_wait -= 1
            next_search = "the next frame" if self._search_wait == 0 else f"{self._search_wait + 1} frames"
            return FrameResult.unfitted(0, SimilarityTransform.identity(), self._weights, (
                f"automatic initialisation: not searched in this frame: the last {self._failed_searches} searches "
                f"in a row found nothing (auto_backoff_after {config.auto_backoff_after}); the next one in "
                f"{next_search}"))
        result = self._acquire(views, images, masks)
        if self._pose is not None:
            self._failed_searches = 0
        else:
            self._failed_searches += 1
            beyond = self._failed_searches - config.auto_backoff_after
            if config.auto_backoff_after and beyond >= 0:
                self._search_wait = min(2 ** (beyond + 1) - 1, AUTO_MAX_WAIT_FRAMES)
        return result

    def _track_frame(self, views, images, masks, *, searched: bool = False) -> FrameResult:
        """:meth:`track_images` from the current pose (the frame's pose is committed).

        ``searched``: the current pose is the automatic initialisation's candidate (frame 0 is then
        fitted until it stops moving).
        """
        started = time.perf_counter()
        shape_open = not self._shape_fixed  # the shape is fitted in this frame if it gets fixed
        if self._frame_index == 0:
            self._decide_polarities(views, images, masks, self._pose)
        prepared = tuple(self._imaging.prepare(index, image, mask)
                         for index, (image, mask) in enumerate(zip(images, masks)))
        edges = self._edges(views, images, prepared)
        extracted = time.perf_counter() - started
        # Default mode after frame 0: the pose is judged once, after the fine-band refinement
        # (the loss tests are ~40 % of a frame's time; the wide band's pose is not the one reported).
        fine = self._config.mode == "default" and self._frame_index > 0
        result = self._solve(views, edges, images, prepared, assess=not fine)
        if fine and np.isfinite(result.median_distance):
            result = self._refine_in_fine_band(views, images, prepared, result)
        # Whether the pose must still be shown to be a fixed point of the fit (_fit_to_fixed_point).
        if result.lost and fine:
            result, searched, settled = self._recover(views, images, prepared, result)
            extracted += searched
            unsettled = not settled
        elif fine:
            unsettled = self._start_untrusted
            result = self._confirm_large_step(views, images, prepared, result)
        elif self._config.mode == "default" and self._frame_index == 0 and np.isfinite(result.median_distance):
            result = self._refine_in_fine_band(views, images, prepared, result)
            # A known shape at a lost frame 0: the pose may have stopped half-way from clicks far off (an SSM
            # shape fitted there is not trusted anyway, see _judge_track). A frame 0 from the automatic
            # initialisation's candidate, lost or not: it can stop half-way and pass the tests there (measured:
            # 5.4 deg off about the long axis, support 0.71; the next frame's fit from it moved to 0.1 deg).
            unsettled = (result.lost and self._shape_known) or searched
        else:
            unsettled = False
        converged = True
        if unsettled and self._config.recovery_fits > 0 and (not result.lost or self._frame_index == 0):
            result, converged = self._fit_to_fixed_point(views, images, prepared, result)
        start = self._pose if self._frame_index == 0 and not searched else None
        result = self._commit(self._judge_track(views, result, fitted_shape=shape_open and self._shape_fixed,
                                                start=start))
        # The next frame starts from a pose the image tests refused, or from one still moving: it is recovering.
        self._start_untrusted = (result.lost and not result.passed_image_tests) or not converged
        notes = tuple(f"polarity {p.polarity_note}; field of view: {p.field_of_view.description}; "
                      f"window {p.window.low:g}-{p.window.high:g}" for p in prepared)
        return dataclasses.replace(result.with_contour_time(extracted), image_notes=notes)

    def _confirm_large_step(self, views, images, prepared, result: FrameResult) -> FrameResult:
        """A frame that passed but moved more than ``confirm_step``: LOST if the walk from the last pose disagrees."""
        if result.lost:
            return result
        config = self._config
        turned, moved = pose_step(self._pose, result.pose, self._vertices)
        if turned <= config.confirm_step and moved <= config.confirm_step:
            return result
        # The walk's work counts this frame's fit too (its first attempt).
        walked, _ = self._fit_to_fixed_point(views, images, prepared, result, band_px=config.walk_band_px,
                                             start=self._pose)
        if walked.lost and walked.passed_image_tests:
            # The walk reached a pose the images support but it is still moving, or the views do not
            # determine it: the fixed-point fits and the track's tests that follow decide.
            return result.with_work_counted_in(walked)
        if walked.lost:
            # Nothing confirms the step: the wide band's fit alone can slide onto a wrong pose that passes
            # the image tests at their margin (measured: 16 deg off about the long axis, support 0.54).
            return dataclasses.replace(result.with_work_counted_in(walked), lost_reason=(
                f"a step not confirmed: the search band's fit turned the pose {turned:.1f} deg and moved it "
                f"{moved:.1f} mm from the last one (confirm_step {config.confirm_step:g}), and the walk from the "
                f"last pose is lost ({walked.lost_reason})"))
        apart_turned, apart_moved = pose_step(walked.pose, result.pose, self._vertices)
        if apart_turned <= STEP_AGREEMENT and apart_moved <= STEP_AGREEMENT:
            return result.with_work_counted_in(walked)
        return dataclasses.replace(result.with_work_counted_in(walked), lost_reason=(
            f"two fits of this frame disagree: the search band's turned the pose {turned:.1f} deg and moved it "
            f"{moved:.1f} mm from the last one (confirm_step {config.confirm_step:g}), the walk from the last pose "
            f"ends {apart_turned:.1f} deg / {apart_moved:.1f} mm away; both pass the image tests"))

    def _recover(self, views, images, prepared, result: FrameResult) -> tuple[FrameResult, float, bool]:
        """Default mode, a frame lost in the search band: ``(result, edge time s, settled)``.

        First a walk from the last good pose in the narrower ``walk_band_px``
        (the search band's clutter, another bone's edges, can pull a fit away
        where the bone moved a normal step), fitted until it stops moving;
        then the wide search: the GA on the edges of ``recovery_band_px``,
        confirmed in the normal band. Still lost: the first attempt (near the
        prediction), flagged lost, rather than a far pose the wider search
        settled on. ``settled``: the result is already a fixed point of the
        fit (the walk's), so it need not be fitted again from itself.
        """
        walked, _ = self._fit_to_fixed_point(views, images, prepared, result, band_px=self._config.walk_band_px,
                                             start=self._pose)
        if not walked.lost:
            return walked, 0.0, True
        started = time.perf_counter()
        wider = self._edges(views, images, prepared, band_px=self._config.recovery_band_px)
        retry = self._solve(views, wider, images, prepared)
        # Confirm in the normal band around the recovered pose (the fit still starts
        # from the last good one): the wide band need not cover the whole outline.
        edges = self._edges(views, images, prepared, pose=retry.pose)
        extracted = time.perf_counter() - started - retry.elapsed
        confirmed = self._solve(views, edges, images, prepared).with_work_of(walked, retry)
        if not confirmed.lost:
            return self._refine_in_fine_band(views, images, prepared, confirmed), extracted, False
        return result.with_work_counted_in(confirmed), extracted, False

    def track(self, views, contours) -> FrameResult:
        """Track one frame from its two views' contour pixels (no images: the loss tests use the contours only).

        Parameters
        ----------
        views : (XRayView, XRayView)
        contours : ((K_a, 2) float, (K_b, 2) float)
            Contour pixels ``(u, v)`` of the femur in each view.

        Returns
        -------
        FrameResult

        Raises
        ------
        RuntimeError
            If the tracker has not been initialised.
        """
        views = _check_views(views)
        contours = tuple(contours)
        if len(contours) != 2:
            raise ValueError(f"contours: expected one contour per view (2), got {len(contours)}")
        shape_open = not self._shape_fixed  # the shape is fitted in this frame if it gets fixed
        result = self._solve(views, tuple((contour, None) for contour in contours))
        return self._verified(self._commit(self._judge_track(views, result,
                                                             fitted_shape=shape_open and self._shape_fixed)))

    # ------------------------------------------------------------- internals
    def _use_model(self, side) -> None:
        self._side = side
        self._model = self._candidates[side]
        self._topology = self._topology_of(side)
        self._vertices = self._model.instance(self._weights)

    def _topology_of(self, side) -> MeshTopology:
        if side not in self._topologies:
            model = self._candidates[side]
            self._topologies[side] = MeshTopology.from_faces(model.faces, len(model.mean))
        return self._topologies[side]

    def _commit(self, result: FrameResult) -> FrameResult:
        """Start the next frame from ``result`` (or from the last good pose); ``result`` is returned."""
        # Default mode keeps the last good pose when a frame is lost, so that
        # the next frame searches from it instead of from a drifted pose; the
        # paper's frame t always starts from frame t-1's result.
        # A pose lost by a test of the track (determinacy, an untrusted shape) passed the image tests: the next
        # frame starts from it.
        if not result.lost or result.passed_image_tests or self._config.mode == "paper" or self._frame_index == 0:
            self._pose = result.pose
        self._frame_index += 1
        return result

def _check_views(views) -> tuple[XRayView, XRayView]:
    views = tuple(views)
    if len(views) != 2 or not all(isinstance(v, XRayView) for v in views):
        raise ValueError("views: expected two XRayView objects (view a, view b)")
    return views
