"""The node live (its own process, a player in another, this test listening) and offline.

DDS stays on loopback in a domain of this test run's own. The input bag is a
silhouette-only sequence of the default SSM (no shared data needed).
"""

import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from lifecycle_msgs.msg import State
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.qos import ReliabilityPolicy

from _ros_env import domain_for, loopback_process_environment
from _sequences import node_inputs, write_small_bag

from femtrack.msg import TrackerState
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.node import FemtrackNode
from femtrack_ros.parameters import ParameterError, config_from_overrides
from femtrack_ros.tools.track_command import track_bag

N_FRAMES = 3
INPUT_TOPICS = node_inputs()


@pytest.fixture(scope="module")
def environment():
    domain = domain_for("test_node")
    with loopback_process_environment(domain):
        yield dict(os.environ)


@pytest.fixture(scope="module")
def input_bag(tmp_path_factory):
    return write_small_bag(tmp_path_factory.mktemp("bags") / "input", n_frames=N_FRAMES)


@pytest.fixture
def context(environment):
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


def spin_until(executor, condition, timeout_s):
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    return condition()


def test_lifecycle_transitions(context):
    node = FemtrackNode(context=context, parameter_overrides=[rclpy.parameter.Parameter("autostart", value=False)])
    try:
        assert node._state_machine.current_state[1] == "unconfigured"
        node.trigger_configure()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_INACTIVE
        node.trigger_activate()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_ACTIVE
        node.trigger_deactivate()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_INACTIVE
        node.trigger_cleanup()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
        # Configure again after cleanup works (everything was torn down).
        node.trigger_configure()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_INACTIVE
        node.trigger_cleanup()
    finally:
        node.destroy_node()


def test_landmarks_sent_between_configure_and_activate_are_kept(context):
    """Clicks published as the node comes up (subscribed, not yet active) start the track once it is active."""
    from std_msgs.msg import Header

    from femtrack_ros.conversions import arrays_to_landmarks
    node = FemtrackNode(context=context, parameter_overrides=[rclpy.parameter.Parameter("autostart", value=False)])
    try:
        node.trigger_configure()
        names = node._processor.tracker.model.landmark_names
        clicks = np.full((len(names), 2), 10.0)
        message = arrays_to_landmarks(names, clicks, clicks, Header(frame_id="world"))
        node._on_landmarks(message)  # inactive: kept for its stamp
        deadline = time.monotonic() + 10.0
        while node._processor._initialisation is not message and time.monotonic() < deadline:
            time.sleep(0.01)
        assert node._processor._initialisation is message
        node.trigger_activate()
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_ACTIVE
        assert node._processor._initialisation is message  # activation keeps them
        node.trigger_deactivate()
        node.trigger_cleanup()
    finally:
        node.destroy_node()


def test_a_bad_parameter_is_refused_when_the_node_is_made(context):
    with pytest.raises(ParameterError, match="parameter 'mode': got 'fast', expected one of 'paper', 'default'"):
        FemtrackNode(context=context, parameter_overrides=[rclpy.parameter.Parameter("mode", value="fast")])


def test_configure_fails_on_a_model_file_that_does_not_load(context, tmp_path):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a model")
    node = FemtrackNode(context=context, parameter_overrides=[
        rclpy.parameter.Parameter("autostart", value=False), rclpy.parameter.Parameter("model_path", value=str(broken))])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
    finally:
        node.destroy_node()


