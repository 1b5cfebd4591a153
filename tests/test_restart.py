"""Reset and restart mid-sequence: re-initialisation from new landmarks or a known pose (issue 7)."""

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from std_msgs.msg import Header

from femtrack.msg import TrackerState
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_core.ssm import default_model
from femtrack_core.tracker import TrackerConfig
from femtrack_ros.conversions import array_to_image, arrays_to_landmarks, ns_to_stamp, pose_to_msg, view_to_calibration
from femtrack_ros.processing import FrameProcessor, InputAssembler

FRAME_NS = 100_000_000


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    # A scene whose frame-0 SSM fit the clicked epicondyles accept (seed 5's ends 2.7 deg off about the long
    # axis, and its 2 px clicks read 3.5 deg: refused).
    return simulate_sequence(model, n_frames=6, flexion_step_deg=4.0, seed=0)


@pytest.fixture(scope="module")
def uninterrupted(model, sequence):
    """Poses of the same frames tracked without interruption (the reference of a resumed track)."""
    processor, assembler = _new_processor(model, sequence)
    processor.set_landmarks(_landmarks(model, sequence))
    poses = []
    for index in range(len(sequence.frames)):
        _process(processor, assembler, sequence, index)
        poses.append(processor.last_result.pose)
    return poses


def _stamp(index: int) -> int:
    return (index + 1) * FRAME_NS


def _new_processor(model, sequence):
    processor = FrameProcessor(model, TrackerConfig(seed=1, initialisation="landmarks"), publish_overlays=False)
    assembler = InputAssembler(slop_ns=1_000_000, queue_size=4)
    for view_index, view in enumerate(sequence.frames[0].views):
        assembler.add_calibration(view_index, view_to_calibration(view, Header(stamp=ns_to_stamp(0))))
    return processor, assembler


def _process(processor, assembler, sequence, index):
    header = Header(stamp=ns_to_stamp(_stamp(index)), frame_id="view")
    frame = sequence.frames[index]
    paired = []
    for view_index, image in enumerate(frame.images):
        paired += assembler.add_image(view_index, array_to_image(image.astype(np.float32), "32FC1", header), 0.0)
    (paired_frame,) = paired
    return processor.process(paired_frame)


def _landmarks(model, sequence):
    return arrays_to_landmarks(model.landmark_names, sequence.landmarks_a, sequence.landmarks_b,
                               Header(stamp=ns_to_stamp(_stamp(0)), frame_id="world"))


def _assert_resumed(pose, reference):
    # The shape and scale are refitted at the re-initialisation, from a later frame: the resumed
    # track agrees with the uninterrupted one within 0.5 mm, and within 2.5 deg (the SSM's shape and
    # the rotation about the long axis trade against each other: a shape refitted from another frame
    # can settle the femur a few degrees differently about it).
    rotation, translation = np.split(pose_error(pose, reference), 2)
    assert np.abs(rotation).max() < 2.5 and np.abs(translation).max() < 0.5


def _initial_pose(pose, index):
    message = PoseWithCovarianceStamped(header=Header(stamp=ns_to_stamp(_stamp(index)), frame_id="world"))
    message.pose.pose = pose_to_msg(pose)
    return message


def test_reset_waits_for_new_input_and_a_pose_re_initialises(model, sequence, uninterrupted):
    processor, assembler = _new_processor(model, sequence)
    processor.set_landmarks(_landmarks(model, sequence))
    statuses = [_process(processor, assembler, sequence, i).state.status for i in range(3)]
    assert statuses == [TrackerState.STATUS_INITIALISING, TrackerState.STATUS_OK, TrackerState.STATUS_OK]
    last_good = processor.last_result.pose
    # Reset mid-sequence: the old clicks (frame 0) are not reused for frame 3.
    processor.reset()
    outputs = _process(processor, assembler, sequence, 3)
    assert outputs.state.status == TrackerState.STATUS_WAITING_FOR_LANDMARKS and outputs.pose is None
    # The last good pose, published on the initial-pose topic, re-initialises at frame 4.
    processor.set_initial_pose(_initial_pose(last_good, 4))
    outputs = _process(processor, assembler, sequence, 4)
    assert outputs.state.status == TrackerState.STATUS_INITIALISING
    assert outputs.state.message.startswith("initialised from a pose; view_a: polarity bright (auto")
    outputs = _process(processor, assembler, sequence, 5)
    assert outputs.state.status == TrackerState.STATUS_OK
    _assert_resumed(processor.last_result.pose, uninterrupted[5])


def test_a_restarted_processor_resumes_from_the_last_good_pose(model, sequence, uninterrupted):
    # A new process (node restart) knows nothing but what it is sent: here
    # the last good pose (frame 2) of the run before it.
    restarted, assembler = _new_processor(model, sequence)
    restarted.set_initial_pose(_initial_pose(uninterrupted[2], 3))
    statuses = [_process(restarted, assembler, sequence, i).state.status for i in (3, 4, 5)]
    assert statuses == [TrackerState.STATUS_INITIALISING, TrackerState.STATUS_OK, TrackerState.STATUS_OK]
    _assert_resumed(restarted.last_result.pose, uninterrupted[5])


def test_a_bad_initial_pose_is_bad_input(model, sequence):
    processor, assembler = _new_processor(model, sequence)
    message = _initial_pose(sequence.frames[0].true_pose, 0)
    message.pose.pose.orientation.w = 5.0  # not a unit quaternion
    processor.set_initial_pose(message)
    outputs = _process(processor, assembler, sequence, 0)
    assert outputs.state.status == TrackerState.STATUS_BAD_INPUT
    assert "unit quaternion" in outputs.state.message
