"""Femur tracking: landmark initialisation, pose and shape optimisation, tracking.

The paper's pipeline (Sect. 2.2--2.3):

1. **Initialisation** at t = 0: triangulate the landmarks clicked in both
   views (midpoints of the rays' common perpendiculars) and register the mean
   model's landmarks to them with a similarity transform (Eq. 3).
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
  frame is lost (:attr:`FrameResult.lost_reason`). A bone does not change
  size: the scale is fitted with the shape at t = 0 and then fixed (a known
  shape keeps scale 1), so frames are tracked with the 6 rigid degrees of
  freedom. Each pose comes with a covariance (:class:`Refinement`).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.contours import band_edges
from femtrack_core.cost import ContourObservation, match_views
from femtrack_core.ga import GAConfig
from femtrack_core.geometry import XRayView, triangulate
from femtrack_core.local_optimiser import Refinement, refine_pose
from femtrack_core.loss_detection import lost_reason as lost_reason_of
from femtrack_core.pose_search import search_pose_ga
from femtrack_core.shape_fit import fit_shape
from femtrack_core.silhouette import MeshTopology, contour_outline
from femtrack_core.transform import SimilarityTransform, refine_similarity_l1, register_similarity

MODES = ("paper", "default")

#: The paper's initial GA spread: +-10 deg, +-10 mm, +-0.1 scale.
PAPER_HALF_RANGE = (10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 0.1)


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`FemurTracker`.

    Attributes
    ----------
    mode : {"paper", "default"}
        See the module docstring.
    ga : GAConfig
        Genetic algorithm (the paper's 40 x 100 by default).
    ga_half_range : (7,) float
        Initial GA spread around the start pose: deg, deg, deg, mm, mm, mm, scale.
    optimise_shape : bool
        Fit the SSM weights at t = 0 (False: track the mean or given shape).
    shape_iterations : int
        Closed-form shape updates (correspondences re-matched each time).
    shape_noise_mm : float, mm
        Expected contour noise; the shape prior's weight is ``noise^2``, i.e.
        the MAP estimate with weights ~ N(0, variances).
    refine_iterations : int
        Default mode: maximum ICP rounds of the local optimiser.
    robust_scale_mm : float, mm
        Default mode: soft-L1 loss scale: residuals beyond it (edges of other
        bones, noise) count linearly, not quadratically.
    lost_residual_mm : float, mm
        Median point-to-ray distance (robust to clutter edges) above which a
        frame is lost; default mode then re-searches it with the GA.
    recovery_range_factor : float
        Default mode: a frame lost by the local optimiser is re-searched by
        the GA with ``ga_half_range`` times this (a wider global search).
    min_inside_fraction : float
        A pose whose projected vertices lie less than this fraction inside
        either image is lost (the bone leaves the field of view).
    min_contour_pixels : int
        A view with fewer contour pixels than this makes the frame lost
        without optimisation (the pose is not moved).
    min_support, support_px : float, float px
        A pose is lost if less than ``min_support`` of its projected
        silhouette in a view has an image contour pixel within
        ``support_px`` (a pose beside the bone can match the few edges of
        its band closely, so the distances alone do not show it). Parts of
        a true silhouette have no edge (folds inside the projection, weak
        or occluded outline), hence a fraction well below 1.
    edge_sigma_px : float, px
        :meth:`FemurTracker.track_images`: Canny smoothing.
    edge_low_threshold, edge_high_threshold : float or None
        Canny hysteresis thresholds on the [0, 1]-scaled image (``None``:
        scikit-image's defaults).
    band_px : float, px
        :meth:`FemurTracker.track_images`: edges are kept within this distance
        of the silhouette predicted by the previous pose (both modes).
    recovery_band_px : float, px
        Default mode, :meth:`FemurTracker.track_images`: the band of the
        second attempt at a lost frame.
    edge_polarity_min_cosine : float or None
        Default mode, :meth:`FemurTracker.track_images`: keep only edges whose
        image gradient agrees in direction and sign (cosine above this) with
        the inward normal of the nearest predicted outline point
        (:func:`~femtrack_core.silhouette.contour_outline`), i.e. dark
        outside, bright inside (bones-bright images); drops the inner cortical edge and
        crossing edges of other bones. ``None``: no test (paper mode never
        tests: the published pipeline takes every Canny edge in the band).
    seed : int
        Seed of the GA's random generator: a given seed gives identical tracks.
    """

    mode: str = "default"
    ga: GAConfig = field(default_factory=GAConfig)
    ga_half_range: tuple = PAPER_HALF_RANGE
    optimise_shape: bool = True
    shape_iterations: int = 10
    shape_noise_mm: float = 1.0
    refine_iterations: int = 30
    robust_scale_mm: float = 1.0
    lost_residual_mm: float = 1.5
    recovery_range_factor: float = 2.0
    min_inside_fraction: float = 0.5
    min_contour_pixels: int = 20
    min_support: float = 0.4
    support_px: float = 8.0
    edge_sigma_px: float = 2.0
    edge_low_threshold: float | None = 0.02
    edge_high_threshold: float | None = 0.05
    band_px: float = 25.0
    recovery_band_px: float = 100.0
    edge_polarity_min_cosine: float | None = 0.5
    seed: int = 0

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {self.mode!r}")
        if not isinstance(self.ga, GAConfig):
            raise ValueError(f"ga: expected GAConfig, got {type(self.ga).__name__}")
        half_range = as_array("ga_half_range", self.ga_half_range, (7,))
        if np.any(half_range <= 0):
            raise ValueError(f"ga_half_range: expected values > 0, got {half_range.tolist()}")
        object.__setattr__(self, "ga_half_range", tuple(half_range))
        positive_int("shape_iterations", self.shape_iterations)
        positive("shape_noise_mm", self.shape_noise_mm)
        positive_int("refine_iterations", self.refine_iterations)
        positive("robust_scale_mm", self.robust_scale_mm)
        positive("lost_residual_mm", self.lost_residual_mm)
        if not self.recovery_range_factor >= 1.0:
            raise ValueError(f"recovery_range_factor: expected a number >= 1, got {self.recovery_range_factor!r}")
        positive("support_px", self.support_px)
        positive_int("min_contour_pixels", self.min_contour_pixels)
        if not 0.0 <= self.min_support <= 1.0:
            raise ValueError(f"min_support: expected a number in [0, 1], got {self.min_support!r}")
        if not 0.0 <= self.min_inside_fraction <= 1.0:
            raise ValueError(f"min_inside_fraction: expected a number in [0, 1], got {self.min_inside_fraction!r}")
        positive("edge_sigma_px", self.edge_sigma_px)
        positive("band_px", self.band_px)
        positive("recovery_band_px", self.recovery_band_px)
        if self.edge_polarity_min_cosine is not None and not -1.0 < self.edge_polarity_min_cosine < 1.0:
            raise ValueError(f"edge_polarity_min_cosine: expected None or a number in (-1, 1), "
                             f"got {self.edge_polarity_min_cosine!r}")

    @property
    def silhouette(self) -> str:
        """Silhouette rule of the mode: ``"contour_vertices"`` (paper) or ``"contour_edges"``."""
        return "contour_vertices" if self.mode == "paper" else "contour_edges"


