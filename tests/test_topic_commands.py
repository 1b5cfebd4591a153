"""``femtrack topic list|info|echo|hz`` against a talker in this test's own rclpy context.

The commands run as subprocesses with DDS on loopback in this test run's own
domain; they are started together (they only read the graph) to keep the
test short.
"""

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _ros_env import domain_for, loopback_environment
import rclpy
from geometry_msgs.msg import Point, Pose
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from femtrack.msg import TrackerState
from femtrack_ros.tools.topic_commands import RateStatistics, TopicCommandNode, message_to_yaml

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_for("test_topic_commands")  # this test run's own DDS domain
RATE_HZ = 20.0
CHATTER = "/topic_test/chatter"
STATE = "/topic_test/state"
COMMAND_TIMEOUT_S = 30
CHATTER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=7, reliability=ReliabilityPolicy.RELIABLE)
STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def ros_env() -> dict:
    return loopback_environment(DOMAIN_ID)


def tracker_state(count: int) -> TrackerState:
    state = TrackerState(status=TrackerState.STATUS_OK, message="tracking", frame_index=count, scale=1.0)
    state.pose = Pose(position=Point(x=1.5, y=-2.25, z=0.125))
    state.shape_weights = [0.5, -1.0, 2.0]
    return state


@pytest.fixture(scope="module")
def talker():
    """A node in its own context publishing /topic_test/chatter and /topic_test/state at RATE_HZ."""
    with pytest.MonkeyPatch.context() as patch:
        # rcl reads these when the context is initialised.
        patch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        patch.setenv("ROS_DOMAIN_ID", DOMAIN_ID)
        context = Context()
        rclpy.init(context=context)
    node = rclpy.create_node("femtrack_test_talker", context=context)
    chatter = node.create_publisher(String, CHATTER, CHATTER_QOS)
    state = node.create_publisher(TrackerState, STATE, STATE_QOS)
    node.create_subscription(String, CHATTER, lambda _: None, CHATTER_QOS)
    count = 0

    def publish() -> None:
        nonlocal count
        chatter.publish(String(data=f"hello {count}"))
        state.publish(tracker_state(count))
        count += 1

    node.create_timer(1.0 / RATE_HZ, publish)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    yield node
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)
    spinner.join(timeout=5)


COMMANDS = {
    # Eight processes start at once: give discovery more time than a lone command needs.
    "list": ["list", "-t", "--spin-time", "3"],
    "info": ["info", CHATTER, "-v", "--spin-time", "3"],
    "info_unknown": ["info", "/topic_test/nobody"],
    "echo_once": ["echo", CHATTER, "--once"],
    "echo_field": ["echo", STATE, "-n", "2", "--field", "pose.position"],
    "echo_no_arr": ["echo", STATE, "--once", "--no-arr"],
    "echo_bad_field": ["echo", STATE, "--once", "--field", "pose.altitude"],
    "hz": ["hz", CHATTER, "--window", "40", "-n", "3"],
}


