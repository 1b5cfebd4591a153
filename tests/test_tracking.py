"""Known answers for the cost, the GA and the tracker on silhouette-only scenes.

The scenes are the default SSM's mesh rendered at a known pose in the paper's
L0--F rig (:func:`femtrack_core.validation.simulate.simulate_sequence`), so the exact
answer is known and the contour has no edge-detection error.
"""

import dataclasses
import re

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.anatomy import LANDMARK_NAMES, clicked_turn_about_long_axis, model_anatomical_frame
from femtrack_core.contours import render_mask
from femtrack_core.cost import ContourObservation, match_view, silhouette_cost
from femtrack_core.ga import GAConfig, minimise_ga
from femtrack_core.silhouette import MeshTopology
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.validation.simulate import rig_view, simulate_sequence
from femtrack_core.ssm import default_model
from femtrack_core.pose_search import posed_population
from femtrack_core.tracker import FemurTracker, TrackerConfig

from _sequences import small_sequence, uint8_images


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=3, seed=7)


def test_cost_is_small_at_truth_and_grows_away_from_it(model, sequence):
    frame = sequence.frames[0]
    topology = MeshTopology.from_faces(model.faces, len(model.mean))
    observations = [ContourObservation(v, c) for v, c in zip(frame.views, frame.contours)]
    truth = frame.true_pose.apply(sequence.true_vertices)
    pixels = sum(len(o.contour) for o in observations)
    at_truth = silhouette_cost(truth, topology, observations, silhouette="contour_edges") / pixels
    assert at_truth < 0.15  # mm per contour pixel: rasterisation only
    deltas = np.array([[0, 0, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 3, 0, 0]], float)
    posed, _ = posed_population(sequence.true_vertices, frame.true_pose, deltas)
    costs = silhouette_cost(posed, topology, observations)
    assert costs[0] < costs[1] and costs[0] < costs[2]
    # The batched cost equals the one-at-a-time cost.
    assert costs[1] == pytest.approx(silhouette_cost(posed[1], topology, observations))


def test_match_view_pairs_every_contour_pixel(model, sequence):
    frame = sequence.frames[0]
    topology = MeshTopology.from_faces(model.faces, len(model.mean))
    observation = ContourObservation(frame.views[0], frame.contours[0])
    match = match_view(frame.true_pose.apply(sequence.true_vertices), topology, observation,
                       silhouette="contour_edges")
    assert match.nearest.shape == (len(frame.contours[0]),)
    np.testing.assert_allclose(match.vertex_weights.sum(axis=1), 1.0)
    np.testing.assert_allclose(match.matched_points(frame.true_pose.apply(sequence.true_vertices)),
                               match.silhouette_points[match.nearest], atol=1e-9)
    with pytest.raises(ValueError, match="silhouette: expected one of"):
        match_view(sequence.true_vertices, topology, observation, silhouette="nope")


def test_ga_minimises_a_quadratic_and_is_deterministic():
    target = np.array([3.0, -2.0, 1.0, 0.5])

    evaluated = []

    def objective(population):
        evaluated.extend(row.tobytes() for row in population)
        return np.sum((population - target) ** 2, axis=1)

    results = [minimise_ga(objective, np.zeros(4), np.full(4, 5.0), np.random.default_rng(11))
               for _ in range(2)]
    assert results[0].best_cost < 0.05
    np.testing.assert_array_equal(results[0].best, results[1].best)
    # Every child is costed (40, then 38 a generation), each distinct one by the objective once.
    assert results[0].evaluations + results[0].repeats == 40 + 100 * 38
    assert results[0].repeats > 0
    assert len(evaluated) == 2 * results[0].evaluations and len(set(evaluated)) == results[0].evaluations
    assert np.all(np.diff(results[0].history) <= 0)  # elitism: the best never gets worse


