"""Settings of :class:`~femtrack_core.tracker.FemurTracker`: the modes and every threshold, validated."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.ga import GAConfig
from femtrack_core.imaging import FIELD_OF_VIEW_RULES, POLARITIES
from femtrack_core.ssm import SIDES

MODES = ("paper", "default")
#: ``side`` values: decided at initialisation, or the knee.
SIDE_RULES = ("auto",) + SIDES
#: ``silhouette`` values.
SILHOUETTE_RULES = ("all", "outer")
#: ``initialisation`` values: the femur found from the images until clicks or a pose arrive, or only those.
INITIALISATION_RULES = ("auto", "landmarks", "pose")

#: ``auto_backoff_after``: the longest wait between two searches, frames.
AUTO_MAX_WAIT_FRAMES = 31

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
        A pose is lost if less than ``min_support`` of its projected outline
        in a view has an image edge of the model's polarity (gradient into
        the model, :attr:`edge_polarity_min_cosine`) within ``support_px``
        (:func:`~femtrack_core.loss_detection.check_pose`): a pose beside the
        bone can match the few edges of its band closely, so the distances
        alone do not show it. Parts of a true outline have no edge (folds
        inside the projection, weak or occluded outline), hence a fraction
        well below 1.
    frame0_retry_support : float
        Default mode: a frame 0 that is lost, or whose worse view has less
        support than this, is searched again with the GA's spread times
        ``recovery_range_factor`` (clicks or an initial pose farther off
        than the spread); the better-supported fit is kept. It is also the
        ``min_support`` of frame 0 in both modes: the first pose has no
        history to be checked against, and a correct one is supported along
        70-98 % of its outline on the validation DRRs.
    min_region_agreement : float
        A pose is lost if less than this fraction of its outline in a view
        has the inside brighter than the outside in the bone-bright reading
        of the image (:func:`~femtrack_core.loss_detection.region_agreement`).
    min_determinacy_mm : float, mm
        Default mode: a pose is lost ("not determined by the views") if
        moving it ``ok_max_error_mm`` or turning it ``ok_max_error_deg``
        along its weakest direction changes its outline's point-to-ray
        distances by less than this RMS
        (:func:`~femtrack_core.loss_detection.check_determinacy`); the
        tracker goes on from it. 0: no test.
    min_shape_probability : float
        Frame 0 of an SSM: the fitted shape is not trusted (the frame is
        lost, and so are the later frames fitted with it) if its squared
        Mahalanobis distance from the mean shape is beyond all but this
        fraction of the model's shapes (chi-squared, one degree of freedom
        per mode; :func:`~femtrack_core.loss_detection.check_shape`). 0: no test.
    ok_max_error_mm, ok_max_error_deg : float, mm and deg
        The pose error status OK promises not to exceed (the determinacy test's move).
    image_polarity : {"auto", "bright", "dark"}
        How the images show bone (:mod:`femtrack_core.imaging`): ``"auto"``
        decides per view at initialisation from the image around the
        initial pose's outline.
    field_of_view : {"auto", "none"}
        ``"auto"``: edges only inside the exposed disc or rectangle
        (:func:`~femtrack_core.imaging.detect_field_of_view`); ``"none"``:
        the whole image (masks given to :meth:`FemurTracker.track_images`
        always win).
    side : {"auto", "left", "right"}
        The knee. A model of known side (``ShapeModel.side``) is mirrored
        for the other knee; ``"auto"`` decides at initialisation from the
        landmarks (the mirror image of a femur's landmarks does not fit it),
        keeping the model's own side for an initial pose.
    max_landmark_rms_mm, max_landmark_residual_mm : float, mm
        :meth:`FemurTracker.initialise` refuses clicks (``ValueError``) whose
        registered model landmarks miss the triangulated ones by more than
        ``max_landmark_rms_mm`` RMS or ``max_landmark_residual_mm`` for one
        landmark (a swapped medial/lateral pair, the wrong knee's model).
        Clicks with 5 px noise on the validation DRRs stay below 6.5 / 12 mm.
    max_ray_gap_px : float, px
        ... or whose two rays of one landmark pass farther apart than this
        many pixel footprints at the landmark (a mis-click across the
        epipolar line; 5 px click noise stays below 10).
    silhouette : {"all", "outer"}
        Which contour edges the default mode fits to the image: all of them
        (bone: its cortex shows the folds inside the projection too), or only
        those on the outer outline of the projection (solid metal shows no
        folds inside its shadow); the edge band follows. The GA (frame 0,
        recovery, paper mode) and the loss tests use the same contour edges
        in both cases: all, and the outer outline
        (:mod:`femtrack_core.loss_detection`).
    edge_sigma_px : float, px
        :meth:`FemurTracker.track_images`: Canny smoothing.
    edge_low_threshold, edge_high_threshold : float or None
        Canny hysteresis thresholds on the [0, 1]-scaled image (``None``:
        scikit-image's defaults).
    band_px : float, px
        :meth:`FemurTracker.track_images`: edges are kept within this distance
        of the silhouette predicted by the previous pose (both modes).
    fine_band_px : float, px
        Default mode, :meth:`FemurTracker.track_images`: the pose found in
        ``band_px`` is refined once more on the edges within this distance of
        its own outline (edges of neighbouring structures in the wide band
        bias a robust fit), and the loss tests are made there.
    recovery_band_px : float, px
        Default mode, :meth:`FemurTracker.track_images`: the band of the
        second attempt at a lost frame.
    walk_band_px : float, px
        Default mode, :meth:`FemurTracker.track_images`: a frame lost in the
        search band is first fitted from the last good pose with the edges
        within this narrower band, again and again around each new pose
        (``recovery_fits`` times, until it stops moving): the search band's
        clutter (another bone's edges) can pull a fit away where the bone
        moved a normal step; then, if still lost, the wide search
        (``recovery_band_px``, the GA).
    recovery_fits : int
        Default mode, :meth:`FemurTracker.track_images`: a pose recovered
        from an untrusted start (the frame after one lost by the image tests,
        or found by the second attempt; and a known shape's lost frame 0) is
        fitted again from itself, up to this many times, until a fit moves
        it by at most ``converged_step``; one still moving is LOST ("not
        converged": a fit that stopped on its way from a wrong start can pass
        the image tests as well as the right pose) and the next frame starts
        from it. 0: no such fits.
    converged_step : float, deg and mm
        ``recovery_fits``: a pose has converged when a fit from it turns it by
        at most this many degrees and moves the model's centroid by at most
        this many millimetres.
    confirm_step : float, deg and mm
        Default mode: a tracked frame whose pose turned by more than this many
        degrees or moved the centroid by more than this many millimetres from
        the last one is fitted again by the walk (from the last pose, in the
        ``walk_band_px`` band, until it stops moving); the frame is LOST if the
        walk is lost (nothing confirms the step) or passes the loss tests but
        ends more than 2 deg / 2 mm away (two fits of it disagree). The wide
        band can slide on another bone's edges and pass the tests at their
        margin (measured: 14.7 deg off, support 0.51; 16 deg off with noise,
        blur and a calibration error, support 0.54); a femur does not turn
        that far between frames at fluoroscopy rates unless the walk can
        follow it.
    edge_polarity_min_cosine : float or None
        Default mode, :meth:`FemurTracker.track_images`: keep only edges whose
        image gradient agrees in direction and sign (cosine above this) with
        the inward normal of the nearest predicted outline point
        (:func:`~femtrack_core.silhouette.contour_outline`), i.e. dark
        outside, bright inside (bones-bright images); drops the inner cortical edge and
        crossing edges of other bones. ``None``: no test (paper mode never
        tests: the published pipeline takes every Canny edge in the band).
    initialisation : {"auto", "landmarks", "pose"}
        How a track starts. ``"auto"`` (the default): :meth:`FemurTracker.track_images` finds the femur
        from the two images itself (:mod:`femtrack_core.acquisition`) before the first frame and after
        ``reacquire_after_lost`` lost frames in a row; clicks or a pose given to
        :meth:`FemurTracker.initialise` / :meth:`FemurTracker.initialise_from_pose` are used whenever
        they come (measured on the validation DRRs with views 90 deg apart: within 0.6 deg / 0.6 mm of
        the clicks' frame 0 in 5-7 s; with views 10 deg apart, L0-L10, and on the JTML radiographs'
        implant it finds nothing and reports the frames lost). Default mode only: paper mode, the
        published method, starts from clicks or a pose alone (``"auto"`` is ``"landmarks"`` there, see
        :attr:`searches_images`). ``"landmarks"``: only clicks (or a known pose), as the paper; frames
        without them cannot be tracked. ``"pose"``: only a known pose (the ROS layer refuses clicks).
    auto_orientations : int
        ``"auto"``: orientations of the coarse search per model (both knees for a model of known side).
    auto_max_ambiguity : float
        ``"auto"``: a found pose is refused (lost, "ambiguous") if a distinct candidate (another
        orientation or knee, more than 3 mm RMS away over the model's vertices) fits its frame with
        support at least this fraction of the best one's (both passing the loss tests).
    reacquire_after_lost : int
        ``"auto"``: this many lost frames in a row (after the default mode's own recovery) and the next
        frame is searched globally again (shape, knee and polarity kept).
    auto_backoff_after : int
        ``"auto"``: after this many searches in a row found no trusted pose, the next searches wait
        1, 3, 7, ... frames (doubling, at most :data:`AUTO_MAX_WAIT_FRAMES`); the frames between are LOST
        without a search (a search takes seconds: views that cannot determine the pose, L0-L10, were
        searched for 7.6 s a frame). 0: search every frame.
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
    min_support: float = 0.5
    support_px: float = 4.0
    min_region_agreement: float = 0.6
    frame0_retry_support: float = 0.6
    min_determinacy_mm: float = 0.25
    min_shape_probability: float = 0.001
    ok_max_error_mm: float = 3.0
    ok_max_error_deg: float = 3.0
    image_polarity: str = "auto"
    field_of_view: str = "auto"
    side: str = "auto"
    silhouette: str = "all"
    max_landmark_rms_mm: float = 10.0
    max_landmark_residual_mm: float = 20.0
    max_ray_gap_px: float = 15.0
    edge_sigma_px: float = 2.0
    edge_low_threshold: float | None = 0.02
    edge_high_threshold: float | None = 0.05
    band_px: float = 25.0
    recovery_band_px: float = 100.0
    fine_band_px: float = 8.0
    walk_band_px: float = 16.0
    recovery_fits: int = 4
    converged_step: float = 0.5
    confirm_step: float = 8.0
    edge_polarity_min_cosine: float | None = 0.5
    initialisation: str = "auto"
    auto_orientations: int = 1000
    auto_max_ambiguity: float = 0.9
    reacquire_after_lost: int = 2
    auto_backoff_after: int = 3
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
        if not 0.0 <= self.min_shape_probability < 1.0:
            raise ValueError(f"min_shape_probability: expected a number in [0, 1), got {self.min_shape_probability!r}")
        if not self.min_determinacy_mm >= 0.0:
            raise ValueError(f"min_determinacy_mm: expected a number >= 0, got {self.min_determinacy_mm!r}")
        positive("ok_max_error_mm", self.ok_max_error_mm)
        positive("ok_max_error_deg", self.ok_max_error_deg)
        if not self.recovery_range_factor >= 1.0:
            raise ValueError(f"recovery_range_factor: expected a number >= 1, got {self.recovery_range_factor!r}")
        positive("support_px", self.support_px)
        positive_int("min_contour_pixels", self.min_contour_pixels)
        if not 0.0 <= self.min_support <= 1.0:
            raise ValueError(f"min_support: expected a number in [0, 1], got {self.min_support!r}")
        if not 0.0 <= self.min_inside_fraction <= 1.0:
            raise ValueError(f"min_inside_fraction: expected a number in [0, 1], got {self.min_inside_fraction!r}")
        if not 0.0 <= self.frame0_retry_support <= 1.0:
            raise ValueError(f"frame0_retry_support: expected a number in [0, 1], got {self.frame0_retry_support!r}")
        if not 0.0 <= self.min_region_agreement <= 1.0:
            raise ValueError(f"min_region_agreement: expected a number in [0, 1], got {self.min_region_agreement!r}")
        for name, allowed in (("image_polarity", POLARITIES), ("field_of_view", FIELD_OF_VIEW_RULES),
                              ("side", SIDE_RULES), ("silhouette", SILHOUETTE_RULES),
                              ("initialisation", INITIALISATION_RULES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        for name in ("max_landmark_rms_mm", "max_landmark_residual_mm", "max_ray_gap_px"):
            positive(name, getattr(self, name))
        positive_int("auto_orientations", self.auto_orientations)
        positive_int("reacquire_after_lost", self.reacquire_after_lost)
        if not 0.0 < self.auto_max_ambiguity <= 1.0:
            raise ValueError(f"auto_max_ambiguity: expected a number in (0, 1], got {self.auto_max_ambiguity!r}")
        positive("edge_sigma_px", self.edge_sigma_px)
        positive("band_px", self.band_px)
        positive("recovery_band_px", self.recovery_band_px)
        positive("fine_band_px", self.fine_band_px)
        positive("walk_band_px", self.walk_band_px)
        for name in ("recovery_fits", "auto_backoff_after"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
        positive("converged_step", self.converged_step)
        positive("confirm_step", self.confirm_step)
        if self.edge_polarity_min_cosine is not None and not -1.0 < self.edge_polarity_min_cosine < 1.0:
            raise ValueError(f"edge_polarity_min_cosine: expected None or a number in (-1, 1), "
                             f"got {self.edge_polarity_min_cosine!r}")

    @property
    def searches_images(self) -> bool:
        """Whether a tracker without a pose finds the femur in the images: ``initialisation="auto"`` in default mode.

        Paper mode (the published pipeline) never searches: its tracks start from landmarks or a pose,
        as the paper's; its frames without one wait for them.
        """
        return self.initialisation == "auto" and self.mode == "default"

    @property
    def silhouette_points(self) -> str:
        """Silhouette points of the mode: ``"contour_vertices"`` (paper) or ``"contour_edges"`` (samples)."""
        return "contour_vertices" if self.mode == "paper" else "contour_edges"