@dataclass(frozen=True)
class InitialPose:
    """Result of :meth:`FemurTracker.initialise`.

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
    """

    pose: SimilarityTransform
    landmarks_3d: np.ndarray
    ray_gaps: np.ndarray
    residuals: np.ndarray


@dataclass(frozen=True)
class FrameResult:
    """Outcome of one tracked frame.

    Attributes
    ----------
    frame_index : int
    pose : SimilarityTransform
        Model frame to world (mm).
    shape_weights : (M,) float, mm
    cost : float, mm
        ``F = sum of D_k`` over both views (Eq. 5) at the final pose.
    mean_distance : float, mm
        ``F`` divided by the number of contour pixels.
    median_distance : float, mm
        Median ``D_k`` over both views (robust to edges of other objects).
    lost_reason : str
        Why the pose cannot be trusted (``""`` if it can): the model leaves
        an image (less than ``min_inside_fraction`` of its projected vertices
        inside), no silhouette in a view, or the median distance above
        ``lost_residual_mm`` even after the global search. See :attr:`lost`.
    generations : int
        GA generations plus local-optimiser rounds run for this frame.
    evaluations : int
        Cost (or residual vector) evaluations.
    contours : tuple of (K, 2) float
        Contour pixels ``(u, v)`` used in each view.
    correspondences : tuple of Correspondences
        Final silhouette/contour matches per view (for display).
    covariance : (6, 6) float
        Default mode: the pose's covariance from the local optimiser
        (:attr:`Refinement.covariance`: translation mm, rotation rad about the
        world axes, order tx, ty, tz, rx, ry, rz); all zeros where not
        estimated (paper mode).
    elapsed : float, s
        Wall time of the optimisation.
    timings : dict of str to float, s
        Stages of the frame: ``"matching"`` (silhouettes of the model and
        their matching to the contours: every cost or residual evaluation),
        ``"optimiser"`` (the rest of :attr:`elapsed`: GA operators, solves,
        shape fit) and, from :meth:`FemurTracker.track_images`, ``"contours"``.
    """

    frame_index: int
    pose: SimilarityTransform
    shape_weights: np.ndarray
    cost: float
    mean_distance: float
    median_distance: float
    lost_reason: str
    generations: int
    evaluations: int
    contours: tuple
    correspondences: tuple
    covariance: np.ndarray
    elapsed: float
    timings: dict = field(default_factory=dict)

    @property
    def lost(self) -> bool:
        """True if the pose cannot be trusted (see :attr:`lost_reason`)."""
        return bool(self.lost_reason)


