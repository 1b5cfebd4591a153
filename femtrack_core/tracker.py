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
  0.5 mm along the contour edges (the outline between vertices too); each
  frame a robust Levenberg--Marquardt refinement of the same point-to-ray
  distances, warm-started from the previous pose, with correspondences
  re-matched ICP-style; the paper's GA runs only at t = 0 (the landmark pose
  can be several mm and degrees off) and as a fallback when the mean residual
  says the track is lost. A bone does not change size: the scale is fitted
  with the shape at t = 0 and then fixed (a known shape keeps scale 1), so
  frames are tracked with the 6 rigid degrees of freedom.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.contours import extract_edges, polarity_reference, silhouette_band
from femtrack_core.cost import EDGE_SAMPLE_SPACING_MM, ContourObservation, Correspondences, match_view
from femtrack_core.ga import GAConfig, minimise_ga
from femtrack_core.geometry import XRayView, triangulate
from femtrack_core.silhouette import MeshTopology, sample_contour_edges
from femtrack_core.transform import EULER_SEQUENCE, SimilarityTransform, refine_similarity_l1, register_similarity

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
        Default mode: median point-to-ray distance (robust to clutter edges)
        above which a frame is declared lost and re-searched by the GA.
    edge_sigma_px : float, px
        :meth:`FemurTracker.track_images`: Canny smoothing.
    edge_low_threshold, edge_high_threshold : float or None
        Canny hysteresis thresholds on the [0, 1]-scaled image (``None``:
        scikit-image's defaults).
    band_px : float, px
        :meth:`FemurTracker.track_images`: edges are kept within this distance
        of the silhouette predicted by the previous pose (both modes).
    edge_polarity_min_cosine : float or None
        Default mode, :meth:`FemurTracker.track_images`: keep only edges whose
        image gradient agrees in direction and sign (cosine above this) with
        that of the predicted bone's blurred coverage, i.e. dark outside,
        bright inside (bones-bright images); drops the inner cortical edge and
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
    edge_sigma_px: float = 2.0
    edge_low_threshold: float | None = 0.02
    edge_high_threshold: float | None = 0.05
    band_px: float = 25.0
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
        positive("edge_sigma_px", self.edge_sigma_px)
        positive("band_px", self.band_px)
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
    lost : bool
        No silhouette in a view, or (default mode) the median distance stayed
        above ``lost_residual_mm`` after the global search.
    generations : int
        GA generations plus local-optimiser rounds run for this frame.
    evaluations : int
        Cost (or residual vector) evaluations.
    contours : tuple of (K, 2) float
        Contour pixels ``(u, v)`` used in each view.
    correspondences : tuple of Correspondences
        Final silhouette/contour matches per view (for display).
    elapsed : float, s
        Wall time of the optimisation.
    """

    frame_index: int
    pose: SimilarityTransform
    shape_weights: np.ndarray
    cost: float
    mean_distance: float
    lost: bool
    generations: int
    evaluations: int
    contours: tuple
    correspondences: tuple
    elapsed: float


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

    @property
    def config(self) -> TrackerConfig:
        return self._config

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
        """Silhouette pixels ``(u, v)`` of the current pose in each view, ((J_a, 2), (J_b, 2))."""
        if self._pose is None:
            raise RuntimeError("predicted_silhouettes: the tracker is not initialised")
        world = self._pose.apply(self._vertices)
        silhouettes = []
        for view in _check_views(views):
            ends, along = sample_contour_edges(world, self._topology, view.source, EDGE_SAMPLE_SPACING_MM)
            points = (1.0 - along[:, None]) * world[ends[:, 0]] + along[:, None] * world[ends[:, 1]]
            silhouettes.append(view.project(points[view.in_front(points)]))
        return tuple(silhouettes)

    def extract_contours(self, views, images, masks=(None, None)) -> tuple:
        """Edge pixels of each image within ``band_px`` of the predicted silhouette.

        Parameters
        ----------
        views : (XRayView, XRayView)
        images : ((H, W) array, (H, W) array)
        masks : ((H, W) bool or None, (H, W) bool or None)
            Optional extra regions of interest (e.g. the field of view).

        Returns
        -------
        contours : ((K_a, 2) float, (K_b, 2) float)
        """
        config = self._config
        test_polarity = config.mode == "default" and config.edge_polarity_min_cosine is not None
        contours = []
        for view, image, mask, silhouette in zip(views, images, masks, self.predicted_silhouettes(views)):
            image = np.asarray(image)
            if image.shape != (view.image_size[1], view.image_size[0]):
                raise ValueError(f"images: expected shape {(view.image_size[1], view.image_size[0])} "
                                 f"(the calibration's height x width), got {image.shape}")
            band = silhouette_band(silhouette, image.shape, config.band_px)
            if mask is not None:
                band &= np.asarray(mask, dtype=bool)
            # Blurred over half the band, the predicted coverage still gives the
            # outline's direction where the true outline is up to ~band_px away.
            reference = (polarity_reference(self._pose.apply(self._vertices), self._model.faces, view,
                                            config.band_px / 2.0, window=band) if test_polarity else None)
            contours.append(extract_edges(image, sigma=config.edge_sigma_px, low_threshold=config.edge_low_threshold,
                                          high_threshold=config.edge_high_threshold, mask=band,
                                          expected_direction=reference,
                                          min_cosine=config.edge_polarity_min_cosine or 0.0))
        return tuple(contours)

    def track_images(self, views, images, masks=(None, None)) -> FrameResult:
        """Track one frame from its two images (contours by :meth:`extract_contours`)."""
        return self.track(views, self.extract_contours(views, images, masks))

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
        if self._pose is None:
            raise RuntimeError("track: the tracker is not initialised; call initialise() with landmarks first")
        views = _check_views(views)
        contours = tuple(contours)
        if len(contours) != 2:
            raise ValueError(f"contours: expected one contour per view (2), got {len(contours)}")
        observations = [ContourObservation(view, contour) for view, contour in zip(views, contours)]
        started = time.perf_counter()
        counter = _Counter()
        first_frame = self._frame_index == 0
        pose = self._optimise_pose(observations, self._pose, counter, global_search=first_frame)
        if first_frame and not self._shape_fixed:
            self._weights = fit_shape(self._model, self._topology, observations, pose, self._weights,
                                      silhouette=self._config.silhouette,
                                      iterations=self._config.shape_iterations,
                                      noise_mm=self._config.shape_noise_mm,
                                      robust_scale_mm=self._robust_scale)
            self._vertices = self._model.instance(self._weights)
            self._shape_fixed = True
            pose = self._optimise_pose(observations, pose, counter, global_search=self._config.mode == "paper")
        matches = _match_all(pose.apply(self._vertices), self._topology, observations, self._config.silhouette)
        cost = float(sum(m.distances.sum() for m in matches)) if matches else np.inf
        pixels = sum(len(o.contour) for o in observations)
        mean_distance = cost / pixels
        median_distance = float(np.median(np.concatenate([m.distances for m in matches]))) if matches else np.inf
        lost = not np.isfinite(median_distance) or (self._config.mode == "default"
                                                     and median_distance > self._config.lost_residual_mm)
        result = FrameResult(self._frame_index, pose, self._weights.copy(), cost, mean_distance, lost,
                             counter.generations, counter.evaluations,
                             tuple(o.contour for o in observations), tuple(matches or ()),
                             time.perf_counter() - started)
        self._pose = pose
        self._frame_index += 1
        return result

    # ------------------------------------------------------------- internals
    @property
    def _robust_scale(self) -> float | None:
        return self._config.robust_scale_mm if self._config.mode == "default" else None

    def _optimise_pose(self, observations, start, counter, *, global_search: bool) -> SimilarityTransform:
        config = self._config
        if config.mode == "paper":
            return self._ga_pose(observations, start, counter, fit_scale=True)
        fit_scale = not self._shape_known and self._frame_index == 0
        if not global_search:
            pose = refine_pose(self._vertices, self._topology, observations, start,
                               iterations=config.refine_iterations, robust_scale_mm=config.robust_scale_mm,
                               fit_scale=fit_scale, counter=counter)
            if _median_distance(pose, self._vertices, self._topology, observations,
                                config.silhouette) <= config.lost_residual_mm:
                return pose
        # First frame, or the local optimiser lost the track: global search, then refine.
        pose = self._ga_pose(observations, start, counter, fit_scale=fit_scale)
        return refine_pose(self._vertices, self._topology, observations, pose,
                           iterations=config.refine_iterations, robust_scale_mm=config.robust_scale_mm,
                           fit_scale=fit_scale, counter=counter)

    def _ga_pose(self, observations, start, counter, *, fit_scale: bool) -> SimilarityTransform:
        vertices, topology, silhouette = self._vertices, self._topology, self._config.silhouette
        # A fixed scale keeps its gene at 0 (the GA still draws it, harmlessly).
        gene_mask = np.array([1, 1, 1, 1, 1, 1, 1 if fit_scale else 0], dtype=float)

        def objective(deltas):
            deltas = deltas * gene_mask
            posed, valid = posed_population(vertices, start, deltas)
            costs = np.full(len(deltas), np.inf)
            for index in np.flatnonzero(valid):
                matches = _match_all(posed[index], topology, observations, silhouette)
                if matches is not None:
                    costs[index] = sum(m.distances.sum() for m in matches)
            return costs

        result = minimise_ga(objective, np.zeros(7), np.asarray(self._config.ga_half_range), self._rng,
                             self._config.ga)
        counter.generations += result.generations
        counter.evaluations += result.evaluations
        return start.perturbed(result.best * gene_mask)


def posed_population(vertices, start: SimilarityTransform, deltas) -> tuple[np.ndarray, np.ndarray]:
    """World vertices of a population of poses near ``start``.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Model-frame vertices.
    start : SimilarityTransform
    deltas : (P, 7) float
        Local increments as in :meth:`SimilarityTransform.perturbed`.

    Returns
    -------
    posed : (P, V, 3) float, mm
    valid : (P,) bool
        False where the scale would not be positive (those rows are garbage).
    """
    deltas = as_array("deltas", deltas, (None, 7))
    rotations = (start.rotation * Rotation.from_euler(EULER_SEQUENCE, deltas[:, :3], degrees=True)).as_matrix()
    scales = start.scale + deltas[:, 6]
    translations = start.translation + deltas[:, 3:6]
    posed = scales[:, None, None] * np.einsum("pij,vj->pvi", rotations, vertices) + translations[:, None, :]
    return posed, scales > 0


def refine_pose(vertices, topology: MeshTopology, observations, start: SimilarityTransform, *,
                iterations: int = 30, robust_scale_mm: float = 1.0, silhouette: str = "contour_edges",
                fit_scale: bool = True, counter=None) -> SimilarityTransform:
    """Local pose refinement on the point-to-ray distances (default mode).

    ICP-style: match every contour pixel to its nearest projected silhouette
    point (as F_pose does), then solve for the similarity increment that
    minimises the robust (soft-L1) sum of squared point-to-ray vectors with
    Levenberg--Marquardt-type trust-region steps, and repeat until
    re-matching lowers that cost by less than 0.01 %.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Model-frame vertices of the (fixed) shape.
    topology : MeshTopology
    observations : sequence of ContourObservation
    start : SimilarityTransform
    iterations : int
        Maximum matching rounds.
    robust_scale_mm : float, mm
    silhouette : {"contour_vertices", "contour_edges"}
    fit_scale : bool
        Optimise the scale too (7 parameters) or keep ``start``'s (6).

    Returns
    -------
    SimilarityTransform
    """
    vertices = as_array("vertices", vertices, (topology.n_vertices, 3))
    n_parameters = 7 if fit_scale else 6
    pose = start
    previous_cost = np.inf
    for _ in range(positive_int("iterations", iterations)):
        matches = _match_all(pose.apply(vertices), topology, observations, silhouette)
        if matches is None:
            break
        model_points = np.concatenate([m.matched_points(vertices) for m in matches])
        origins = np.concatenate([o.rays.origins for o in observations])
        directions = np.concatenate([o.rays.directions for o in observations])

        def residuals(delta):
            moved = pose.perturbed(np.append(delta, [0.0] * (7 - n_parameters))).apply(model_points) - origins
            along = np.einsum("ij,ij->i", moved, directions)
            return (moved - along[:, None] * directions).ravel()

        solution = least_squares(residuals, np.zeros(n_parameters), loss="soft_l1", f_scale=robust_scale_mm,
                                 x_scale=np.array([1, 1, 1, 1, 1, 1, 0.01])[:n_parameters], method="trf")
        if counter is not None:
            counter.generations += 1
            counter.evaluations += solution.nfev
        pose = pose.perturbed(np.append(solution.x, [0.0] * (7 - n_parameters)))
        # Converged when re-matching no longer lowers the robust cost noticeably.
        if solution.cost > previous_cost * (1.0 - 1e-4):
            break
        previous_cost = solution.cost
    return pose


def fit_shape(model, topology: MeshTopology, observations, pose: SimilarityTransform, weights, *,
              silhouette: str = "contour_vertices", iterations: int = 10, noise_mm: float = 1.0,
              robust_scale_mm: float | None = None) -> np.ndarray:
    """SSM weights minimising F_shape (Eq. 6) at a fixed pose.

    Each iteration matches contour pixels to silhouette points as F_shape
    does, moves every matched silhouette point to the closest point of its
    contour ray (``C_k``), and solves in closed form for the weights whose
    instance best reaches those targets under the Gaussian shape prior
    (ridge regression, prior weight ``noise_mm^2 / variance``). The weights
    with the lowest F_shape over the iterations are returned.

    Parameters
    ----------
    model : ShapeModel
    topology : MeshTopology
    observations : sequence of ContourObservation
    pose : SimilarityTransform
    weights : (M,) float, mm
        Start weights.
    silhouette : {"contour_vertices", "contour_edges"}
    iterations : int
    noise_mm : float, mm
    robust_scale_mm : float or None
        If given, correspondences are re-weighted by the soft-L1 weight
        ``1 / sqrt(1 + (D / scale)^2)`` (iteratively reweighted least squares).

    Returns
    -------
    weights : (M,) float, mm
    """
    weights = as_array("weights", weights, (len(model.variances),))
    noise = positive("noise_mm", noise_mm)
    inverse_pose = pose.inverse()
    modes = np.asarray(model.modes, dtype=float)                 # (M, V, 3)
    prior = noise ** 2 / np.asarray(model.variances, dtype=float)
    best_weights, best_cost = weights.copy(), np.inf
    for _ in range(positive_int("iterations", iterations)):
        vertices = model.instance(weights)
        matches = _match_all(pose.apply(vertices), topology, observations, silhouette)
        if matches is None:
            break
        cost = sum(m.distances.sum() for m in matches)
        if cost < best_cost:
            best_weights, best_cost = weights.copy(), cost
        design, target, row_weights = [], [], []
        for match, observation in zip(matches, observations):
            ids, mix = match.vertex_ids[match.nearest], match.vertex_weights[match.nearest]
            points = np.einsum("ki,kij->kj", mix, pose.apply(vertices)[ids])
            rays = observation.rays
            along = np.einsum("ij,ij->i", points - rays.origins, rays.directions)
            closest = inverse_pose.apply(rays.origins + along[:, None] * rays.directions)
            mean_points = np.einsum("ki,kij->kj", mix, np.asarray(model.mean)[ids])
            design.append(np.einsum("ki,mkij->kjm", mix, modes[:, ids]).reshape(-1, len(prior)))
            target.append((closest - mean_points).ravel())
            scale = 1.0 if robust_scale_mm is None else 1.0 / np.sqrt(1.0 + (match.distances / robust_scale_mm) ** 2)
            row_weights.append(np.repeat(scale * np.ones(len(ids)), 3))
        design, target, row_weights = np.concatenate(design), np.concatenate(target), np.concatenate(row_weights)
        normal = design.T @ (row_weights[:, None] * design) + np.diag(prior)
        weights = np.linalg.solve(normal, design.T @ (row_weights * target))
    vertices = model.instance(weights)
    matches = _match_all(pose.apply(vertices), topology, observations, silhouette)
    if matches is not None and sum(m.distances.sum() for m in matches) < best_cost:
        best_weights = weights
    return best_weights


@dataclass
class _Counter:
    generations: int = 0
    evaluations: int = 0


def _match_all(world_vertices, topology, observations, silhouette) -> list[Correspondences] | None:
    matches = [match_view(world_vertices, topology, o, silhouette=silhouette) for o in observations]
    return None if any(m is None for m in matches) else matches


def _median_distance(pose, vertices, topology, observations, silhouette) -> float:
    """Median point-to-ray distance over both views: robust to edges of other bones."""
    matches = _match_all(pose.apply(vertices), topology, observations, silhouette)
    if matches is None:
        return np.inf
    return float(np.median(np.concatenate([m.distances for m in matches])))


def _check_views(views) -> tuple[XRayView, XRayView]:
    views = tuple(views)
    if len(views) != 2 or not all(isinstance(v, XRayView) for v in views):
        raise ValueError("views: expected two XRayView objects (view a, view b)")
    return views
