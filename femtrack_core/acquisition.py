"""Automatic initialisation: the femur found in a frame without clicks or a pose (``initialisation="auto"``).

Steps of :meth:`AutomaticInitialisation._acquire`:

1. **Candidates** from the images alone
   (:func:`~femtrack_core.global_search.search_poses`), for every knee the
   tracker may be looking at (one knee once a track has started).
2. **Screening**: each candidate refined locally on the edges around it and
   judged by the loss tests of a frame 0.
3. **Choice**: the best-supported candidate is fitted as any frame 0 (GA,
   shape fit, refinement, loss tests), then again from its own fit until it
   stops moving (as a recovered frame: a fit from a candidate can stop
   half-way and pass the tests there); it is kept only if it passes them and
   no distinct candidate is supported nearly as well (``auto_max_ambiguity``).
   A fit that fails only because the views do not determine its pose (views a
   few degrees apart) is kept too, still ``LOST``: the track goes on from it,
   as from clicks, instead of searching every frame.

A shape model's fit that was refused as implausible
(:func:`~femtrack_core.loss_detection.check_shape`) is not tried again on
the next frames: a femur at the edge of the model's span fits it
implausibly on one frame and just plausibly on the next, and the poses then
carry the model's bias (measured: a femur deformed out of the span, refused
on frames 0 and 1, accepted on frame 2, drifted to 3.6 deg off). Nor after
clicks whose frame 0 fitted an implausible shape or disagreed with the clicked epicondyles
(``FemurTracker.track_images``): the silhouettes then fit a turned femur with a shape that makes up for it,
and a search without the clicks would find the same fit with nothing to tell it from the femur.
Only landmarks, an initial pose or a reset start again.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np

from femtrack_core.anatomy import model_shaft_axis
from femtrack_core.cost import ContourObservation
from femtrack_core.frame_fit import support_rank
from femtrack_core.frame_result import FrameResult, WorkCounter
from femtrack_core.global_search import search_poses
from femtrack_core.loss_detection import NOT_DETERMINED, PoseCheck, ViewEvidence, check_shape
from femtrack_core.transform import SimilarityTransform

#: Two candidates closer than this (RMS over the model's vertices, mm) are the same pose.
AUTO_DISTINCT_RMS_MM = 3.0
#: The check of a candidate without edges to fit.
NO_SUPPORT = PoseCheck("no edges near the candidate's outline", (0.0, 0.0), (float("nan"), float("nan")))

__all__ = ["AUTO_DISTINCT_RMS_MM", "NO_SUPPORT", "AutomaticInitialisation"]


class AutomaticInitialisation:
    """The automatic initialisation of :class:`~femtrack_core.tracker.FemurTracker` (mixed into it).

    It uses the tracker's knees' models (``_candidates``, ``_use_model``),
    image reading (``_imaging``, ``_decide_polarities``), frame steps
    (``_edges``, ``_refine``, ``_assess``, ``_track_frame``) and state (pose,
    frame index, shape, random state), and restores the state after each
    candidate so that only the chosen fit is kept.
    """

    def _acquire(self, views, images, masks) -> FrameResult:
        """``initialisation="auto"``: find the femur in this frame (see ``FemurTracker.track_images``).

        Each candidate of the global search is screened by a local refinement on the edges around it
        (with the polarity its outline reads, as frame 0 decides it) and the loss tests of a frame 0;
        the best screened pose is then fitted as every frame 0 (GA, shape fit, refinement, tests).
        """
        config = self._config
        started = time.perf_counter()
        if self._distrusted_fit:
            return FrameResult.unfitted(0, SimilarityTransform.identity(), self._weights, (
                f"automatic initialisation: not tried again: an earlier fit of this femur was not trusted "
                f"({self._distrusted_fit}); a femur the model fits only at times is not trusted (landmarks, an "
                f"initial pose or a reset start again)"), elapsed=time.perf_counter() - started)
        fields = [self._imaging.field_of_view(index, image, mask)
                  for index, (image, mask) in enumerate(zip(images, masks))]
        polarities = [self._imaging.polarity(index) for index in range(2)]
        # A track already started keeps its knee and shape; the first one tries every knee.
        sides = [self._side] if self._started else list(self._candidates)
        # With its shaft axis (stored in an SSM built from whole femurs, measured on a known shape with a shaft) the
        # search turns the model about the images' shaft.
        models = {side: (self._candidates[side].instance(self._weights), self._topology_of(side),
                         model_shaft_axis(self._candidates[side], self._weights)) for side in sides}
        # The SSM's mean size to start with, adjusted by the search (a known shape keeps 1, a re-acquisition its scale).
        search = search_poses(models, views, images, [f.mask for f in fields], polarities,
                              scale=self._scale if self._started else 1.0,
                              fit_scale=not (self._shape_known or self._started),
                              n_orientations=config.auto_orientations)
        before = self._snapshot()
        screened = []
        for candidate in search.candidates:
            self._restore(before)
            self._use_model(candidate.side)
            pose = SimilarityTransform(candidate.rotation, candidate.translation, candidate.scale)
            screened.append((candidate.side, *self._screen(views, images, masks, pose)))
        screened.sort(key=lambda item: support_rank(item[2]), reverse=True)
        about = f" about {search.shafts} shaft direction{'s' * (search.shafts != 1)}" if search.shafts else ""
        note = (f"global search: {search.orientations} orientations{about}, {len(screened)} candidates screened in "
                f"{time.perf_counter() - started:.1f} s")
        self._restore(before)
        if not screened:
            return FrameResult.unfitted(0, SimilarityTransform.identity(), self._weights,
                                        f"automatic initialisation: no candidate pose seen in both views ({note})",
                                        elapsed=time.perf_counter() - started)
        side, pose, check = screened[0]
        if not min(check.support) >= config.min_support:
            # Not even the best candidate is near the bone: lost now (a frame-0 fit would take long in clutter).
            return FrameResult.unfitted(0, pose, self._weights, f"automatic initialisation: no candidate pose is "
                                        f"supported by the images (best: {check.reason}; {note})",
                                        elapsed=time.perf_counter() - started, support=check.support,
                                        region_agreement=check.region_agreement)
        rival = next((item for item in screened[1:] if not item[2].lost
                      and self._pose_distance(side, pose, item[0], item[1]) > AUTO_DISTINCT_RMS_MM), None)
        ambiguous = (not check.lost and rival is not None
                     and min(rival[2].support) >= config.auto_max_ambiguity * min(check.support))
        self._use_model(side)
        self._pose, self._frame_index = pose, 0
        shape_open = not self._shape_fixed
        result = self._track_frame(views, images, masks, searched=True)
        implausible = check_shape(self._weights, self._model.variances, config) if shape_open else ""
        elapsed = time.perf_counter() - started
        work = {"elapsed": elapsed, "timings": {**result.timings,
                                                "optimiser": result.timings["optimiser"] + elapsed - result.elapsed}}
        note = f"{note}, {elapsed:.1f} s in all" + ("" if side is None else f"; {side} knee")
        reason = ""
        # A pose lost only because the views do not determine it is found as clicks would start it: the
        # track goes on from it (every frame is judged again) instead of searching every frame.
        if result.lost and not result.lost_reason.startswith(NOT_DETERMINED):
            reason = f"automatic initialisation: {result.lost_reason} ({note})"
        elif ambiguous:
            reason = (f"automatic initialisation is ambiguous: another pose fits nearly as well ({side} knee "
                      f"support {min(check.support):.2f}, {rival[0]} knee support {min(rival[2].support):.2f} at "
                      f"{self._pose_distance(side, pose, rival[0], rival[1]):.0f} mm RMS; auto_max_ambiguity "
                      f"{config.auto_max_ambiguity:g}); give landmarks, an initial pose or the side")
        if reason:
            self._restore(before)
            self._distrusted_fit = implausible
            return dataclasses.replace(result, lost_reason=reason, **work)
        self._started = True
        return dataclasses.replace(result, initialisation=note, **work)

    def _screen(self, views, images, masks, pose: SimilarityTransform):
        """A candidate's pose refined locally on the edges around it, and its frame-0 loss tests: ``(pose, check)``.

        Changes the tracker's polarity decisions (the caller restores them).
        """
        self._decide_polarities(views, images, masks, pose)
        prepared = tuple(self._imaging.prepare(index, image, mask)
                         for index, (image, mask) in enumerate(zip(images, masks)))
        edges = self._edges(views, images, prepared, pose=pose)
        if any(len(contour) < self._config.min_contour_pixels for contour, _ in edges):
            return pose, NO_SUPPORT
        observations = [ContourObservation(view, contour) for view, (contour, _) in zip(views, edges)]
        self._frame_index = 0
        refinement = self._refine(observations, pose, WorkCounter(), fit_scale=not self._shape_known)
        evidence = tuple(ViewEvidence(image, p.field_of_view.mask, p.window.polarity, directions)
                         for image, p, (_, directions) in zip(images, prepared, edges))
        return refinement.pose, self._assess(views, observations, refinement.pose, refinement, evidence)[3]

    def _pose_distance(self, first_side, first: SimilarityTransform, second_side, second: SimilarityTransform) -> float:
        """RMS distance (mm) of the model's vertices at two poses (the knees' models share their vertex order)."""
        posed = [pose.apply(self._candidates[side].instance(self._weights))
                 for side, pose in ((first_side, first), (second_side, second))]
        return float(np.sqrt(np.mean(np.sum((posed[0] - posed[1]) ** 2, axis=1))))

    def _snapshot(self) -> dict:
        """What a fit changes: pose, frame index, shape, trust of the start, model, random state, polarity decisions."""
        return {"pose": self._pose,
                "frame_index": self._frame_index, "weights": self._weights.copy(), "vertices": self._vertices,
                "shape_fixed": self._shape_fixed, "shape_trust": self._shape_trust,
                "start_untrusted": self._start_untrusted, "side": self._side,
                "model": self._model,
                "topology": self._topology, "rng": copy.deepcopy(self._rng.bit_generator.state),
                "imaging": copy.deepcopy(self._imaging)}

    def _restore(self, state: dict) -> None:
        self._pose, self._frame_index = state["pose"], state["frame_index"]
        self._weights, self._vertices, self._shape_fixed = state["weights"].copy(), state["vertices"], \
            state["shape_fixed"]
        self._shape_trust, self._start_untrusted = state["shape_trust"], state["start_untrusted"]
        self._side, self._model, self._topology = state["side"], state["model"], state["topology"]
        self._rng.bit_generator.state = copy.deepcopy(state["rng"])
        self._imaging = copy.deepcopy(state["imaging"])