class FemurTracker:
    """Tracks one femur through a sequence of biplane frames.

    Parameters
    ----------
    model : femtrack_core.ssm.ShapeModel
        Shape model (its mean, modes, variances, faces and landmark vertices).
    config : TrackerConfig
    shape_weights : (M,) float, optional
        A known shape (then not optimised); default: the mean shape, optimised
        at t = 0 if ``config.optimise_shape``.
    """

    def __init__(self, model, config: TrackerConfig = TrackerConfig(), *, shape_weights=None):
        if not isinstance(config, TrackerConfig):
            raise ValueError(f"config: expected TrackerConfig, got {type(config).__name__}")
        self._model = model
        self._config = config
        self._topology = MeshTopology.from_faces(model.faces, len(model.mean))
        n_modes = len(model.variances)
        if shape_weights is None:
            self._weights = np.zeros(n_modes)
            self._shape_fixed = not config.optimise_shape or n_modes == 0
        else:
            self._weights = as_array("shape_weights", shape_weights, (n_modes,))
            self._shape_fixed = True
        self._shape_known = self._shape_fixed
        self._vertices = model.instance(self._weights)
        self._rng = np.random.default_rng(config.seed)
        self._pose: SimilarityTransform | None = None
        self._frame_index = 0
        self._executor: ThreadPoolExecutor | None = None

    @property
    def config(self) -> TrackerConfig:
        return self._config

    @property
    def model(self):
        """The shape model tracked (:class:`~femtrack_core.ssm.ShapeModel`)."""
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
        """Forget the pose (and a fitted shape): the next frame needs :meth:`initialise`."""
        self._pose = None
        self._frame_index = 0
        self._rng = np.random.default_rng(self._config.seed)
        if not self._shape_fixed:
            self._weights = np.zeros(len(self._model.variances))
            self._vertices = self._model.instance(self._weights)

    def initialise(self, views, landmarks_a, landmarks_b) -> InitialPose:
        """Landmark initialisation (paper Sect. 2.2, Eq. 3--4).

        Parameters
        ----------
        views : (XRayView, XRayView)
            The two calibrated views of frame 0.
        landmarks_a, landmarks_b : (L, 2) float
            Clicked pixels ``(u, v)`` of the model's landmarks, in the order
            of ``model.landmark_names``, in view a and view b.

        Returns
        -------
        InitialPose
        """
        view_a, view_b = _check_views(views)
        n_landmarks = len(self._model.landmark_vertices)
        pixels_a = as_array("landmarks_a", landmarks_a, (n_landmarks, 2))
        pixels_b = as_array("landmarks_b", landmarks_b, (n_landmarks, 2))
        points, gaps = triangulate(view_a.back_project(pixels_a), view_b.back_project(pixels_b))
        model_landmarks = self._vertices[self._model.landmark_vertices]
        # Closed form (Umeyama) first, then the paper's sum-of-distances Eq. 3.
        # Default mode keeps a known shape's scale at 1 (the paper always fits it).
        with_scale = self._config.mode == "paper" or not self._shape_known
        pose = refine_similarity_l1(model_landmarks, points,
                                    register_similarity(model_landmarks, points, with_scale=with_scale),
                                    with_scale=with_scale)
        self.reset()
        self._pose = pose
        residuals = np.linalg.norm(pose.apply(model_landmarks) - points, axis=1)
        return InitialPose(pose, points, gaps, residuals)

    def initialise_from_pose(self, pose: SimilarityTransform) -> None:
        """Initialise from a known pose instead of landmarks.

        E.g. the last good pose of an interrupted session or a reference
        tracker's pose. The next frame is treated as frame 0 (global search
        around ``pose`` and, if enabled, the shape fit).

        Parameters
        ----------
        pose : SimilarityTransform
            Model frame to world (mm).
        """
        if not isinstance(pose, SimilarityTransform):
            raise ValueError(f"pose: expected SimilarityTransform, got {type(pose).__name__}")
        self.reset()
        self._pose = pose

    def predicted_silhouettes(self, views) -> tuple:
        """Outline of the current pose in each view: contour-edge midpoints ``(u, v)``, ((J_a, 2), (J_b, 2)).

        The coarse outline the edge band is built around
        (:func:`~femtrack_core.silhouette.contour_outline`).
        """
        views = _check_views(views)
        if self._pose is None:
            raise RuntimeError("predicted_silhouettes: the tracker is not initialised")
        world = self._pose.apply(self._vertices)
        return tuple(contour_outline(world, self._topology, view)[0] for view in views)

    def extract_contours(self, views, images, masks=(None, None), *, band_px: float | None = None) -> tuple:
        """Edge pixels of each image within ``band_px`` of the predicted silhouette.

        Canny edges (:func:`femtrack_core.contours.band_edges`) in a band
        around the silhouette of the current pose; in default mode only those
        whose gradient agrees with the outline's predicted polarity (bright
        inside). The two views run in two threads (the edge kernel releases
        the GIL).

        Parameters
        ----------
        views : (XRayView, XRayView)
        images : ((H, W) array, (H, W) array)
        masks : ((H, W) bool or None, (H, W) bool or None)
            Optional extra regions of interest (e.g. the field of view).
        band_px : float, px, optional
            Half-width of the band (default: the configuration's ``band_px``).

        Returns
        -------
        contours : ((K_a, 2) float, (K_b, 2) float)
            Edge pixels ``(u, v)`` in Z (Morton) order.
        """
        views = _check_views(views)
        config = self._config
        band_px = positive("band_px", config.band_px if band_px is None else band_px)
        test_polarity = config.mode == "default" and config.edge_polarity_min_cosine is not None
        images, masks = tuple(images), tuple(masks)
        if len(images) != 2 or len(masks) != 2:
            raise ValueError(f"images, masks: expected two of each (view a, view b), got {len(images)}, {len(masks)}")
        for view, image in zip(views, images):
            if np.shape(image) != (view.image_size[1], view.image_size[0]):
                raise ValueError(f"images: expected shape {(view.image_size[1], view.image_size[0])} "
                                 f"(the calibration's height x width), got {np.shape(image)}")

        if self._pose is None:
            raise RuntimeError("extract_contours: the tracker is not initialised")
        world = self._pose.apply(self._vertices)

        def edges(view_index):
            # Each view in its thread: its outline, then its edges (the kernel releases the GIL).
            pixels, normals = contour_outline(world, self._topology, views[view_index])
            found, _ = band_edges(images[view_index], pixels, normals if test_polarity else None, band_px=band_px,
                                  sigma=config.edge_sigma_px, low_threshold=config.edge_low_threshold,
                                  high_threshold=config.edge_high_threshold,
                                  min_cosine=config.edge_polarity_min_cosine if test_polarity else None,
                                  mask=masks[view_index])
            # Z-order: neighbouring pixels mostly adjacent, so that the matching
            # kernels' first candidate (the previous pixel's match) is close.
            return found[_z_order(found)]

        return tuple(self._views_executor().map(edges, range(2)))

    def track_images(self, views, images, masks=(None, None)) -> FrameResult:
        """Track one frame from its two images (contours by :meth:`extract_contours`).

        In default mode a frame lost within the band around the predicted
        silhouette (the bone moved further than ``band_px``, or a wrong
        local minimum) is tried once more with the edges of the wider
        ``recovery_band_px`` band and the wider global search; if that is
        lost too, the first attempt's result is returned (flagged lost).
        """
        started = time.perf_counter()
        contours = self.extract_contours(views, images, masks)
        extracted = time.perf_counter() - started
        result = self._solve(views, contours)
        if result.lost and self._config.mode == "default" and self._frame_index > 0:
            started = time.perf_counter()
            wider = self.extract_contours(views, images, masks, band_px=self._config.recovery_band_px)
            retry = self._solve(views, wider)
            # Confirm in the normal band around the recovered pose: the wide band
            # around the last good pose need not cover the whole outline.
            last_good, self._pose = self._pose, retry.pose
            contours = self.extract_contours(views, images, masks)
            self._pose = last_good
            extracted += time.perf_counter() - started - retry.elapsed
            confirmed = _combined(result, retry, self._solve(views, contours))
            # Still lost: keep the first attempt (near the prediction), flagged
            # lost, rather than a far pose the wider search settled on.
            result = confirmed if not confirmed.lost else dataclasses.replace(
                result, **{name: getattr(confirmed, name) for name in ("generations", "evaluations", "elapsed",
                                                                      "timings")})
        self._commit(result)
        return dataclasses.replace(result, timings={**result.timings, "contours": extracted})

    def track(self, views, contours) -> FrameResult:
        """Track one frame from its two views' contour pixels.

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
        result = self._solve(views, contours)
        self._commit(result)
        return result

    # ------------------------------------------------------------- internals
    def _views_executor(self) -> ThreadPoolExecutor:
        """Two threads for per-view work and halves of GA populations (kernels release the GIL; made on first use)."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="femtrack-views")
        return self._executor

    def _solve(self, views, contours) -> FrameResult:
        """One frame's pose (and shape at t = 0); the pose and frame index are left to :meth:`_commit`."""
        if self._pose is None:
            raise RuntimeError("track: the tracker is not initialised; call initialise() with landmarks first")
        views = _check_views(views)
        contours = tuple(contours)
        if len(contours) != 2:
            raise ValueError(f"contours: expected one contour per view (2), got {len(contours)}")
        contours = tuple(as_array(f"contours[{i}]", contour, (None, 2)) for i, contour in enumerate(contours))
        for name, contour in zip(("a", "b"), contours):
            if len(contour) < self._config.min_contour_pixels:
                # Nothing to fit (the bone left the band or the image): report, do not move.
                return FrameResult(self._frame_index, self._pose, self._weights.copy(), np.inf, np.inf, np.inf,
                                   f"view {name}: only {len(contour)} contour pixels near the predicted silhouette "
                                   f"(min_contour_pixels {self._config.min_contour_pixels})", 0, 0, contours, (),
                                   np.zeros((6, 6)), 0.0, {"matching": 0.0, "optimiser": 0.0})
        observations = [ContourObservation(view, contour) for view, contour in zip(views, contours)]
        started = time.perf_counter()
        counter = _Counter()
        first_frame = self._frame_index == 0
        config = self._config
        pose, refinement = self._optimise_pose(observations, self._pose, counter, global_search=first_frame)
        if first_frame and not self._shape_fixed:
            self._weights = fit_shape(self._model, self._topology, observations, pose, self._weights,
                                      silhouette=config.silhouette, iterations=config.shape_iterations,
                                      noise_mm=config.shape_noise_mm, robust_scale_mm=self._robust_scale)
            self._vertices = self._model.instance(self._weights)
            self._shape_fixed = True
            pose, refinement = self._optimise_pose(observations, pose, counter, global_search=config.mode == "paper")
        # The local optimiser's last round already matched (at convergence its
        # step is below tolerance); the GA's result is matched once more.
        matches = (refinement.matches if refinement is not None
                   else match_views(pose.apply(self._vertices), self._topology, observations, config.silhouette))
        cost = float(sum(m.distances.sum() for m in matches)) if matches else np.inf
        pixels = sum(len(o.contour) for o in observations)
        median_distance = float(np.median(np.concatenate([m.distances for m in matches]))) if matches else np.inf
        lost_reason = lost_reason_of(pose.apply(self._vertices), views, observations, matches, median_distance,
                                     config)
        result = FrameResult(self._frame_index, pose, self._weights.copy(), cost, cost / pixels, median_distance,
                             lost_reason, counter.generations, counter.evaluations,
                             tuple(o.contour for o in observations), tuple(matches or ()),
                             np.zeros((6, 6)) if refinement is None else refinement.covariance,
                             elapsed := time.perf_counter() - started,
                             {"matching": counter.matching_s, "optimiser": elapsed - counter.matching_s})
        return result

    def _commit(self, result: FrameResult) -> None:
        # Default mode keeps the last good pose when a frame is lost, so that
        # the next frame searches from it instead of from a drifted pose; the
        # paper's frame t always starts from frame t-1's result.
        if not result.lost or self._config.mode == "paper" or self._frame_index == 0:
            self._pose = result.pose
        self._frame_index += 1

    @property
    def _robust_scale(self) -> float | None:
        return self._config.robust_scale_mm if self._config.mode == "default" else None

    def _optimise_pose(self, observations, start, counter, *, global_search: bool):
        """Pose of one frame and, in default mode, its local refinement (None after a bare GA)."""
        config = self._config
        if config.mode == "paper":
            return self._ga_pose(observations, start, counter, fit_scale=True), None
        fit_scale = not self._shape_known and self._frame_index == 0
        half_range = np.asarray(config.ga_half_range)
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
                                 executor=self._views_executor())
        counter.generations += refinement.rounds
        counter.evaluations += refinement.evaluations
        counter.matching_s += refinement.matching_s
        return refinement

    def _ga_pose(self, observations, start, counter, *, fit_scale: bool, half_range=None) -> SimilarityTransform:
        config = self._config
        search = search_pose_ga(self._vertices, self._topology, observations, start, self._rng, config=config.ga,
                                half_range=config.ga_half_range if half_range is None else half_range,
                                silhouette=config.silhouette, fit_scale=fit_scale, executor=self._views_executor())
        counter.generations += search.generations
        counter.evaluations += search.evaluations
        counter.matching_s += search.matching_s
        return search.pose


@dataclass
class _Counter:
    generations: int = 0
    evaluations: int = 0
    matching_s: float = 0.0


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
