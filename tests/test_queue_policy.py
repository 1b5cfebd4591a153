"""The node's queue policies and its count of images DDS lost (issue 15), in seconds.

The node runs in this process with its own rclpy context; images are handed
to its image callback directly (with the message info rclpy would pass), and
its frame processing is held at frame 0, as a slow frame (the GA at t = 0)
holds it live. A listener receives the states over DDS (loopback). No
landmarks and ``initialisation: landmarks``: a frame the tracker takes is
answered WAITING_FOR_LANDMARKS (at once: no search of the blank images).
"""

import re
import threading
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from _ros_env import domain_for, loopback_process_environment

from femtrack.msg import TrackerState
from femtrack_core.geometry import XRayView
from femtrack_ros import topics
from femtrack_ros.conversions import ns_to_stamp, stamp_to_ns, view_to_calibration
from femtrack_ros.node import SKIPPED, FemtrackNode

SIZE = 16
PERIOD_NS = 33_333_333
N_PAIRS = 5


@pytest.fixture
def context():
    with loopback_process_environment(domain_for("test_queue_policy")):
        context = rclpy.Context()
        rclpy.init(context=context)
        yield context
        rclpy.shutdown(context=context)


def run(context, monkeypatch, policy, *, lose_b=()):
    """Pairs 0..N-1 while frame 0 is held in the tracker; the states the listener gets and the node."""
    node = FemtrackNode(context=context, parameter_overrides=[Parameter("autostart", value=False),
                                                              Parameter("queue_policy", value=policy),
                                                              Parameter("initialisation", value="landmarks")])
    listener = rclpy.create_node("test_queue_listener", namespace=topics.DEFAULT_NAMESPACE, context=context)
    states = []
    listener.create_subscription(TrackerState, topics.STATE, states.append, topics.OUTPUT_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    try:
        node.trigger_configure()
        node.trigger_activate()
        view = XRayView.from_detector((SIZE / 2, SIZE / 2, 1000.0), (0.0, 0.0, 0.0), (1, 0, 0), (0, 1, 0), 1.0,
                                      (SIZE, SIZE))
        for index in (0, 1):
            node._on_calibration(index, view_to_calibration(view, Header(frame_id="world")))
        held, taken = threading.Event(), threading.Event()
        process = node._processor.process

        def slow(frame):
            if frame.index == 0:
                taken.set()
                held.wait(10.0)
            return process(frame)

        monkeypatch.setattr(node._processor, "process", slow)
        deadline = time.monotonic() + 10.0
        while not listener.count_publishers(topics.STATE) or not node._outputs["state"].get_subscription_count():
            executor.spin_once(timeout_sec=0.05)
            assert time.monotonic() < deadline, "the listener did not match the node's state publisher"
        numbers = [1, 1]
        for pair in range(N_PAIRS):
            stamp = ns_to_stamp(1_000_000_000 + pair * PERIOD_NS)
            for index in (0, 1):
                numbers[index] += index == 1 and pair in lose_b  # the image before this one never arrived
                message = Image(header=Header(stamp=stamp, frame_id="view"), height=SIZE, width=SIZE,
                                encoding="mono8", step=SIZE, data=bytes(SIZE * SIZE))
                node._on_image(index, message, {"publication_sequence_number": numbers[index]})
                numbers[index] += 1
            if pair == 0:
                assert taken.wait(10.0)  # frame 0 is in the tracker
        held.set()
        deadline = time.monotonic() + 10.0
        while len(states) < N_PAIRS and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        executor.spin_once(timeout_sec=0.2)  # nothing more arrives
        return states, node
    finally:
        executor.shutdown()
        listener.destroy_node()
        node.destroy_node()


def test_latest_answers_every_frame_and_tracks_the_newest(context, monkeypatch):
    states, node = run(context, monkeypatch, "latest")
    assert len(states) == N_PAIRS  # count in = count out
    by_index = {state.frame_index: state for state in states}
    assert sorted(by_index) == list(range(N_PAIRS))
    # Frame 0 was in the tracker; 1, 2, 3 were each replaced by a newer pair; 4 was tracked after 0.
    for index in (1, 2, 3):
        assert by_index[index].status == TrackerState.STATUS_LOST
        # ... saying what the tracker was busy with (frame 0, held by the test).
        assert re.fullmatch(re.escape(SKIPPED) + r" \(with frame 0 for \d+\.\d s\)", by_index[index].message), \
            by_index[index].message
    for index in (0, 4):
        assert by_index[index].status == TrackerState.STATUS_WAITING_FOR_LANDMARKS
    # Each state says which pair it belongs to: the pair's own stamp.
    for index, state in by_index.items():
        assert stamp_to_ns(state.header.stamp) == 1_000_000_000 + index * PERIOD_NS
    # The skipped frames were answered while frame 0 was held: before it.
    assert [s.frame_index for s in states][-2:] == [0, 4]
    assert node._skipped == 3 and node._processor.counters.frames == 2


def test_all_tracks_every_frame_in_order(context, monkeypatch):
    states, node = run(context, monkeypatch, "all")
    assert [s.frame_index for s in states] == list(range(N_PAIRS))
    assert all(s.status == TrackerState.STATUS_WAITING_FOR_LANDMARKS for s in states)
    assert node._skipped == 0 and node._processor.counters.frames == N_PAIRS


def test_images_dds_lost_are_counted_per_view(context, monkeypatch):
    _, node = run(context, monkeypatch, "all", lose_b=(2, 3))
    assert (node._dds_lost[0].lost, node._dds_lost[1].lost) == (0, 2)
