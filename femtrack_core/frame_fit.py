"""How one frame is fitted: edges around the predicted outline, the optimisers, the fine band, the loss tests.

The steps of a frame (:meth:`FrameFitting._solve`, then
:meth:`FrameFitting._refine_in_fine_band` in default mode):

1. **Contours**: Canny edges of each image in a band around the outline the
   current pose predicts (default mode: only edges of the outline's polarity).
2. **Pose** (:meth:`FrameFitting._fit`): at frame 0 the GA (paper Sect. 2.3),
   then the shape fit (:func:`~femtrack_core.shape_fit.fit_shape`) and the pose
   again; later frames the paper's GA (paper mode) or the robust Gauss--Newton
   refinement (:func:`~femtrack_core.local_optimiser.refine_pose`), with the GA
   when it loses the track.
3. **Fine band** (default mode): the converged pose refined on the edges
   within ``fine_band_px`` of its own outline.
4. **Judgment** (:func:`~femtrack_core.loss_detection.check_pose`): whether the
   images support the pose.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from femtrack_core._checks import as_array
from femtrack_core.anatomy import clicked_origin_offset, clicked_turn_about_long_axis, has_anatomical_frame
from femtrack_core.contours import band_edges
from femtrack_core.cost import ContourObservation, match_views
from femtrack_core.frame_result import FrameResult, WorkCounter
from femtrack_core.local_optimiser import Refinement, refine_pose
from femtrack_core.loss_detection import (NOT_MEASURED, Determinacy, PoseCheck, ViewEvidence, check_determinacy,
                                          check_pose, check_shape, polarity_hint, pose_determinacy)
from femtrack_core.pose_search import search_pose_ga
from femtrack_core.shape_fit import fit_shape
from femtrack_core.silhouette import contour_outline, outer_contour_edges, outer_outline
from femtrack_core.transform import SimilarityTransform

#: How the reason of a pose LOST only because nothing verified its fitted shape about the long axis begins
#: (its image tests passed; see ``FrameFitting._check_against_start``).
NOT_VERIFIED = "not verified about the long axis"

#: How far clicked epicondyles may misread a fit's turn about the long axis (deg): a fit is refused beyond
#: ``ok_max_error_deg`` less this. Measured with 2 px clicks: the read turn within 0.75 deg of minus the fit's true
#: error on 15 runs of held-out femurs (S02, S05, S12), 0.5 deg on a simulated scene (a fit 3.1 deg off read 2.6).
CLICKED_TURN_MARGIN_DEG = 1.0

#: How far clicked epicondyles may misplace the anatomical origin (mm): a fit is refused beyond
#: ``ok_max_error_mm`` less this. Measured with 0.5 px clicks of 1.2 mm pixels on 20 simulated scenes: the read offset
#: within 0.45 mm of minus the fit's true error.
CLICKED_ORIGIN_MARGIN_MM = 0.5

#: How far paper mode's local judging fit may itself be off (deg, mm): a GA pose farther than
#: ``ok_max_error_deg`` / ``ok_max_error_mm`` less these from that fit's optimum is not trusted
#: (``FrameFitting._judge_paper_pose``).
LOCAL_OPTIMUM_MARGIN_DEG = 1.0
LOCAL_OPTIMUM_MARGIN_MM = 1.0

#: What frame 0's fit is checked against when the track started from clicks (their triangulated epicondyles).
CLICKED_EPICONDYLES = "the clicked epicondyles"

__all__ = ["CLICKED_ORIGIN_MARGIN_MM", "CLICKED_TURN_MARGIN_DEG", "LOCAL_OPTIMUM_MARGIN_DEG", "LOCAL_OPTIMUM_MARGIN_MM",
           "NOT_VERIFIED", "FrameFitting", "pose_step", "support_rank"]


@dataclasses.dataclass(frozen=True)
class TrackStart:
    """What a track started from (the tracker's ``None``: neither, the automatic initialisation).

    Attributes
    ----------
    landmarks : (7, 3) float, mm, or None
        The clicks' triangulated landmarks (world), whose epicondyles check
        frame 0's fit with its shape; ``None``: an initial pose, which
        vouches for the turn about the long axis itself.
    """

    landmarks: np.ndarray | None


@dataclasses.dataclass(frozen=True)
class ShapeTrust:
    """Why the poses of a shape fitted at frame 0 are not trusted (``""`` each: they are), kept with the shape.

    Attributes
    ----------
    frame0_lost : str
        That frame 0 was lost: its reason.
    unverified : str
        Nothing checked the fit's turn about the long axis
        (:meth:`FrameFitting._check_against_start`).
    refused_by_start : str
        The track's start (its clicked epicondyles) refused that fit.
    """

    frame0_lost: str = ""
    unverified: str = ""
    refused_by_start: str = ""


class FrameFitting:
    """The frame steps of :class:`~femtrack_core.tracker.FemurTracker` (mixed into it).

    They read the tracker's configuration, current pose, shape (weights,
    vertices, topology, whether it is fixed), frame index, random state and
    image reading (``_imaging``); :meth:`_solve` and :meth:`_fit` change the
    shape at frame 0; committing a frame's pose is the tracker's (``_commit``).
    """

    def _decide_polarities(self, views, images, masks, pose: SimilarityTransform) -> None:
        """Each view's polarity read from the image around the outer outline of the model at ``pose`` (frame 0)."""
        world = pose.apply(self._vertices)
        for index, (view, image) in enumerate(zip(views, images)):
            pixels, normals = outer_outline(world, self._topology, view)
            self._imaging.decide_polarity(index, image, pixels, normals,
                                          self._imaging.field_of_view(index, image, masks[index]))

    def _views_executor(self) -> ThreadPoolExecutor:
        """Two threads for per-view work and halves of GA populations (kernels release the GIL; made on first use)."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="femtrack-views")
        return self._executor

    def _outline_edges(self, world, view):
        """The interior edges the default mode fits in ``view`` (``None``: all; see ``TrackerConfig.silhouette``)."""
        if self._config.silhouette == "all":
            return None
        # The outer outline at this pose, and the edges near it, where it may move within a frame.
        outer = outer_contour_edges(world, self._topology, view)
        for _ in range(2):
            near = np.zeros(self._topology.n_vertices, dtype=bool)
            near[self._topology.edges[outer].ravel()] = True
            outer = near[self._topology.edges].any(axis=1)
        return outer

    def _edges(self, views, images, prepared, *, band_px: float | None = None, pose=None,
               polarity: bool | None = None) -> tuple:
        """Each view's edge pixels ``(u, v)`` (Z order) and their unit gradients, in a band around the prediction.

        Canny edges (:func:`femtrack_core.contours.band_edges`) of the
        bone-bright reading of each image inside its field of view, within
        ``band_px`` of the outline of the current pose (or ``pose``); in default mode (or with
        ``polarity``) only those whose gradient agrees with the outline's (bright inside). The
        two views run in two threads (the edge kernel releases the GIL).
        """
        config = self._config
        band_px = config.band_px if band_px is None else band_px
        polarity = config.mode == "default" if polarity is None else polarity
        test_polarity = polarity and config.edge_polarity_min_cosine is not None
        world = (self._pose if pose is None else pose).apply(self._vertices)

        def edges(index):
            pixels, normals = contour_outline(world, self._topology, views[index],
                                              self._outline_edges(world, views[index]))
            found, directions = band_edges(
                images[index], pixels, normals if test_polarity else None, band_px=band_px,
                sigma=config.edge_sigma_px, low_threshold=config.edge_low_threshold,
                high_threshold=config.edge_high_threshold,
                min_cosine=config.edge_polarity_min_cosine if test_polarity else None,
                mask=prepared[index].field_of_view.mask, intensity_window=prepared[index].window.as_endpoints())
            # Z-order: neighbouring pixels mostly adjacent, so that the matching
            # kernels' first candidate (the previous pixel's match) is close.
            order = _z_order(found)
            return found[order], directions[order]

        return tuple(self._views_executor().map(edges, range(2)))

    def _solve(self, views, edges, images=None, prepared=None, *, assess: bool = True,
               local: bool = False) -> FrameResult:
        """One frame's pose (and shape at t = 0); the pose and frame index are left to the tracker (``_commit``).

        ``edges`` holds ``(contour, directions or None)`` per view; with
        ``images`` and ``prepared`` the loss tests use the images too.
        ``assess=False`` leaves the loss tests to the caller: the result is
        LOST (:data:`_NOT_JUDGED`) until a later step judges a pose.
        ``local=True``: the local fit of a tracked frame even at frame 0 (no
        GA, no shape fit: :meth:`_fit_to_fixed_point`). In paper mode a pose
        the loss tests pass is judged by the default mode's fit from it
        (:meth:`_judge_paper_pose`).
        """
        if self._pose is None:
            raise RuntimeError("track: the tracker is not initialised; call initialise() with landmarks first")
        contours = tuple(as_array(f"contours[{i}]", contour, (None, 2)) for i, (contour, _) in enumerate(edges))
        evidence = None if images is None else tuple(
            ViewEvidence(image, p.field_of_view.mask, p.window.polarity, directions)
            for image, p, (_, directions) in zip(images, prepared, edges))
        sparse = self._sparse_view(contours)
        if sparse is not None:
            # Nothing to fit (the bone left the band or the image): report, do not move.
            hint = polarity_hint(self._pose.apply(self._vertices), self._topology, views, evidence)
            return FrameResult.unfitted(self._frame_index, self._pose, self._weights,
                                        f"view {sparse[0]}: only {sparse[1]} contour pixels near the predicted "
                                        f"silhouette (min_contour_pixels {self._config.min_contour_pixels}){hint}",
                                        contours=contours)
        observations = [ContourObservation(view, contour) for view, contour in zip(views, contours)]
        started = time.perf_counter()
        counter = WorkCounter()
        start = self._pose.apply(self._vertices)
        self._edge_masks = [self._outline_edges(start, view) for view in views]
        shape = (self._weights, self._vertices, self._shape_fixed)
        fitted = self._assess(views, observations, *self._fit(observations, counter, local=local), evidence,
                              judge=assess)
        config = self._config
        if self._frame_index == 0 and not local and config.mode == "default" and (
                fitted[3].lost or min(fitted[3].support) < config.frame0_retry_support):
            # Frame 0 fitted poorly: clicks or an initial pose farther off than the GA's spread. A wider
            # search from the same start, with the shape fitted again; the better-supported fit wins.
            first, first_shape = fitted, (self._weights, self._vertices, self._shape_fixed)
            self._weights, self._vertices, self._shape_fixed = shape
            wider = self._assess(views, observations, *self._fit(observations, counter,
                                                               range_factor=config.recovery_range_factor), evidence)
            if support_rank(first[3]) >= support_rank(wider[3]):
                fitted = first
                self._weights, self._vertices, self._shape_fixed = first_shape
            else:
                fitted = wider
        pose, refinement, matches, check = fitted
        cost = float(sum(m.distances.sum() for m in matches)) if matches else np.inf
        pixels = sum(len(o.contour) for o in observations)
        median_distance = float(np.median(np.concatenate([m.distances for m in matches]))) if matches else np.inf
        result = FrameResult(self._frame_index, pose, self._weights.copy(), cost, cost / pixels, median_distance,
                             check.reason, counter.generations, counter.evaluations,
                             tuple(o.contour for o in observations), tuple(matches or ()),
                             np.zeros((6, 6)) if refinement is None else refinement.covariance,
                             elapsed := time.perf_counter() - started,
                             {"matching": counter.matching_s, "optimiser": elapsed - counter.matching_s},
                             check.support, check.region_agreement, determinacy=self._determinacy(refinement))
        if config.mode == "paper" and assess and not result.lost:
            result = self._judge_paper_pose(views, result, images, prepared)
        return result

    def _sparse_view(self, contours) -> tuple[str, int] | None:
        """``(view name, pixels)`` of the first view with fewer than ``min_contour_pixels`` contour pixels, or None."""
        return next(((name, len(contour)) for name, contour in zip("ab", contours)
                     if len(contour) < self._config.min_contour_pixels), None)

    def _judge_paper_pose(self, views, result: FrameResult, images=None, prepared=None) -> FrameResult:
        """Paper mode's GA pose judged by the default mode's fit from it (the published pose stays the GA's).

        The GA stops after its generations wherever it is, and its edges (no
        polarity test, the wide band only) let clutter hold it: nothing says
        how far its pose is from what the images support, nor how well the
        views determine it (measured on the squat sequences of S12 and S20: a
        pose 3.1 deg off with every image test passed, and a local fit of the
        GA's own edges from it moved only 1.4 deg). The default mode's fit from
        it measures both: the local fit on the edges of the model's polarity
        in the band around it, then on those of the fine band around that
        (without ``images``: on the frame's contours, all the evidence there
        is). A GA pose farther than
        ``ok_max_error_deg`` less :data:`LOCAL_OPTIMUM_MARGIN_DEG` (or
        ``ok_max_error_mm`` less :data:`LOCAL_OPTIMUM_MARGIN_MM`) from that
        fit is LOST (the image tests passed); the determinacy is the fit's.
        The judging work is not the GA's (not in the frame's generations and
        evaluations); its time is in the frame's.
        """
        config = self._config
        started = time.perf_counter()
        pose, refinement = result.pose, None
        # Without images one fit of the contours (which _solve checked): they are the same in both bands.
        for band_px in (config.band_px, config.fine_band_px) if images is not None else (None,):
            contours = result.contours if band_px is None else [contour for contour, _ in self._edges(
                views, images, prepared, band_px=band_px, pose=pose, polarity=True)]
            sparse = self._sparse_view(contours)
            if sparse is not None:
                return dataclasses.replace(result, lost_reason=(
                    f"the GA's pose is not judged: view {sparse[0]}: only {sparse[1]} edge pixels of the model's "
                    f"polarity within {band_px:g} px of the outline (min_contour_pixels "
                    f"{config.min_contour_pixels})"), elapsed=result.elapsed + time.perf_counter() - started)
            observations = [ContourObservation(view, contour) for view, contour in zip(views, contours)]
            refinement = self._refine(observations, pose, WorkCounter(), fit_scale=True)
            pose = refinement.pose
        turned, moved = pose_step(result.pose, pose, self._vertices)
        judged = dataclasses.replace(result, determinacy=self._determinacy(refinement),
                                     elapsed=result.elapsed + time.perf_counter() - started)
        if turned <= config.ok_max_error_deg - LOCAL_OPTIMUM_MARGIN_DEG and (
                moved <= config.ok_max_error_mm - LOCAL_OPTIMUM_MARGIN_MM):
            return judged
        return dataclasses.replace(judged, passed_image_tests=True, lost_reason=(
            f"the GA's pose is not settled: the default mode's fit from it turned it {turned:.1f} deg and moved it "
            f"{moved:.1f} mm (ok_max_error_deg {config.ok_max_error_deg:g} / ok_max_error_mm "
            f"{config.ok_max_error_mm:g}, less {LOCAL_OPTIMUM_MARGIN_DEG:g} / {LOCAL_OPTIMUM_MARGIN_MM:g} for that "
            f"fit's own error)"))

    def _refine_in_fine_band(self, views, images, prepared, result: FrameResult) -> FrameResult:
        """The default mode's last step: the pose refined on the edges within ``fine_band_px`` of itself.

        The search band (``band_px``) must hold the bone wherever it moved
        since the last frame, so it also holds edges of neighbouring
        structures (another bone, an implant's tray, beads) that a robust
        loss still feels; around the converged pose a narrow band keeps only
        the outline's own edges. The loss tests are made on them.
        """
        config = self._config
        started = time.perf_counter()
        edges = self._edges(views, images, prepared, band_px=config.fine_band_px, pose=result.pose)
        sparse = self._sparse_view([contour for contour, _ in edges])
        if sparse is not None:
            # The outline has almost no edge near it: no pose to trust (whatever the wide band said).
            return dataclasses.replace(result, lost_reason=(
                f"view {sparse[0]}: only {sparse[1]} contour pixels within fine_band_px {config.fine_band_px:g} "
                f"of the fitted outline (min_contour_pixels {config.min_contour_pixels})"))
        observations = [ContourObservation(view, contour) for view, (contour, _) in zip(views, edges)]
        counter = WorkCounter()
        extracted = time.perf_counter() - started
        refinement = self._refine(observations, result.pose, counter, fit_scale=False)
        evidence = tuple(ViewEvidence(image, p.field_of_view.mask, p.window.polarity, directions)
                         for image, p, (_, directions) in zip(images, prepared, edges))
        pose, refinement, matches, check = self._assess(views, observations, refinement.pose, refinement, evidence)
        if matches is None:
            return dataclasses.replace(result, lost_reason=check.reason)
        cost = float(sum(m.distances.sum() for m in matches))
        median_distance = float(np.median(np.concatenate([m.distances for m in matches])))
        elapsed = time.perf_counter() - started
        timings = dict(result.timings)
        timings["contours"] = timings.get("contours", 0.0) + extracted
        timings["matching"] += counter.matching_s
        timings["optimiser"] += elapsed - extracted - counter.matching_s
        return dataclasses.replace(
            result, pose=pose, cost=cost, mean_distance=cost / sum(len(o.contour) for o in observations),
            median_distance=median_distance, lost_reason=check.reason,
            generations=result.generations + counter.generations, evaluations=result.evaluations + counter.evaluations,
            contours=tuple(o.contour for o in observations), correspondences=tuple(matches),
            covariance=refinement.covariance, elapsed=result.elapsed + elapsed - extracted, timings=timings,
            support=check.support, region_agreement=check.region_agreement, determinacy=self._determinacy(refinement))

    def _fit_to_fixed_point(self, views, images, prepared, result: FrameResult, *, band_px: float | None = None,
                            start: SimilarityTransform | None = None) -> tuple[FrameResult, bool]:
        """A pose fitted again and again from its own last fit until it stops moving.

        A local fit from a wrong start can stop on its way to the right pose
        (the edge band it started with held only part of the outline), where
        the image tests may pass as well as at the right pose; the next fit
        from there moves on. So up to ``recovery_fits`` times: the edges
        within ``band_px`` (default ``band_px``) of the pose, the local fit,
        the fine band, the loss tests; from ``start`` (default
        ``result.pose``). Returns ``(result, converged)``: the last fit,
        judged by the loss tests; if it still moved the pose by more than
        ``converged_step`` and passed them, LOST "not converged" (the image
        tests passed: the next frame starts from it).
        """
        config = self._config
        saved, attempts = self._pose, [result]
        previous = result.pose if start is None else start
        try:
            for _ in range(config.recovery_fits):
                self._pose = previous
                extracting = time.perf_counter()
                edges = self._edges(views, images, prepared, band_px=band_px)
                extracted = time.perf_counter() - extracting
                again = self._solve(views, edges, images, prepared, assess=False, local=True).with_contour_time(
                    extracted)
                if np.isfinite(again.median_distance):
                    again = self._refine_in_fine_band(views, images, prepared, again)
                turned, moved = pose_step(previous, again.pose, self._vertices)
                attempts.append(again)
                previous = again.pose
                if turned <= config.converged_step and moved <= config.converged_step:
                    return again.with_work_of(*attempts[:-1]), True
        finally:
            self._pose = saved
        last = attempts[-1].with_work_of(*attempts[:-1])
        if last.lost or len(attempts) == 1:
            return last, False
        reason = (f"not converged after a lost frame: {len(attempts)} fits, each from the last one's pose; the last "
                  f"still turned it {turned:.1f} deg and moved it {moved:.1f} mm (converged_step "
                  f"{config.converged_step:g})")
        return dataclasses.replace(last, lost_reason=reason, passed_image_tests=True), False

    def _fit(self, observations, counter, *, range_factor: float = 1.0, local: bool = False):
        """The frame's pose from the current one (GA first at frame 0, then the shape fit); ``(pose, refinement)``."""
        config = self._config
        first_frame = self._frame_index == 0 and not local
        pose, refinement = self._optimise_pose(observations, self._pose, counter, global_search=first_frame,
                                               range_factor=range_factor)
        if first_frame and not self._shape_fixed:
            self._weights = fit_shape(self._model, self._topology, observations, pose, self._weights,
                                      silhouette=config.silhouette_points, iterations=config.shape_iterations,
                                      noise_mm=config.shape_noise_mm, robust_scale_mm=self._robust_scale)
            self._vertices = self._model.instance(self._weights)
            self._shape_fixed = True
            pose, refinement = self._optimise_pose(observations, pose, counter, global_search=config.mode == "paper")
        return pose, refinement

    def _assess(self, views, observations, pose, refinement, evidence, *, judge: bool = True):
        """``(pose, refinement, matches, PoseCheck)`` of a fitted pose (``judge=False``: :data:`_NOT_JUDGED`)."""
        # The local optimiser's last round already matched (at convergence its
        # step is below tolerance); the GA's result is matched once more.
        matches = (refinement.matches if refinement is not None
                   else match_views(pose.apply(self._vertices), self._topology, observations,
                                    self._config.silhouette_points))
        median_distance = float(np.median(np.concatenate([m.distances for m in matches]))) if matches else np.inf
        if not judge:
            return pose, refinement, matches, _NOT_JUDGED
        check = check_pose(pose.apply(self._vertices), self._topology, views, observations, matches, median_distance,
                           self._config, evidence, first_frame=self._frame_index == 0)
        if not check.lost and self._frame_index == 0 and not self._shape_known:
            # The shape fitted in this frame 0 (an SSM's): pose and shape can absorb each other's error.
            reason = check_shape(self._weights, self._model.variances, self._config)
            if reason:
                check = dataclasses.replace(check, reason=reason)
        return pose, refinement, matches, check

    def _determinacy(self, refinement) -> Determinacy:
        """How well the views determine a local fit's pose (not measured after a bare GA)."""
        if refinement is None:
            return NOT_MEASURED
        return pose_determinacy(refinement.information, self._config.ok_max_error_mm, self._config.ok_max_error_deg)

    def _judge_track(self, views, result: FrameResult, *, fitted_shape: bool,
                     start: SimilarityTransform | None = None) -> FrameResult:
        """The tests of the track on a frame that passed the image tests (:attr:`FrameResult.passed_image_tests`).

        The views must determine the pose; and a shape fitted at frame 0
        (``fitted_shape``: in this frame) is only trusted if that frame's pose
        was: a start far off is fitted with a shape that absorbs the error,
        and later frames can then fit the images well with both wrong. With
        the shape fitted, a frame 0 that ends farther from its ``start`` (the
        pose clicks or an initial pose gave) than the GA's spread around it
        is lost too: the images and the start disagree, and the shape may
        have absorbed the difference (measured: a held-out femur, clicks with
        5 px noise, the fit 16 deg from them and 17 deg off about the long
        axis, with the image tests passed). So is a frame 0 whose fit, with
        the shape, the start's epicondyles turn about the long axis by more
        than ``ok_max_error_deg``; a fit nothing could check that way is not
        trusted at all (:meth:`_check_against_start`).
        """
        if fitted_shape and start is not None and not result.lost:
            turned, moved = pose_step(start, result.pose, self._vertices)
            spread = np.asarray(self._config.ga_half_range)
            if turned > spread[:3].max() or moved > spread[3:6].max():
                result = dataclasses.replace(result, passed_image_tests=True, lost_reason=(
                    f"frame 0's fit, with the shape, ended {turned:.1f} deg and {moved:.1f} mm from the pose the "
                    f"landmarks or the initial pose gave, beyond the GA's spread around it (ga_half_range "
                    f"{spread[:3].max():g} deg, {spread[3:6].max():g} mm): the images and the start disagree and "
                    f"the shape may have absorbed the difference (clicks off?)"))
        measurable = not result.lost and self._frame_index == 0 and has_anatomical_frame(self._model)
        if measurable and self._start is not None and self._start.landmarks is not None:
            # Frame 0 of clicks, any shape: what the silhouettes cannot check, measured once (the node shows it).
            clicked = self._start.landmarks
            result = dataclasses.replace(
                result, clicked_turn_deg=clicked_turn_about_long_axis(self._model, self._weights, result.pose, clicked),
                clicked_origin_mm=clicked_origin_offset(self._model, self._weights, result.pose, clicked))
        if fitted_shape:
            # Kept as long as this shape is (until a reset or the next frame 0 fits it again).
            refused, unverified = (self._check_against_start(result.clicked_turn_deg, result.clicked_origin_mm)
                                   if measurable else ("", ""))
            if refused:
                result = dataclasses.replace(result, passed_image_tests=True, lost_reason=refused)
            self._shape_trust = ShapeTrust(result.lost_reason, unverified, refused)
        if result.lost:
            return result
        reason = check_determinacy(result.determinacy, views, result.pose.translation, self._config)
        if not reason and self._shape_trust.frame0_lost:
            reason = (f"the shape fitted at frame 0 is not trusted: that frame was lost "
                      f"({self._shape_trust.frame0_lost})")
        return dataclasses.replace(result, lost_reason=reason, passed_image_tests=True) if reason else result

    def _check_against_start(self, turn: float, offset) -> tuple[str, str]:
        """``(refused, unverified)``: frame 0's fit with its shape against the epicondyles of the track's start.

        ``turn``: :attr:`FrameResult.clicked_turn_deg` of the fit (deg; NaN without clicked epicondyles);
        ``offset``: :attr:`FrameResult.clicked_origin_mm` of the fit ((3,) mm; NaN without).

        The silhouettes alone can trade a turn of the femur about its long
        axis for a shape that makes up for it: measured on held-out femurs
        with 2 px clicks, SSM fits 6-8 deg off about the long axis with every
        image test passed, where the clicked epicondyles turned the fit's
        medio-lateral axis by 6.3-6.7 deg; on the well-fitted femurs by
        0.4-0.8 deg. The clicked epicondyles measure the error the silhouettes
        cannot (an initial pose vouches for it instead): ``refused`` says why
        the fit is turned beyond ``ok_max_error_deg`` less
        :data:`CLICKED_TURN_MARGIN_DEG` (``""``: it is not). Without them (the
        automatic initialisation, clicks without both epicondyles) nothing
        measures it, and the same trade-off was measured without clicks (a
        held-out femur fitted 7.8 deg off about the long axis, every frame
        passing the image tests): ``unverified`` says so, and the tracker
        trusts no pose of that shape (``""``: it was checked or vouched for).
        The clicked epicondyles' midpoint is the anatomical origin: a fit whose
        origin lies beyond ``ok_max_error_mm`` less
        :data:`CLICKED_ORIGIN_MARGIN_MM` from it along an anatomical axis is
        refused too: the silhouettes let pose and shape trade a shift of the
        origin as well (measured on the tests' small scenes: a fit 2.8 mm off
        along Y and 3.8 deg about X, every image test passed, its origin read
        2.7 mm off; the read offset within 0.45 mm of minus the true error on
        20 scenes).
        """
        limit = self._config.ok_max_error_deg
        trade = (f"the silhouettes can trade a turn of the femur about its long axis for the fitted shape (measured: "
                 f"held-out femurs 6-8 deg off with every image test passed), and nothing checked this fit's turn "
                 f"to within ok_max_error_deg {limit:g}; click both epicondyles in both views, or track a CT shape")
        if self._start is None:
            return "", f"{NOT_VERIFIED}: the shape was fitted from the images alone; {trade}"
        source = CLICKED_EPICONDYLES
        if self._start.landmarks is None:
            return "", ""  # an initial pose: it vouches for the turn (only the GA-spread test above checks it)
        if not np.isfinite(turn):
            return "", (f"{NOT_VERIFIED}: the shape was fitted without {source} (not both "
                        f"clicked in both views); {trade}")
        # Both readings come from the same clicked epicondyles: the offset is finite with the turn.
        reach = self._config.ok_max_error_mm - CLICKED_ORIGIN_MARGIN_MM
        if np.abs(offset).max() > reach:
            axis = "XYZ"[int(np.argmax(np.abs(offset)))]
            return (f"frame 0's fit, with the shape, disagrees with {source}: their midpoint (the anatomical origin) "
                    f"lies {np.abs(offset).max():.1f} mm from the fit's along {axis} (ok_max_error_mm "
                    f"{self._config.ok_max_error_mm:g} less {CLICKED_ORIGIN_MARGIN_MM:g} for the clicks' own "
                    f"error); pose and shape may have traded against each other (click the epicondyles again, "
                    f"or track a CT shape)"), ""
        if abs(turn) <= limit - CLICKED_TURN_MARGIN_DEG:
            return "", ""
        return (f"frame 0's fit, with the shape, disagrees with {source}: they turn its medio-lateral axis "
                f"{turn:+.1f} deg about the long axis (ok_max_error_deg {limit:g} less "
                f"{CLICKED_TURN_MARGIN_DEG:g} for the clicks' own error); pose and shape may have traded "
                f"against each other (click the epicondyles again, or track a CT shape)"), ""

    @property
    def _robust_scale(self) -> float | None:
        return self._config.robust_scale_mm if self._config.mode == "default" else None

    def _optimise_pose(self, observations, start, counter, *, global_search: bool, range_factor: float = 1.0):
        """Pose of one frame and, in default mode, its local refinement (None after a bare GA)."""
        config = self._config
        if config.mode == "paper":
            return self._ga_pose(observations, start, counter, fit_scale=True), None
        fit_scale = not self._shape_known and self._frame_index == 0
        half_range = np.asarray(config.ga_half_range) * range_factor
        if not global_search:
            refinement = self._refine(observations, start, counter, fit_scale)
            if refinement.median_distance <= config.lost_residual_mm:
                return refinement.pose, refinement
            # The local optimiser lost the track: a wider global search.
            half_range = half_range * config.recovery_range_factor
        # First frame, or lost: global search, then refine.
        pose = self._ga_pose(observations, start, counter, fit_scale=fit_scale, half_range=half_range)
        refinement = self._refine(observations, pose, counter, fit_scale)
        return refinement.pose, refinement

    def _refine(self, observations, start, counter, fit_scale) -> "Refinement":
        config = self._config
        refinement = refine_pose(self._vertices, self._topology, observations, start,
                                 iterations=config.refine_iterations, robust_scale_mm=config.robust_scale_mm,
                                 fit_scale=fit_scale, correlation_px=2.0 * config.edge_sigma_px,
                                 executor=self._views_executor(), edge_masks=self._edge_masks)
        counter.generations += refinement.rounds
        counter.evaluations += refinement.evaluations
        counter.matching_s += refinement.matching_s
        return refinement

    def _ga_pose(self, observations, start, counter, *, fit_scale: bool, half_range=None) -> SimilarityTransform:
        config = self._config
        # Both modes' GA on the paper's silhouette points (the contour edges' vertices): in default mode the
        # local refinement that follows fits the samples along the edges, and the GA only has to bring it
        # into its basin, 3-5x faster per pose (measured on the DRR benchmark's frame 0: 2.1-3.7 s CPU
        # instead of 6.4-12.3 s, the same statuses and frame-0 poses within 0.06 deg / mm).
        search = search_pose_ga(self._vertices, self._topology, observations, start, self._rng, config=config.ga,
                                half_range=config.ga_half_range if half_range is None else half_range,
                                silhouette="contour_vertices", fit_scale=fit_scale,
                                executor=self._views_executor())
        counter.generations += search.generations
        counter.evaluations += search.evaluations
        counter.matching_s += search.matching_s
        return search.pose


def _z_order(pixels) -> np.ndarray:
    """Order of integer pixels ``(u, v)`` (K, 2) along the Z (Morton) curve, (K,) int."""
    def spread(values):
        # Interleave the 16 bits of each coordinate with zeros (bit-twiddling).
        values = values & 0xFFFF
        values = (values | (values << 8)) & 0x00FF00FF
        values = (values | (values << 4)) & 0x0F0F0F0F
        values = (values | (values << 2)) & 0x33333333
        return (values | (values << 1)) & 0x55555555

    integer = np.round(pixels).astype(np.int64)
    return np.argsort(spread(integer[:, 0]) | (spread(integer[:, 1]) << 1), kind="stable")


#: The verdict of a pose the loss tests have not judged yet (never reported as OK).
_NOT_JUDGED = PoseCheck("pose not judged by the loss tests", (float("nan"), float("nan")), (float("nan"), float("nan")))


def support_rank(check: PoseCheck) -> tuple:
    """Which of two fits of a frame is better: a trusted one, then the one with the better-supported view."""
    return (not check.lost, float(np.nan_to_num(min(check.support), nan=0.0)))


def pose_step(before: SimilarityTransform, after: SimilarityTransform, vertices) -> tuple[float, float]:
    """How far ``after`` is from ``before``: ``(rotation angle deg, displacement of the vertices' centroid mm)``."""
    centroid = np.mean(vertices, axis=0)
    turned = np.degrees((before.rotation.inv() * after.rotation).magnitude())
    moved = np.linalg.norm(after.apply(centroid[None])[0] - before.apply(centroid[None])[0])
    return float(turned), float(moved)

