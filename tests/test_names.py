"""Two trackers side by side (issue 14.4): ``-r __ns:=/knee1`` moves every topic and service of a node.

Before: every name was absolute (``/femtrack/...``), so a second node in another namespace published on the
same topics. Here two nodes, in ``/knee1`` and ``/knee2``, each track their own bag, played at the same time,
and each gets exactly its own frames, with poses equal to the offline run of its bag.
"""

import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor

from _ros_env import REPO, domain_for, loopback_environment, loopback_process_environment
from _sequences import node_inputs, write_small_bag

from femtrack.msg import TrackerState
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.parameters import default_config
from femtrack_ros.tools.track_command import track_bag

DOMAIN = domain_for("test_names")
# Namespace -> seed of its sequence. Not seed 7: its SSM fit is 3.0 deg off about the long axis, which the clicked
# epicondyles read as 2.8 deg and frame 0 refuses (CLICKED_TURN_MARGIN_DEG); nor seed 4: its fit's origin is 2.3 mm
# off along Y, read as 2.6 mm (CLICKED_ORIGIN_MARGIN_MM).
KNEES = {"/knee1": 3, "/knee2": 1}
N_FRAMES = 2


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("knees")
    return {ns: write_small_bag(folder / ns.strip("/"), n_frames=N_FRAMES, seed=seed, namespace=ns)
            for ns, seed in KNEES.items()}


def test_two_namespaced_nodes_track_two_bags_side_by_side(bags, tmp_path):
    environment = loopback_environment(DOMAIN)
    processes = [subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "node", "--ros-args", "-r",
                                   f"__ns:={ns}", "-p", f"model_frame:={ns.strip('/')}/femur",
                                   "-p", f"anatomical_frame:={ns.strip('/')}/femur_anatomical",
                                   "-p", "queue_policy:=all"],
                                  cwd=REPO, env=environment) for ns in KNEES]
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(context=context)
    listener = rclpy.create_node("test_knees_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    received = {ns: {"states": [], "poses": []} for ns in KNEES}
    for ns in KNEES:
        listener.create_subscription(TrackerState, topics.resolve(topics.STATE, ns), received[ns]["states"].append,
                                     topics.OUTPUT_QOS)
        listener.create_subscription(PoseStamped, topics.resolve(topics.POSE, ns), received[ns]["poses"].append,
                                     topics.OUTPUT_QOS)

    def spin_until(condition, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not condition() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        return condition()

    players = []
    try:
        assert spin_until(lambda: all(listener.count_publishers(topics.resolve(topics.STATE, ns)) for ns in KNEES),
                          120), "the nodes did not come up"
        names = {name for name, _ in listener.get_topic_names_and_types()}
        assert not any(name.startswith(topics.DEFAULT_NAMESPACE + "/") for name in names), sorted(names)
        # Services are discovered separately from topics (later, on a loaded machine): wait for them too.
        assert spin_until(lambda: {topics.resolve(topics.RESET_SERVICE, ns) for ns in KNEES} <= {
            name for name, _ in listener.get_service_names_and_types()}, 60), listener.get_service_names_and_types()
        players = [subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "bag", "play", str(bags[ns]),
                                     "--topics", *node_inputs(ns), "--wait-for-subscribers", "1",
                                     "--wait-timeout", "60"], cwd=REPO, env=environment) for ns in KNEES]
        assert spin_until(lambda: all(len(r["states"]) >= N_FRAMES for r in received.values()), 600), \
            {ns: [s.status for s in r["states"]] for ns, r in received.items()}
        spin_until(lambda: False, 0.5)  # nothing more arrives
    finally:
        for process in players + processes:
            process.terminate()
        for process in players + processes:
            process.wait(timeout=30)
        executor.shutdown()
        listener.destroy_node()
        rclpy.shutdown(context=context)
    for ns in KNEES:
        states, poses = received[ns]["states"], received[ns]["poses"]
        assert [s.status for s in states] == [TrackerState.STATUS_INITIALISING, TrackerState.STATUS_OK]
        offline = tmp_path / ns.strip("/")
        track_bag(bags[ns], offline, default_config(), namespace=ns)
        reader = BagReader(offline)
        expected = [reader.deserialize(m) for m in reader.messages([topics.resolve(topics.POSE, ns)])]
        assert len(poses) == len(expected) == N_FRAMES
        for live, replayed in zip(poses, expected):
            np.testing.assert_allclose([live.pose.position.x, live.pose.position.y, live.pose.position.z],
                                       [replayed.pose.position.x, replayed.pose.position.y,
                                        replayed.pose.position.z], atol=1e-9)
    assert received["/knee1"]["poses"][0].pose != received["/knee2"]["poses"][0].pose  # two different knees
