"""The outcome of one tracked frame, and the count of the work spent on it."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from femtrack_core.loss_detection import NOT_MEASURED, Determinacy
from femtrack_core.transform import SimilarityTransform

__all__ = ["FrameResult", "WorkCounter"]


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
        Why the pose cannot be trusted (``""`` if it can):
        :func:`~femtrack_core.loss_detection.check_pose`. See :attr:`lost`.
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
        shape fit) and, from :meth:`~femtrack_core.tracker.FemurTracker.track_images`, ``"contours"``.
    support, region_agreement : (2,) float
        The loss tests' measures per view
        (:class:`~femtrack_core.loss_detection.PoseCheck`; NaN where not measured).
    image_notes : tuple of str
        Per view, how its image was read (from :meth:`~femtrack_core.tracker.FemurTracker.track_images`):
        polarity, field of view and intensity window.
    initialisation : str
        ``initialisation="auto"``: how this frame's pose was found when the tracker found the femur
        itself (:meth:`~femtrack_core.tracker.FemurTracker.track_images`; ``""`` on every other frame), e.g.
        ``"global search: 2000 orientations, 3 candidates fitted, 6.1 s; left knee"``.
    determinacy : Determinacy
        How well the two views determine the pose
        (:func:`~femtrack_core.loss_detection.pose_determinacy`; paper mode: at the fit that judges the GA's pose).
    passed_image_tests : bool
        Lost by a test of the track, not of this frame's images: the views do
        not determine the pose (:func:`~femtrack_core.loss_detection.check_determinacy`),
        the shape was fitted at a frame 0 that was lost, or (paper mode) the
        default mode's fit from the GA's pose moved it away. The pose passed
        the image tests, and the next frame starts from it.
    clicked_turn_deg : float, deg
        Frame 0 of clicks: how far the clicked epicondyles turn the fit's
        anatomical frame about its long axis
        (:func:`~femtrack_core.anatomy.clicked_turn_about_long_axis`); NaN on
        other frames, without both epicondyles or without the model's anatomy.
    clicked_origin_mm : (3,) float, mm
        Frame 0 of clicks: the clicked epicondyles' midpoint less the fit's
        anatomical origin, along its anatomical axes
        (:func:`~femtrack_core.anatomy.clicked_origin_offset`); NaN as
        ``clicked_turn_deg``.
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
    support: tuple = (float("nan"), float("nan"))
    region_agreement: tuple = (float("nan"), float("nan"))
    image_notes: tuple = ()
    initialisation: str = ""
    determinacy: Determinacy = NOT_MEASURED
    passed_image_tests: bool = False
    clicked_turn_deg: float = float("nan")
    clicked_origin_mm: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))

    @classmethod
    def unfitted(cls, frame_index: int, pose, shape_weights, reason: str, *, elapsed: float = 0.0, contours=(),
                 support=(float("nan"), float("nan")), region_agreement=(float("nan"), float("nan"))) -> "FrameResult":
        """A lost frame without a fit (nothing to match): infinite costs, no work but ``elapsed``."""
        return cls(frame_index, pose, np.array(shape_weights, dtype=float), np.inf, np.inf, np.inf, reason, 0, 0,
                   tuple(contours), (), np.zeros((6, 6)), elapsed,
                   {"contours": 0.0, "matching": 0.0, "optimiser": elapsed},
                   tuple(support), tuple(region_agreement))

    def with_work_of(self, *earlier: "FrameResult") -> "FrameResult":
        """This attempt at a frame, with the work of the ``earlier`` ones added (generations, evaluations, times)."""
        attempts = (*earlier, self)
        return replace(self, generations=sum(a.generations for a in attempts),
                       evaluations=sum(a.evaluations for a in attempts), elapsed=sum(a.elapsed for a in attempts),
                       timings={stage: sum(a.timings.get(stage, 0.0) for a in attempts) for stage in self.timings})

    def with_contour_time(self, seconds: float) -> "FrameResult":
        """This result with ``seconds`` more of edge extraction in its ``"contours"`` stage."""
        return replace(self, timings={**self.timings, "contours": self.timings.get("contours", 0.0) + seconds})

    def with_work_counted_in(self, later: "FrameResult") -> "FrameResult":
        """This attempt at a frame, with the work of ``later``, an attempt whose count already includes this one's."""
        return replace(self, generations=later.generations, evaluations=later.evaluations, elapsed=later.elapsed,
                       timings=dict(later.timings))

    @property
    def lost(self) -> bool:
        """True if the pose cannot be trusted (see :attr:`lost_reason`)."""
        return bool(self.lost_reason)


@dataclass
class WorkCounter:
    """Work spent on a frame, summed over its optimiser runs (:attr:`FrameResult.generations` and siblings).

    Attributes
    ----------
    generations : int
        GA generations plus local-optimiser rounds.
    evaluations : int
        Cost (or residual vector) evaluations.
    matching_s : float, s
        Time in the silhouettes' matching to the contours.
    """

    generations: int = 0
    evaluations: int = 0
    matching_s: float = 0.0