def test_live_node_tracks_every_frame_like_the_offline_run(context, environment, input_bag, tmp_path):
    listener = rclpy.create_node("test_listener", namespace=topics.DEFAULT_NAMESPACE, context=context)
    states, poses, diagnostics = [], [], []
    listener.create_subscription(TrackerState, topics.STATE, states.append, topics.OUTPUT_QOS)
    listener.create_subscription(PoseStamped, topics.POSE, poses.append, topics.OUTPUT_QOS)
    listener.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, diagnostics.append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    processes = []
    try:
        processes.append(subprocess.Popen([sys.executable, "-m", "femtrack_ros.node", "--ros-args",
                                           "-p", "image_qos:=reliable", "-p", "queue_policy:=all"],
                                          env=environment))
        assert spin_until(executor, lambda: diagnostics, 60.0), "the node did not become active"
        # Types and QoS as documented.
        for topic, type_name in ((topics.STATE, "femtrack/msg/TrackerState"),
                                 (topics.POSE, "geometry_msgs/msg/PoseStamped"),
                                 (topics.POSE_WITH_COVARIANCE, "geometry_msgs/msg/PoseWithCovarianceStamped")):
            infos = listener.get_publishers_info_by_topic(topics.resolve(topic))
            assert [info.topic_type for info in infos] == [type_name]
            assert infos[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
        # The node's inputs only (nobody listens to the ground truth), once the node subscribes to them.
        processes.append(subprocess.Popen([sys.executable, "-m", "femtrack_ros.tools.bag_commands", "play",
                                           str(input_bag), "--topics", *INPUT_TOPICS, "--wait-for-subscribers", "1",
                                           "--wait-timeout", "30", "--wait-for-all-acked", "5000"], env=environment))
        # Frame 0 runs the GA and the shape fit: generous on a loaded machine.
        assert spin_until(executor, lambda: len(states) >= N_FRAMES, 600.0), f"got {len(states)} states"
        spin_until(executor, lambda: False, 0.5)  # nothing more arrives: count in = count out
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            process.wait(timeout=20)
        executor.shutdown()
        listener.destroy_node()
    assert len(states) == N_FRAMES
    assert [s.frame_index for s in states] == list(range(N_FRAMES))
    assert states[0].status == TrackerState.STATUS_INITIALISING
    # The frame-0 check the silhouettes cannot make, in the state (within the 3 deg frame 0 allows).
    turn = re.search(r"the clicked epicondyles turn the fit ([-+]\d+\.\d) deg about the long axis and put its "
                     r"origin (\d+\.\d) mm off along an anatomical axis", states[0].message)
    assert turn and abs(float(turn.group(1))) <= 2.0 and float(turn.group(2)) <= 2.5, states[0].message
    assert all(s.status == TrackerState.STATUS_OK for s in states[1:])
    assert len(poses) == N_FRAMES and all(p.header.frame_id == "world" for p in poses)

    # The offline run on the same bag gives the same poses, frame for frame.
    counts = track_bag(input_bag, tmp_path / "offline", config_from_overrides(["image_qos:=reliable"]))
    assert counts["frames"] == N_FRAMES and counts["bad_input"] == 0
    reader = BagReader(tmp_path / "offline")
    offline = [reader.deserialize(m) for m in reader.messages([topics.resolve(topics.POSE)])]
    assert len(offline) == N_FRAMES
    for live, replayed in zip(poses, offline):
        assert live.header.stamp == replayed.header.stamp
        for field in ("x", "y", "z"):
            assert getattr(live.pose.position, field) == pytest.approx(getattr(replayed.pose.position, field),
                                                                       abs=1e-9)
        np.testing.assert_allclose([live.pose.orientation.x, live.pose.orientation.y, live.pose.orientation.z],
                                   [replayed.pose.orientation.x, replayed.pose.orientation.y,
                                    replayed.pose.orientation.z], atol=1e-9)


def test_parameter_file_lists_every_parameter_with_its_default():
    import yaml

    from femtrack_ros.parameters import SPECS, params_file_text

    path = os.path.join(os.path.dirname(__file__), "..", "femtrack_ros", "femtrack_node.yaml")
    with open(path) as stream:
        text = stream.read()
    assert text == params_file_text()  # regenerate: python -c "...; print(params_file_text(), end='')"
    values = yaml.safe_load(text)["/**/femtrack_node"]["ros__parameters"]
    assert values == {spec.name: spec.default for spec in SPECS}


def test_offline_track_of_a_truncated_bag_leaves_no_output(input_bag, tmp_path):
    import shutil

    from femtrack_ros.bag import BagError

    broken = tmp_path / "broken"
    shutil.copytree(input_bag, broken)
    mcap = next(broken.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 2 // 3])  # cut inside the image messages
    output = tmp_path / "out"
    with pytest.raises(BagError):
        track_bag(broken, output, config_from_overrides([]))
    assert not output.exists()
    result = subprocess.run([sys.executable, "-m", "femtrack_ros.tools.track_command", str(broken), "-o", str(output)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not output.exists()