@pytest.fixture(scope="module")
def results(talker):
    """Run every command concurrently once the talker is up; name -> CompletedProcess."""
    processes = {
        name: subprocess.Popen(
            [sys.executable, "-m", "femtrack_ros.tools.topic_commands", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
            env=ros_env(),
        )
        for name, args in COMMANDS.items()
    }
    completed = {}
    try:
        for name, process in processes.items():
            stdout, stderr = process.communicate(timeout=COMMAND_TIMEOUT_S)
            completed[name] = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait(timeout=COMMAND_TIMEOUT_S)
    return completed


def ok(result) -> str:
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_list_shows_topics_with_types(results):
    lines = ok(results["list"]).splitlines()
    assert f"{CHATTER} [std_msgs/msg/String]" in lines
    assert f"{STATE} [femtrack/msg/TrackerState]" in lines


def test_info_verbose_shows_endpoints_with_nodes_and_qos(results):
    printed = ok(results["info"])
    assert printed.startswith("Type: std_msgs/msg/String\n")
    publishers, subscriptions = printed.split("Subscription count:")
    assert "Publisher count: 1" in publishers
    assert "Node name: femtrack_test_talker" in publishers
    assert "Endpoint type: PUBLISHER" in publishers
    assert "Reliability: RELIABLE" in publishers and "Durability: VOLATILE" in publishers
    assert "History (Depth):" in publishers and "Lifespan:" in publishers
    # The talker's own subscription; echo commands running alongside may add theirs.
    assert int(subscriptions.split("\n", 1)[0]) >= 1
    assert "Endpoint type: SUBSCRIPTION" in subscriptions and "Node name: femtrack_test_talker" in subscriptions


def test_info_on_unknown_topic_fails_with_one_line(results):
    result = results["info_unknown"]
    assert result.returncode == 1
    assert result.stderr.strip() == "femtrack topic info: error: Unknown topic '/topic_test/nobody'"


def test_echo_once_prints_one_message_as_yaml(results):
    printed = ok(results["echo_once"])
    assert re.fullmatch(r"data: hello \d+\n---\n", printed), printed


def test_echo_field_and_count(results):
    documents = ok(results["echo_field"]).split("---\n")
    assert documents[-1] == "" and len(documents) == 3
    for document in documents[:2]:
        assert document == "x: 1.5\ny: -2.25\nz: 0.125\n"


def test_echo_no_arr_summarises_arrays(results):
    printed = ok(results["echo_no_arr"])
    assert "shape_weights: '<sequence type: double, length: 3>'" in printed
    assert "covariance: '<array type: double[36]>'" in printed
    assert "message: tracking" in printed and "frame_index:" in printed


def test_echo_bad_field_fails_with_one_line(results):
    result = results["echo_bad_field"]
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "'pose.altitude'" in result.stderr and "'altitude'" in result.stderr


def test_hz_within_20_percent_of_the_publishing_rate(results):
    printed = ok(results["hz"])
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", printed)]
    assert rates, printed
    assert rates[-1] == pytest.approx(RATE_HZ, rel=0.2)
    last = printed.strip().splitlines()[-1]
    assert re.fullmatch(r"\tmin: [0-9.]+s max: [0-9.]+s std dev: [0-9.]+s window: \d+", last), last
    assert int(last.rsplit(" ", 1)[1]) <= 41


def test_message_to_yaml_keeps_declaration_order_and_full_arrays():
    text = message_to_yaml(tracker_state(3))
    keys = [line.split(":")[0] for line in text.splitlines() if line and not line.startswith((" ", "-"))]
    assert keys == list(TrackerState.get_fields_and_field_types())
    assert "shape_weights:\n- 0.5\n- -1.0\n- 2.0\n" in text


def test_rate_statistics_window():
    statistics = RateStatistics(window=3)
    for arrival in (0.0, 0.1, 0.2, 0.3, 0.5):
        statistics.add(arrival)
    summary = statistics.summary()
    # Window of the last 3 intervals: 0.1, 0.1, 0.2 -> mean 0.1333 s.
    assert summary.startswith("average rate: 7.500\n")
    assert "min: 0.100s max: 0.200s" in summary and summary.endswith("window: 4")


class LateGraph:
    """Stands in for TopicCommandNode: the other process's topics are discovered ``delay_s`` after start."""

    def __init__(self, delay_s: float, changing: bool = False):
        self.start, self.delay_s, self.changing = time.monotonic(), delay_s, changing

    def spin_for(self, seconds: float) -> None:
        time.sleep(seconds)

    def topic_types(self, include_hidden: bool = False) -> dict:
        topics = {"/parameter_events": ["rcl_interfaces/msg/ParameterEvent"], "/rosout": ["rcl_interfaces/msg/Log"]}
        elapsed = time.monotonic() - self.start
        if elapsed > self.delay_s:
            topics["/femtrack/state"] = ["femtrack/msg/TrackerState"]
        if self.changing:
            topics[f"/changing_{int(elapsed * 10)}"] = ["std_msgs/msg/String"]
        return topics


def test_list_waits_for_late_discovery_to_settle():
    # Before: `topic list` spun 1 s and printed; a loaded machine that took longer to
    # discover the node showed only this command's own /parameter_events and /rosout.
    graph = LateGraph(delay_s=1.5)
    TopicCommandNode.settle(graph, 1.0, interval_s=0.2, intervals=4)
    assert "/femtrack/state" in graph.topic_types()
    assert time.monotonic() - graph.start >= 1.5 + 4 * 0.2 - 0.05  # settled: unchanged over 4 intervals after it


def test_list_gives_up_settling_a_graph_that_keeps_changing():
    graph = LateGraph(delay_s=0.0, changing=True)
    TopicCommandNode.settle(graph, 0.2, 1.5, interval_s=0.2, intervals=4)
    assert time.monotonic() - graph.start < 2.5
