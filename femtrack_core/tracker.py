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
  +-10 deg, +-10 mm, +-0.1 scale).
* ``"default"``: faster and more accurate. Silhouette points sampled every
  0.5 mm along the contour edges (the outline between vertices too); edges
  kept only where their polarity agrees with the predicted outline; each
  frame a robust Gauss--Newton refinement of the same point-to-ray distances
  (their component normal to the silhouette, analytic Jacobian, one compiled
  matching round per view), warm-started from the previous pose, with
  correspondences re-matched ICP-style. The paper's GA runs only at t = 0
  (the landmark pose can be several mm and degrees off) and, wider, when a
  frame is lost (:attr:`FrameResult.lost_reason`). The converged pose is
  refined once more on the edges within ``fine_band_px`` of its own outline,
  where the edges of neighbouring structures no longer pull. A bone does not change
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
from femtrack_core.acquisition import AutomaticInitialisation, support_rank
from femtrack_core.contours import band_edges
from femtrack_core.cost import ContourObservation, match_views
from femtrack_core.frame_result import FrameResult, WorkCounter
from femtrack_core.geometry import XRayView
from femtrack_core.imaging import ImagePreparation
from femtrack_core.initialisation import InitialPose, initial_pose_from_clicks, side_candidates
from femtrack_core.local_optimiser import Refinement, refine_pose
from femtrack_core.loss_detection import (
    NOT_MEASURED,
    Determinacy,
    PoseCheck,
    ViewEvidence,
    check_determinacy,
    check_pose,
    polarity_hint,
    pose_determinacy,
)
from femtrack_core.pose_search import search_pose_ga
from femtrack_core.shape_fit import fit_shape
from femtrack_core.silhouette import MeshTopology, contour_outline, outer_contour_edges
from femtrack_core.tracker_config import MODES, PAPER_HALF_RANGE, TrackerConfig
from femtrack_core.transform import SimilarityTransform

__all__ = ["MODES", "PAPER_HALF_RANGE", "FemurTracker", "FrameResult", "Refinement", "TrackerConfig"]


