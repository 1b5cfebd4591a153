"""Landmark clicks: any 4 or more, per view; implausible ones refused naming the landmarks; what the state says.

Known answers on a silhouette scene (:func:`femtrack_core.validation.simulate.simulate_sequence`): the
clicks are the true landmarks' projections plus 2 px noise.
"""

import numpy as np
import pytest
from _sequences import uint8_images

from femtrack_core.ssm import default_model
from femtrack_core.tracker import FemurTracker, TrackerConfig
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.validation.simulate import simulate_sequence


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=3, image_size=(256, 256), pixel_spacing_mm=1.2, seed=3)


def _only(pixels, keep):
    pixels = np.array(pixels, dtype=float)
    pixels[[i for i in range(len(pixels)) if i not in keep]] = np.nan
    return pixels


def test_a_swapped_medial_lateral_pair_is_refused_naming_it(model, sequence):
    names = list(model.landmark_names)
    i, j = names.index("medial_epicondyle"), names.index("lateral_epicondyle")
    a, b = sequence.landmarks_a.copy(), sequence.landmarks_b.copy()
    a[[i, j]], b[[i, j]] = a[[j, i]], b[[j, i]]
    with pytest.raises(ValueError, match="medial_epicondyle and lateral_epicondyle look swapped"):
        FemurTracker(model).initialise(sequence.frames[0].views, a, b)


def test_10_px_mis_clicks_are_refused_or_within_the_frame0_search(model, sequence):
    views = sequence.frames[0].views
    clean = FemurTracker(model).initialise(views, sequence.landmarks_a, sequence.landmarks_b).pose
    rng = np.random.default_rng(4)
    outcomes = []
    # Four of the 14 (landmark, view) cases (each registration takes a second or more).
    for index, view in ((0, 0), (3, 1), (5, 0), (6, 1)):
        clicks = [sequence.landmarks_a.copy(), sequence.landmarks_b.copy()]
        angle = rng.uniform(0, 2 * np.pi)
        clicks[view][index] += 10.0 * np.array([np.cos(angle), np.sin(angle)])
        try:
            pose = FemurTracker(model).initialise(views, *clicks).pose
        except ValueError as error:
            assert model.landmark_names[index] in str(error), str(error)
            outcomes.append("refused")
            continue
        difference = clean.inverse() * pose
        # Harmless: well inside the frame-0 GA's +-10 deg / +-10 mm spread.
        assert np.degrees(difference.rotation.magnitude()) < 5.0
        assert np.linalg.norm(pose.translation - clean.translation) < 5.0
        outcomes.append("harmless")
    assert len(outcomes) == 4


def test_a_landmark_seen_in_one_view_adds_its_ray(model, sequence):
    a, b = sequence.landmarks_a.copy(), sequence.landmarks_b.copy()
    b[3] = np.nan  # medial_condyle_distal hidden in view b
    initial = FemurTracker(model).initialise(sequence.frames[0].views, a, b)
    assert np.isnan(initial.ray_gaps[3]) and np.isnan(initial.landmarks_3d[3]).all()
    assert np.all(np.isfinite(initial.residuals)) and initial.residuals[3] < 10.0  # its distance to its ray
    assert initial.rms == pytest.approx(np.sqrt(np.mean(initial.residuals ** 2)))
    with pytest.raises(ValueError, match="at least 4 landmarks, 3 of them in both views, got 4 \\(2 in both"):
        FemurTracker(model).initialise(sequence.frames[0].views, _only(a, [0, 1, 2, 3]), _only(b, [0, 1]))
    with pytest.raises(ValueError, match="landmarks_b: expected finite"):
        FemurTracker(model).initialise(sequence.frames[0].views, a, np.where(np.eye(7, 2, dtype=bool), np.nan, b))


def test_clicks_that_do_not_tell_the_knee_are_refused(model, sequence):
    keep = [0, 1, 4, 5]  # the two epicondyles and posterior condyles: their mirror image fits as well
    with pytest.raises(ValueError, match="do not tell the knee"):
        FemurTracker(model).initialise(sequence.frames[0].views, _only(sequence.landmarks_a, keep),
                                       _only(sequence.landmarks_b, keep))


def test_four_landmarks_track_as_well_as_seven(model, sequence):
    def errors(keep):
        tracker = FemurTracker(model, TrackerConfig(seed=1))
        tracker.initialise(sequence.frames[0].views, _only(sequence.landmarks_a, keep),
                           _only(sequence.landmarks_b, keep))
        worst = []
        for frame in sequence.frames[:2]:
            result = tracker.track_images(frame.views, uint8_images(frame))
            assert not result.lost, result.lost_reason
            worst.append(np.abs(pose_error(result.pose, frame.true_pose)).max())
        return np.mean(worst)

    seven, four = errors(range(7)), errors([0, 1, 2, 6])
    assert four <= 1.2 * seven + 0.05, (four, seven)


def test_the_initialising_state_publishes_the_landmark_fit_and_its_stamp(model, sequence):
    from std_msgs.msg import Header

    from femtrack.msg import TrackerState
    from femtrack_ros.conversions import array_to_image, arrays_to_landmarks, ns_to_stamp, view_to_calibration
    from femtrack_ros.processing import FrameProcessor, InputAssembler

    processor = FrameProcessor(model, TrackerConfig(seed=1), publish_overlays=False)  # initialisation landmarks
    assembler = InputAssembler(slop_ns=1_000_000, queue_size=4)
    for index, view in enumerate(sequence.frames[0].views):
        assembler.add_calibration(index, view_to_calibration(view, Header(stamp=ns_to_stamp(0))))
    b = sequence.landmarks_b.copy()
    b[3] = np.nan  # hidden in view b
    # Clicked on a frame at 0.1 s, arriving when the frame of 0.2 s is processed.
    processor.set_landmarks(arrays_to_landmarks(model.landmark_names, sequence.landmarks_a, b,
                                                Header(stamp=ns_to_stamp(100_000_000))))
    header = Header(stamp=ns_to_stamp(200_000_000))
    paired = []
    for index, image in enumerate(uint8_images(sequence.frames[0])):
        paired += assembler.add_image(index, array_to_image(image, "mono8", header), 0.0)
    state = processor.process(paired[0]).state
    assert state.status == TrackerState.STATUS_INITIALISING, state.message
    assert "landmarks of stamp 0.100 s, applied to this frame (100 ms later) (7 landmarks, RMS" in state.message
    assert (state.initialisation_stamp.sec, state.initialisation_stamp.nanosec) == (0, 100_000_000)
    assert list(state.landmark_names) == list(model.landmark_names)
    gaps, residuals = np.array(state.landmark_ray_gaps), np.array(state.landmark_residuals)
    fit = processor.last_initialisation
    np.testing.assert_allclose(gaps, fit.ray_gaps / 1000.0)
    assert np.isnan(gaps[3]) and np.all(np.isfinite(residuals)) and 0.0 < state.landmark_rms < 0.01  # m