def test_ga_bad_input_raises():
    with pytest.raises(ValueError, match="elite_count: expected 0 <= elite_count < population_size=4"):
        GAConfig(population_size=4, elite_count=4)
    with pytest.raises(ValueError, match="half_range: expected values > 0"):
        minimise_ga(lambda p: p.sum(1), np.zeros(2), np.zeros(2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="objective: returned NaN"):
        minimise_ga(lambda p: np.full(len(p), np.nan), np.zeros(2), np.ones(2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng: expected numpy.random.Generator"):
        minimise_ga(lambda p: p.sum(1), np.zeros(2), np.ones(2), 42)


def known_shape_tracker(model, sequence, mode, start_delta):
    tracker = FemurTracker(model, TrackerConfig(mode=mode, seed=3), shape_weights=sequence.true_weights)
    # Start from a known offset of the true pose instead of the landmark pose.
    tracker.initialise_from_pose(sequence.frames[0].true_pose.perturbed(start_delta))
    return tracker


def test_paper_ga_recovers_known_pose(model, sequence):
    """Paper mode: the published GA from a pose off by ~5 deg and ~5 mm."""
    start = np.array([4.0, -3.0, 3.0, 3.0, -4.0, 2.0, 0.03])
    tracker = known_shape_tracker(model, sequence, "paper", start)
    result = tracker.track(sequence.frames[0].views, sequence.frames[0].contours)
    rotation, translation = np.split(pose_error(result.pose, sequence.frames[0].true_pose), 2)
    # Stated tolerance: the GA ends within 2.5 deg, 1.5 mm and 3 % scale of the truth.
    assert np.abs(rotation).max() < 2.5
    assert np.abs(translation).max() < 1.5
    assert abs(result.pose.scale - 1.0) < 0.03
    # Every distinct individual of the 40 + 100 x 38 costed once (repeats reuse their cost).
    assert result.generations == 100 and 0.5 * (40 + 100 * 38) < result.evaluations <= 40 + 100 * 38


@pytest.mark.parametrize("offset, settled", [([0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0], True),
                                             ([2.0, -2.0, 1.5, 1.0, -1.0, 1.0, 0.0], False)])
def test_paper_mode_trusts_a_ga_pose_only_where_the_default_fit_from_it_stays(model, sequence, offset, settled):
    """Paper mode's GA pose is judged by the default mode's fit from it; the published pose stays the GA's."""
    frame = sequence.frames[0]
    # A GA that cannot move (2 individuals, 1 generation, a spread of 0.01): its pose is the start.
    config = TrackerConfig(mode="paper", seed=3, ga=GAConfig(population_size=2, generations=1, elite_count=1),
                           ga_half_range=(0.01,) * 6 + (1e-4,))
    # From the contours (the judging fit uses them) and from the images (it uses their edges of the
    # model's polarity, as the default mode does).
    for evidence in ("contours", "images"):
        tracker = FemurTracker(model, config, shape_weights=sequence.true_weights)
        tracker.initialise_from_pose(frame.true_pose.perturbed(np.array(offset)))
        result = (tracker.track(frame.views, frame.contours) if evidence == "contours"
                  else tracker.track_images(frame.views, uint8_images(frame)))
        np.testing.assert_allclose(pose_error(result.pose, frame.true_pose), offset[:6], atol=0.02)
        assert np.isfinite(result.determinacy.rise_mm), evidence  # measured by the judging fit
        if settled:
            assert not result.lost, (evidence, result.lost_reason)
        else:
            # Every axis within 3 deg / 3 mm, but 3.2 deg in all: beyond ok_max_error_deg less the 1 deg margin.
            assert result.lost and result.passed_image_tests, (evidence, result.lost_reason)
            assert re.search(r"the GA's pose is not settled: the default mode's fit from it turned it 3\.\d deg",
                             result.lost_reason), (evidence, result.lost_reason)


def test_default_mode_tracks_known_shape_accurately(model, sequence):
    # A known shape keeps scale 1 in default mode: the start is off in pose only.
    tracker = known_shape_tracker(model, sequence, "default", np.array([4.0, -3.0, 3.0, 3.0, -4.0, 2.0, 0.0]))
    for frame in sequence.frames:
        result = tracker.track(frame.views, frame.contours)
        rotation, translation = np.split(pose_error(result.pose, frame.true_pose), 2)
        assert np.abs(rotation).max() < 0.2 and np.abs(translation).max() < 0.2
        assert not result.lost


def test_tracker_requires_initialisation_and_checks_input(model, sequence):
    tracker = FemurTracker(model)
    frame = sequence.frames[0]
    with pytest.raises(RuntimeError, match="not initialised"):
        tracker.track(frame.views, frame.contours)
    with pytest.raises(ValueError, match=r"landmarks_a: expected shape \(7, 2\)"):
        tracker.initialise(frame.views, sequence.landmarks_a[:5], sequence.landmarks_b)
    with pytest.raises(ValueError, match="views: expected two XRayView"):
        tracker.initialise(frame.views[:1], sequence.landmarks_a, sequence.landmarks_b)
    with pytest.raises(ValueError, match="mode: expected one of"):
        TrackerConfig(mode="fast")
    with pytest.raises(ValueError, match="pose: expected SimilarityTransform"):
        tracker.initialise_from_pose(np.eye(4))


def test_landmark_initialisation_is_close(model, sequence):
    tracker = FemurTracker(model, shape_weights=sequence.true_weights)
    initial = tracker.initialise(sequence.frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    rotation, translation = np.split(pose_error(initial.pose, sequence.frames[0].true_pose), 2)
    # 2 px click noise: a few degrees and millimetres, inside the GA's +-10 deg / +-10 mm.
    assert np.abs(rotation).max() < 5.0 and np.abs(translation).max() < 5.0
    assert initial.ray_gaps.shape == (7,) and np.all(initial.residuals < 5.0)


def test_default_mode_recovers_from_a_jump_beyond_the_band(model, sequence):
    """A 40 mm jump puts the bone outside the edge band: the frame is re-searched and recovered."""
    tracker = known_shape_tracker(model, sequence, "default", np.zeros(7))
    tracker.track_images(sequence.frames[0].views, sequence.frames[0].images)
    frame = sequence.frames[1]
    jumped = frame.true_pose.perturbed(np.array([0, 0, 0, 0, 0, 40.0, 0]))
    images = tuple(render_mask(jumped.apply(sequence.true_vertices), model.faces, view) for view in frame.views)
    result = tracker.track_images(frame.views, images)
    rotation, translation = np.split(pose_error(result.pose, jumped), 2)
    assert not result.lost, result.lost_reason
    # Canny edges of a 512^2 image with 0.6 mm pixels: within 0.5 deg and 0.5 mm.
    assert np.abs(rotation).max() < 0.5 and np.abs(translation).max() < 0.5


def test_a_step_beyond_confirm_step_must_agree_with_the_walk_from_the_last_pose(model, sequence):
    """A frame that moved more than confirm_step is fitted again from the last pose; two different ends: LOST."""
    frame = sequence.frames[1]
    stepped = frame.true_pose.perturbed(np.array([0, 0, 0, 10.0, 0, 0, 0]))  # 10 mm > confirm_step 8
    images = tuple(render_mask(stepped.apply(sequence.true_vertices), model.faces, view) for view in frame.views)

    def tracked(tracker):
        tracker.track_images(sequence.frames[0].views, sequence.frames[0].images)
        return tracker.track_images(frame.views, images)

    # The walk from the last pose follows a 10 mm step to the same pose: the search band's fit stands.
    result = tracked(known_shape_tracker(model, sequence, "default", np.zeros(7)))
    assert not result.lost, result.lost_reason
    assert np.abs(pose_error(result.pose, stepped)).max() < 0.5
    # A walk that ends elsewhere (two local minima that both pass the image tests): neither is trusted.
    tracker = known_shape_tracker(model, sequence, "default", np.zeros(7))
    walk = tracker._fit_to_fixed_point

    def walk_elsewhere(*args, **kwargs):
        walked, converged = walk(*args, **kwargs)
        return dataclasses.replace(walked, pose=walked.pose.perturbed(np.array([3.0, 0, 0, 0, 0, 0, 0]))), converged

    tracker._fit_to_fixed_point = walk_elsewhere
    result = tracked(tracker)
    assert result.lost and result.lost_reason.startswith("two fits of this frame disagree: the search band's turned "
                                                         "the pose"), result.lost_reason
    assert "ends 3.0 deg" in result.lost_reason
    # A walk that the image tests refuse confirms nothing: the search band's fit alone is not trusted.
    tracker = known_shape_tracker(model, sequence, "default", np.zeros(7))
    walk = tracker._fit_to_fixed_point

    def walk_lost(*args, **kwargs):
        walked, converged = walk(*args, **kwargs)
        return dataclasses.replace(walked, lost_reason="view a: only 30 % of the model's outline ..."), converged

    tracker._fit_to_fixed_point = walk_lost
    result = tracked(tracker)
    assert result.lost and not result.passed_image_tests
    assert result.lost_reason.startswith("a step not confirmed: the search band's fit turned the pose"), \
        result.lost_reason
    assert "the walk from the last pose is lost (view a: only 30 %" in result.lost_reason
    # Steps up to confirm_step are not fitted twice.
    tracker = FemurTracker(model, TrackerConfig(seed=3, confirm_step=20.0), shape_weights=sequence.true_weights)
    tracker.initialise_from_pose(sequence.frames[0].true_pose)
    tracker._fit_to_fixed_point = walk_elsewhere
    assert not tracked(tracker).lost
    with pytest.raises(ValueError, match="confirm_step"):
        TrackerConfig(confirm_step=0.0)


def test_a_frame_without_the_bone_is_lost_and_the_last_good_pose_kept(model, sequence):
    tracker = known_shape_tracker(model, sequence, "default", np.zeros(7))
    tracker.track_images(sequence.frames[0].views, sequence.frames[0].images)
    good = tracker.pose
    frame = sequence.frames[1]
    empty = tuple(np.zeros_like(image) for image in frame.images)
    result = tracker.track_images(frame.views, empty)
    assert result.lost and "contour pixels" in result.lost_reason
    assert tracker.pose is good  # the next frame starts from the last good pose, not a drifted one
    result = tracker.track_images(frame.views, frame.images)
    assert not result.lost
    assert np.abs(pose_error(result.pose, frame.true_pose)).max() < 0.5


def test_a_bone_leaving_the_field_of_view_is_reported(model):
    # The rig looks 60 mm above the knee: about a fifth of the distal femur is in the images.
    views = tuple(rig_view(angle, image_size=(256, 256), pixel_spacing_mm=0.6, centre=(0.0, 0.0, 60.0))
                  for angle in (0.0, 90.0))
    scene = simulate_sequence(model, n_frames=1, views=views, seed=2)
    frame = scene.frames[0]
    tracker = FemurTracker(model, TrackerConfig(seed=3), shape_weights=scene.true_weights)
    tracker.initialise_from_pose(frame.true_pose)
    result = tracker.track(frame.views, frame.contours)
    assert result.lost and "leaves the image" in result.lost_reason


def test_default_mode_publishes_a_consistent_covariance(model, sequence):
    tracker = known_shape_tracker(model, sequence, "default", np.zeros(7))
    frame = sequence.frames[0]
    result = tracker.track(frame.views, frame.contours)
    covariance = result.covariance
    np.testing.assert_allclose(covariance, covariance.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    sd = np.sqrt(np.diag(covariance))
    # Silhouette-only contours: tiny but non-zero spread (mm, rad).
    assert np.all(sd[:3] < 0.2) and np.all(np.degrees(sd[3:]) < 0.2)
    paper = known_shape_tracker(model, sequence, "paper", np.zeros(7)).track(frame.views, frame.contours)
    assert not np.any(paper.covariance)  # not estimated by the GA


def test_pose_determinacy_is_the_least_outline_change_of_a_pose_off_by_the_tolerance():
    from femtrack_core.loss_detection import pose_determinacy
    # 1 mm of translation moves the distances by 1 mm RMS, 1 rad of rotation by 100 mm; x is coupled to
    # the rotation about y (a move along x is mostly undone by re-fitting that turn).
    information = np.diag([1.0, 1.0, 1.0, 1e4, 1e4, 1e4])
    information[0, 4] = information[4, 0] = 99.0
    weakest = pose_determinacy(information, 3.0, 3.0)
    assert weakest.kind == "translation"
    assert weakest.rise_mm == pytest.approx(3.0 * np.sqrt(1.0 - 99.0 ** 2 / 1e4))
    np.testing.assert_allclose(np.abs(weakest.axis), [1.0, 0.0, 0.0], atol=1e-12)
    turn = pose_determinacy(information, 30.0, 3.0)  # a 30 mm move is far from ambiguous: the turn is weakest
    assert turn.kind == "rotation" and turn.rise_mm == pytest.approx(np.radians(3.0) * np.sqrt(1e4 - 99.0 ** 2))
    assert np.isnan(pose_determinacy(np.zeros((6, 6)), 3.0, 3.0).rise_mm)  # not measured
    with pytest.raises(ValueError, match=r"information: expected a \(6, 6\) array"):
        pose_determinacy(np.eye(3), 3.0, 3.0)


def test_views_a_few_degrees_apart_do_not_determine_the_pose(model):
    """Two views 10 deg apart barely see a move along their beams: lost, and the track goes on from the pose."""
    config = TrackerConfig(seed=3, min_determinacy_mm=0.35)
    rises = {}
    for angles in ((0.0, 90.0), (0.0, 10.0)):
        views = tuple(rig_view(angle, image_size=(256, 256), pixel_spacing_mm=0.6) for angle in angles)
        scene = simulate_sequence(model, n_frames=1, views=views, seed=2)
        frame = scene.frames[0]
        tracker = FemurTracker(model, config, shape_weights=scene.true_weights)
        tracker.initialise_from_pose(frame.true_pose)
        result = tracker.track(frame.views, frame.contours)
        rises[angles[1]] = result.determinacy.rise_mm
        assert np.abs(pose_error(result.pose, frame.true_pose)).max() < 0.5  # the fit is good either way
        assert tracker.pose is result.pose
    assert rises[10.0] < 0.35 < rises[90.0], rises
    assert result.lost and result.passed_image_tests
    assert result.lost_reason.startswith("pose not determined by the views (their beams 10 deg apart): moving it "
                                         "3 mm along a line at"), result.lost_reason


def test_a_shape_fitted_at_a_lost_frame_0_is_not_trusted_later(model, sequence):
    """A start far off is fitted with a shape that absorbs the error: later frames that fit well are still LOST."""
    first, second = sequence.frames[:2]
    tracker = FemurTracker(model, TrackerConfig(seed=3, lost_residual_mm=1e-3))  # frame 0 made to fail its test
    tracker.initialise_from_pose(first.true_pose)
    assert "lost_residual_mm" in tracker.track(first.views, first.contours).lost_reason
    tracker.reconfigure(TrackerConfig(seed=3))
    result = tracker.track(second.views, second.contours)
    assert result.lost and result.passed_image_tests, result.lost_reason
    assert result.lost_reason.startswith("the shape fitted at frame 0 is not trusted: that frame was lost (median")
    assert tracker.pose is result.pose  # the track goes on from it


def test_after_a_lost_frame_the_pose_is_fitted_until_it_stops_moving(model, sequence):
    """A pose recovered after a lost frame must be a fixed point of the fit; one still moving is LOST."""
    first, second = sequence.frames[:2]
    empty = tuple(np.zeros_like(image) for image in second.images)

    def after_a_lost_frame(config):
        tracker = FemurTracker(model, config, shape_weights=sequence.true_weights)
        tracker.initialise_from_pose(first.true_pose.perturbed(np.array([3.0, 0, 0, 0, 2.0, 0, 0])))
        assert not tracker.track_images(first.views, first.images).lost
        assert tracker.track_images(second.views, empty).lost
        started = time.perf_counter()
        result = tracker.track_images(second.views, second.images)
        # Every stage once: the edge extractions (each fit's bands) in "contours", the fits in elapsed.
        assert result.timings["contours"] > 0 and result.timings["contours"] + result.elapsed <= (
            time.perf_counter() - started), result.timings
        return tracker, result

    _, result = after_a_lost_frame(TrackerConfig(seed=3))
    assert not result.lost, result.lost_reason
    assert np.abs(pose_error(result.pose, second.true_pose)).max() < 0.5
    # A step no fit can meet: the pose still moves after every fit, so it is not trusted, and the next
    # frame starts from it (it passed the image tests).
    tracker, result = after_a_lost_frame(TrackerConfig(seed=3, recovery_fits=1, converged_step=1e-9))
    assert result.lost and result.passed_image_tests
    assert result.lost_reason.startswith("not converged after a lost frame: 2 fits"), result.lost_reason
    assert tracker.pose is result.pose
    with pytest.raises(ValueError, match="recovery_fits: expected an integer >= 0, got -1"):
        TrackerConfig(recovery_fits=-1)


def test_a_shape_beyond_the_model_s_prior_is_not_trusted():
    """Mahalanobis distance against the chi-squared quantile of M degrees of freedom."""
    from scipy.stats import chi2

    from femtrack_core.loss_detection import check_shape

    variances = np.array([400.0, 100.0, 25.0, 4.0])
    config = TrackerConfig()  # min_shape_probability 0.001
    limit = np.sqrt(chi2.isf(0.001, 4))  # 4.24
    assert check_shape(np.sqrt(variances), variances, config) == ""  # 1 SD in every mode: distance 2
    far = np.sqrt(variances) * 1.1 * limit / 2.0  # distance 1.1 x the limit
    reason = check_shape(far, variances, config)
    assert reason.startswith(f"the fitted shape is implausible for the shape model: Mahalanobis distance "
                             f"{1.1 * limit:.2f} from the mean shape, beyond all but 0.1 % of its shapes "
                             f"({limit:.2f}, 4 modes"), reason
    assert check_shape(far, variances, TrackerConfig(min_shape_probability=0.0)) == ""  # no test
    with pytest.raises(ValueError, match=r"weights: expected shape \(4,\)"):
        check_shape(far[:3], variances, config)
    with pytest.raises(ValueError, match="min_shape_probability: expected a number in"):
        TrackerConfig(min_shape_probability=1.0)


def test_an_implausible_frame_0_shape_loses_frame_0_and_the_frames_fitted_with_it(model, sequence):
    from scipy.stats import chi2

    first, second = sequence.frames[:2]
    # A limit of 1.5 (the shape fitted here is about 2 from the mean): the fitted shape is refused.
    probability = float(chi2.sf(1.5 ** 2, len(model.variances)))
    # With landmarks only (auto would start again without the pose: tests/test_global_search.py).
    tracker = FemurTracker(model, TrackerConfig(seed=3, min_shape_probability=probability, initialisation="landmarks"))
    tracker.initialise_from_pose(first.true_pose)
    result = tracker.track_images(first.views, first.images)
    assert result.lost and "the fitted shape is implausible for the shape model" in result.lost_reason
    result = tracker.track_images(second.views, second.images)
    assert result.lost and result.lost_reason.startswith("the shape fitted at frame 0 is not trusted"), \
        result.lost_reason


def test_a_frame_lost_without_a_fit_reports_every_stage():
    from femtrack_core.frame_result import FrameResult
    from femtrack_core.transform import SimilarityTransform

    result = FrameResult.unfitted(0, SimilarityTransform.identity(), np.zeros(2), "no bone", elapsed=0.5)
    assert result.timings == {"contours": 0.0, "matching": 0.0, "optimiser": 0.5}
    assert result.lost and result.lost_reason == "no bone"


def test_a_frame_0_fitted_beyond_the_ga_spread_from_its_start_is_lost(model, sequence):
    """Clicks or a pose 12 deg or 12 mm off: the fit finds the femur, but the start and the images disagree."""
    first = sequence.frames[0]
    for offset in ([12.0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 12.0, 0, 0]):
        tracker = FemurTracker(model, TrackerConfig(seed=3))
        tracker.initialise_from_pose(first.true_pose.perturbed(np.array(offset)))
        result = tracker.track_images(first.views, first.images)
        assert result.lost and result.passed_image_tests, result.lost_reason
        assert result.lost_reason.startswith("frame 0's fit, with the shape, ended"), result.lost_reason
        assert "beyond the GA's spread around it (ga_half_range 10 deg, 10 mm)" in result.lost_reason
    # Within the spread (5 deg and 3 mm off): trusted.
    tracker = FemurTracker(model, TrackerConfig(seed=3))
    tracker.initialise_from_pose(first.true_pose.perturbed(np.array([5.0, 0, 0, 0, 3.0, 0, 0])))
    assert not tracker.track_images(first.views, first.images).lost


def test_a_frame_0_fit_that_the_clicked_epicondyles_turn_is_lost_and_not_searched_again(model, sequence):
    """Clicked epicondyles 8 deg about the long axis from the femur the images show: the SSM fit is not trusted.

    The silhouettes cannot tell a femur turned about its long axis with a
    shape that makes up for it; the clicked epicondyles can.
    """
    first = sequence.frames[0]
    truth = first.true_pose.apply(sequence.true_vertices[model.landmark_vertices])
    long_axis = (first.true_pose * model_anatomical_frame(model, sequence.true_weights)).rotation.apply([0, 0, 1.0])
    epicondyles = [LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]
    middle = truth[epicondyles].mean(axis=0)
    turned = truth.copy()
    turned[epicondyles] = middle + Rotation.from_rotvec(np.radians(8.0) * long_axis).apply(truth[epicondyles] - middle)
    clicks = [view.project(turned) for view in first.views]
    tracker = FemurTracker(model, TrackerConfig(seed=3))
    tracker.initialise(first.views, *clicks)
    result = tracker.track_images(first.views, first.images)
    assert result.lost and result.passed_image_tests, result.lost_reason
    assert result.lost_reason.startswith("frame 0's fit, with the shape, disagrees with the clicked epicondyles: they "
                                         "turn its medio-lateral axis +"), result.lost_reason
    # The fit itself found the femur the images show; the search (no clicks) is not tried on it again.
    assert np.abs(pose_error(result.pose, first.true_pose)[:3]).max() < 2.0
    again = tracker.track_images(sequence.frames[1].views, sequence.frames[1].images)
    assert again.lost_reason.startswith("automatic initialisation: not tried again: an earlier fit of this femur was "
                                        "not trusted (frame 0's fit, with the shape, disagrees"), again.lost_reason
    # Clicks on the true landmarks measure the fit's own error about the long axis (3.0 deg on this femur).
    tracker = FemurTracker(model, TrackerConfig(seed=3))
    tracker.initialise(first.views, *[view.project(truth) for view in first.views])
    fit = tracker.track_images(first.views, first.images)
    error = pose_error(fit.pose, first.true_pose, estimate_frame=model_anatomical_frame(model, fit.shape_weights),
                       truth_frame=model_anatomical_frame(model, sequence.true_weights))
    turn = clicked_turn_about_long_axis(model, fit.shape_weights, fit.pose, truth)
    assert turn == pytest.approx(-error[2], abs=0.3)
    # A fit 3.0 deg off is refused though its clicks read it within ok_max_error_deg: the limit keeps a margin for
    # the clicks' own error (CLICKED_TURN_MARGIN_DEG).
    assert fit.lost and "(ok_max_error_deg 3 less 1 for the clicks' own error)" in fit.lost_reason, fit.lost_reason


def test_a_frame_0_fit_whose_origin_the_clicked_epicondyles_misplace_is_refused(model):
    """The clicked epicondyles' midpoint is the anatomical origin: a fit they put beyond 2.5 mm from it is refused.

    The tests' small scene seed 3 (1.2 mm pixels, 0.5 px clicks): its SSM
    fit, 0.9 mm off along Y (read 1.3), is trusted; with both clicked
    epicondyles moved 2 mm posteriorly its origin reads 2.9 mm off, and the
    fit is refused.
    """
    scene = small_sequence(model, 2, 3)
    first = scene.frames[0]
    tracker = FemurTracker(model, TrackerConfig())
    tracker.initialise(first.views, scene.landmarks_a, scene.landmarks_b)
    fit = tracker.track_images(first.views, uint8_images(first))
    assert not fit.lost, fit.lost_reason
    assert abs(fit.clicked_origin_mm[1]) == pytest.approx(1.3, abs=0.1), fit.clicked_origin_mm
    truth = first.true_pose.apply(scene.true_vertices[model.landmark_vertices])
    anterior = (first.true_pose * model_anatomical_frame(model, scene.true_weights)).rotation.apply([0, 1.0, 0])
    moved = truth.copy()
    moved[[LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]] -= 2.0 * anterior
    tracker = FemurTracker(model, TrackerConfig())
    tracker.initialise(first.views, *[view.project(moved) for view in first.views])
    refused = tracker.track_images(first.views, uint8_images(first))
    assert refused.lost and refused.passed_image_tests, refused.lost_reason
    assert abs(refused.clicked_origin_mm[1]) > 2.5, refused.clicked_origin_mm
    assert re.search(r"their midpoint \(the anatomical origin\) lies \d\.\d mm from the fit's along Y "
                     r"\(ok_max_error_mm 3 less 0\.5", refused.lost_reason), refused.lost_reason


def test_a_fitted_shape_that_nothing_checked_about_the_long_axis_gives_no_trusted_pose(model, sequence):
    """Clicks without the epicondyles: the SSM fit's turn about the long axis is not measured, so not trusted.

    The silhouettes alone can trade that turn for the shape (see above); a
    track whose start said nothing about the epicondyles is LOST on every
    frame, its image tests passed, saying why. An initial pose vouches for
    the turn (a restart from the last good pose).
    """
    first, second = sequence.frames[:2]
    epicondyles = [LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]
    clicks_a, clicks_b = sequence.landmarks_a.copy(), sequence.landmarks_b.copy()
    clicks_a[epicondyles] = clicks_b[epicondyles] = np.nan
    tracker = FemurTracker(model, TrackerConfig(seed=3, initialisation="landmarks"))
    tracker.initialise(first.views, clicks_a, clicks_b)
    unverified = ("not verified about the long axis: the shape was fitted without the clicked epicondyles (not both "
                  "clicked in both views)")
    for frame in (first, second):
        result = tracker.track_images(frame.views, frame.images)
        assert result.lost and result.passed_image_tests, result.lost_reason
        assert result.lost_reason.startswith(unverified), result.lost_reason
        assert np.abs(pose_error(result.pose, frame.true_pose)).max() < 5.0  # the images' pose, tracked on
    tracker.initialise_from_pose(first.true_pose)
    vouched = tracker.track_images(first.views, first.images)
    assert not vouched.lost_reason.startswith("not verified"), vouched.lost_reason