class FemurTracker(AutomaticInitialisation):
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
        self._frame_index = 0
        self._executor: ThreadPoolExecutor | None = None
        # Per view, the interior edges the local optimiser fits this frame (None: all).
        self._edge_masks: list = [None, None]
        # initialisation "auto": lost frames in a row, and whether a track was started (then re-acquisition
        # keeps its knee and shape).
        self._lost_in_row = 0
        self._started = False
        self._scale = 1.0
        # Why the frame 0 the shape was fitted at was lost ("": it was not, or no shape was fitted).
        self._untrusted_shape = ""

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
        self._frame_index = 0
        self._lost_in_row = 0
        self._started = False
        self._rng = np.random.default_rng(self._config.seed)
        self._imaging.reset()
        if not self._shape_fixed:
            self._weights = np.zeros(len(self._model.variances))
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
            Clicked pixels ``(u, v)`` of the model's landmarks, in the order
            of ``model.landmark_names``, in view a and view b; a row of NaN
            where the landmark was not clicked in that view.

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

        With ``initialisation="auto"`` a tracker without a pose (before the
        first frame, after :meth:`reset`, or after ``reacquire_after_lost``
        lost frames in a row) finds the femur itself (:mod:`femtrack_core.acquisition`): the
        candidates of :func:`~femtrack_core.global_search.search_poses` are
        each fitted as a frame 0 (GA, shape fit, refinement, loss tests), and
        the best is kept only if it passes the loss tests and no distinct
        candidate fits nearly as well; otherwise the frame is lost with the
        reason and the next frame searches again.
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
            if self._config.initialisation != "auto":
                raise RuntimeError("track_images: the tracker is not initialised; call initialise() first")
            return self._acquire(views, images, masks)
        result = self._track_frame(views, images, masks)
        if self._config.initialisation == "auto" and self._frame_index > 1:
            self._lost_in_row = self._lost_in_row + 1 if result.lost and not result.passed_image_tests else 0
            if self._lost_in_row >= self._config.reacquire_after_lost:
                # Re-acquire at the next frame: the knee, the shape, its scale and the polarity stay.
                self._scale = float(self._pose.scale)
                self._pose, self._frame_index, self._lost_in_row = None, 0, 0
        return result

    def _track_frame(self, views, images, masks) -> FrameResult:
        """:meth:`track_images` from the current pose (the frame's pose is committed)."""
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
        if result.lost and fine:
            started = time.perf_counter()
            wider = self._edges(views, images, prepared, band_px=self._config.recovery_band_px)
            retry = self._solve(views, wider, images, prepared)
            # Confirm in the normal band around the recovered pose: the wide band
            # around the last good pose need not cover the whole outline.
            last_good, self._pose = self._pose, retry.pose
            edges = self._edges(views, images, prepared)
            self._pose = last_good
            extracted += time.perf_counter() - started - retry.elapsed
            confirmed = _combined(result, retry, self._solve(views, edges, images, prepared))
            if not confirmed.lost:
                confirmed = self._refine_in_fine_band(views, images, prepared, confirmed)
            # Still lost: keep the first attempt (near the prediction), flagged
            # lost, rather than a far pose the wider search settled on.
            result = confirmed if not confirmed.lost else dataclasses.replace(
                result, **{name: getattr(confirmed, name) for name in ("generations", "evaluations", "elapsed",
                                                                      "timings")})
        elif self._config.mode == "default" and self._frame_index == 0 and np.isfinite(result.median_distance):
            result = self._refine_in_fine_band(views, images, prepared, result)
        result = self._judge_track(views, result, fitted_shape=shape_open and self._shape_fixed)
        self._commit(result)
        notes = tuple(f"polarity {p.polarity_note}; field of view: {p.field_of_view.description}; "
                      f"window {p.window.low:g}-{p.window.high:g}" for p in prepared)
        timings = {**result.timings, "contours": extracted + result.timings.get("contours", 0.0)}
        return dataclasses.replace(result, timings=timings, image_notes=notes)

    def _decide_polarities(self, views, images, masks, pose: SimilarityTransform) -> None:
        """Each view's polarity read from the image around the outer outline of the model at ``pose`` (frame 0)."""
        world = pose.apply(self._vertices)
        for index, (view, image) in enumerate(zip(views, images)):
            pixels, normals = contour_outline(world, self._topology, view,
                                              outer_contour_edges(world, self._topology, view))
            self._imaging.decide_polarity(index, image, pixels, normals,
                                          self._imaging.field_of_view(index, image, masks[index]))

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
        result = self._judge_track(views, result, fitted_shape=shape_open and self._shape_fixed)
        self._commit(result)
        return result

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

    def _edges(self, views, images, prepared, *, band_px: float | None = None, pose=None) -> tuple:
        """Each view's edge pixels ``(u, v)`` (Z order) and their unit gradients, in a band around the prediction.

        Canny edges (:func:`femtrack_core.contours.band_edges`) of the
        bone-bright reading of each image inside its field of view, within
        ``band_px`` of the outline of the current pose (or ``pose``); in default mode only
        those whose gradient agrees with the outline's (bright inside). The
        two views run in two threads (the edge kernel releases the GIL).
        """
        config = self._config
        band_px = config.band_px if band_px is None else band_px
        test_polarity = config.mode == "default" and config.edge_polarity_min_cosine is not None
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

    def _solve(self, views, edges, images=None, prepared=None, *, assess: bool = True) -> FrameResult:
        """One frame's pose (and shape at t = 0); the pose and frame index are left to :meth:`_commit`.

        ``edges`` holds ``(contour, directions or None)`` per view; with
        ``images`` and ``prepared`` the loss tests use the images too.
        ``assess=False`` leaves the loss tests to the caller: the result is
        LOST (:data:`_NOT_JUDGED`) until a later step judges a pose.
        """
        if self._pose is None:
            raise RuntimeError("track: the tracker is not initialised; call initialise() with landmarks first")
        contours = tuple(as_array(f"contours[{i}]", contour, (None, 2)) for i, (contour, _) in enumerate(edges))
        evidence = None if images is None else tuple(
            ViewEvidence(image, p.field_of_view.mask, p.window.polarity, directions)
            for image, p, (_, directions) in zip(images, prepared, edges))
        for name, contour in zip(("a", "b"), contours):
            if len(contour) < self._config.min_contour_pixels:
                # Nothing to fit (the bone left the band or the image): report, do not move.
                hint = polarity_hint(self._pose.apply(self._vertices), self._topology, views, evidence)
                return FrameResult(self._frame_index, self._pose, self._weights.copy(), np.inf, np.inf, np.inf,
                                   f"view {name}: only {len(contour)} contour pixels near the predicted silhouette "
                                   f"(min_contour_pixels {self._config.min_contour_pixels}){hint}", 0, 0, contours,
                                   (), np.zeros((6, 6)), 0.0, {"matching": 0.0, "optimiser": 0.0})
        observations = [ContourObservation(view, contour) for view, contour in zip(views, contours)]
        started = time.perf_counter()
        counter = WorkCounter()
        start = self._pose.apply(self._vertices)
        self._edge_masks = [self._outline_edges(start, view) for view in views]
        shape = (self._weights, self._vertices, self._shape_fixed)
        fitted = self._assess(views, observations, *self._fit(observations, counter), evidence, judge=assess)
        config = self._config
        if self._frame_index == 0 and config.mode == "default" and (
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
        return FrameResult(self._frame_index, pose, self._weights.copy(), cost, cost / pixels, median_distance,
                           check.reason, counter.generations, counter.evaluations,
                           tuple(o.contour for o in observations), tuple(matches or ()),
                           np.zeros((6, 6)) if refinement is None else refinement.covariance,
                           elapsed := time.perf_counter() - started,
                           {"matching": counter.matching_s, "optimiser": elapsed - counter.matching_s},
                           check.support, check.region_agreement, determinacy=self._determinacy(refinement))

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
        for name, (contour, _) in zip("ab", edges):
            if len(contour) < config.min_contour_pixels:
                # The outline has almost no edge near it: no pose to trust (whatever the wide band said).
                return dataclasses.replace(result, lost_reason=(
                    f"view {name}: only {len(contour)} contour pixels within fine_band_px {config.fine_band_px:g} "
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
            covariance=refinement.covariance, elapsed=result.elapsed + elapsed, timings=timings,
            support=check.support, region_agreement=check.region_agreement, determinacy=self._determinacy(refinement))

    def _fit(self, observations, counter, *, range_factor: float = 1.0):
        """The frame's pose from the current one (GA first at frame 0, then the shape fit); ``(pose, refinement)``."""
        config = self._config
        first_frame = self._frame_index == 0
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
        return pose, refinement, matches, check

    def _determinacy(self, refinement) -> Determinacy:
        """How well the views determine a local fit's pose (not measured after a bare GA)."""
        if refinement is None:
            return NOT_MEASURED
        return pose_determinacy(refinement.information, self._config.ok_max_error_mm, self._config.ok_max_error_deg)

    def _judge_track(self, views, result: FrameResult, *, fitted_shape: bool) -> FrameResult:
        """The tests of the track on a frame that passed the image tests (:attr:`FrameResult.passed_image_tests`).

        The views must determine the pose; and a shape fitted at frame 0
        (``fitted_shape``: in this frame) is only trusted if that frame's pose
        was: a start far off is fitted with a shape that absorbs the error,
        and later frames can then fit the images well with both wrong.
        """
        if fitted_shape:
            # Kept as long as this shape is (a reset keeps a fitted shape).
            self._untrusted_shape = result.lost_reason
        if result.lost:
            return result
        reason = check_determinacy(result.determinacy, views, result.pose.translation, self._config)
        if not reason and self._untrusted_shape:
            reason = f"the shape fitted at frame 0 is not trusted: that frame was lost ({self._untrusted_shape})"
        return dataclasses.replace(result, lost_reason=reason, passed_image_tests=True) if reason else result

    def _commit(self, result: FrameResult) -> None:
        # Default mode keeps the last good pose when a frame is lost, so that
        # the next frame searches from it instead of from a drifted pose; the
        # paper's frame t always starts from frame t-1's result.
        # A pose lost by a test of the track passed the image tests: the next frame starts from it.
        if not result.lost or result.passed_image_tests or self._config.mode == "paper" or self._frame_index == 0:
            self._pose = result.pose
        self._frame_index += 1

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
        search = search_pose_ga(self._vertices, self._topology, observations, start, self._rng, config=config.ga,
                                half_range=config.ga_half_range if half_range is None else half_range,
                                silhouette=config.silhouette_points, fit_scale=fit_scale,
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


def _combined(*attempts: FrameResult) -> FrameResult:
    """The last attempt at a frame, with the work of all of them (generations, evaluations, times)."""
    return dataclasses.replace(
        attempts[-1], generations=sum(a.generations for a in attempts),
        evaluations=sum(a.evaluations for a in attempts), elapsed=sum(a.elapsed for a in attempts),
        timings={stage: sum(a.timings[stage] for a in attempts) for stage in attempts[-1].timings})


def _check_views(views) -> tuple[XRayView, XRayView]:
    views = tuple(views)
    if len(views) != 2 or not all(isinstance(v, XRayView) for v in views):
        raise ValueError("views: expected two XRayView objects (view a, view b)")
    return views
