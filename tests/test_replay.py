"""The README's pair, ``femtrack node -p queue_policy:=all`` + ``femtrack bag play bags/demo``, live (issue 14.3).

Before: the node's best-effort image subscription dropped the demo's 1 MB images (1 of 6 frames paired, or
none; measured here: 2-3 of 12 states for two replays), and a second replay or ``--loop`` produced nothing
("stamps out of order"). Now the default ``image_qos: auto`` subscribes reliable, a replay that starts again
is a new sequence tracked from its own landmarks, and nothing is lost. A best-effort publisher is still
received: ``auto`` follows it.
"""

import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from _ros_env import REPO, domain_for, loopback_environment, loopback_process_environment

from femtrack.msg import TrackerState
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.conversions import array_to_image, ns_to_stamp, stamp_to_ns

DOMAIN = domain_for("test_replay")
DEMO_BAG = REPO / "bags" / "demo"
FRAMES = sum(1 for _ in BagReader(DEMO_BAG).messages([topics.resolve(topics.IMAGE_A)]))
SEQUENCE = [TrackerState.STATUS_INITIALISING] + [TrackerState.STATUS_OK] * (FRAMES - 1)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The node (default parameters, but every frame tracked: a replay) in its own process, and a listener here."""
    log = tmp_path_factory.mktemp("replay") / "node.log"
    environment = loopback_environment(DOMAIN)
    with open(log, "w") as stream:
        node_process = subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "node", "--ros-args", "-p",
                                         "queue_policy:=all"], stdout=stream,
                                        stderr=subprocess.STDOUT, cwd=REPO, env=environment)
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(context=context)
    listener = rclpy.create_node("test_replay_listener", namespace=topics.DEFAULT_NAMESPACE, context=context)
    states, diagnostics = [], []
    listener.create_subscription(TrackerState, topics.STATE, states.append, topics.OUTPUT_QOS)
    listener.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, diagnostics.append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)

    def spin_until(condition, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not condition() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        return condition()

    assert spin_until(lambda: diagnostics, 120), "the node did not become active"
    try:
        yield {"states": states, "diagnostics": diagnostics, "spin_until": spin_until, "listener": listener,
               "log": log, "environment": environment, "node": node_process}
    finally:
        executor.shutdown()
        listener.destroy_node()
        rclpy.shutdown(context=context)
        node_process.terminate()
        node_process.wait(timeout=30)


def play(live, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "bag", "play", str(DEMO_BAG), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env=live["environment"])


def last_diagnostics(live) -> dict:
    count = len(live["diagnostics"])
    live["spin_until"](lambda: len(live["diagnostics"]) > count, 5)  # a fresh one
    return {kv.key: kv.value for kv in live["diagnostics"][-1].status[0].values}


def test_play_twice_then_loop_loses_no_frame(live):
    states, spin_until = live["states"], live["spin_until"]
    for replay in (1, 2):
        player = play(live)
        assert player.wait(timeout=300) == 0, player.communicate()
        assert spin_until(lambda: len(states) >= replay * FRAMES, 300), [s.status for s in states]
    looping = play(live, "--loop")
    try:
        assert spin_until(lambda: len(states) >= 4 * FRAMES, 400), [s.status for s in states]
    finally:
        looping.terminate()
        looping.wait(timeout=30)
    statuses = [s.status for s in states[:4 * FRAMES]]
    assert statuses == SEQUENCE * 4, [s.message for s in states]
    assert [s.frame_index for s in states[:4 * FRAMES]] == list(range(4 * FRAMES))
    values = last_diagnostics(live)
    assert values["image QoS (view a, view b)"] == "reliable, reliable"
    assert int(values["sequences started (stamps jumped back)"]) >= 3
    assert values["images not paired (view a, view b)"] == "0, 0" and values["stamps out of order"] == "0"
    assert live["log"].read_text().count("new sequence") >= 3


def test_a_best_effort_publisher_is_followed_and_received(live):
    listener, states = live["listener"], live["states"]
    publishers = [listener.create_publisher(Image, name, qos_profile_sensor_data)
                  for name in (topics.IMAGE_A, topics.IMAGE_B)]
    # The previous test's looping replay may still be queued in the node (queue_policy all): let it drain, as the
    # node's diagnostics say (nothing waiting, a state for every pair), so that these images are not waiting
    # behind it. (A pause of 5 s without a state was taken for drained before: on a slow day a frame of the replay
    # takes longer, and these images then waited behind the rest of it: a failure of a full-suite run.)
    def drained() -> bool:
        values = last_diagnostics(live)  # a fresh one (it waits up to 5 s)
        return values["frames waiting"] == "0" and values["frames out (state messages)"] == values["frames paired"]

    deadline = time.monotonic() + 300
    while not drained():
        assert time.monotonic() < deadline, last_diagnostics(live)
    before = len(states)
    stamp = first = time.time_ns()

    def publish_pair():
        nonlocal stamp
        stamp += 100_000_000
        for publisher, view in zip(publishers, ("view_a", "view_b")):
            header = Header(stamp=ns_to_stamp(stamp), frame_id=view)
            publisher.publish(array_to_image(np.zeros((64, 64), np.uint8), "mono8", header))

    def received() -> int:
        # Only the states of these images: the previous test's replay may still be delivering its last ones.
        return sum(1 for state in states[before:] if stamp_to_ns(state.header.stamp) > first)

    deadline = time.monotonic() + 60
    while received() < 3 and time.monotonic() < deadline:
        publish_pair()
        live["spin_until"](lambda: False, 0.1)
    assert received() >= 3  # a reliable subscription would have received nothing
    assert live["spin_until"](
        lambda: "a publisher offers only best effort: subscribing best effort" in live["log"].read_text(), 10)
    assert last_diagnostics(live)["image QoS (view a, view b)"] == "best_effort, best_effort"
    for publisher in publishers:
        listener.destroy_publisher(publisher)
