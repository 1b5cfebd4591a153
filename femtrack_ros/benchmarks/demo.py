"""``femtrack demo``: replay the demo bag through the live node and print the pose errors.

Starts the node (``femtrack node``, every frame tracked: ``queue_policy: all``) and
the player (``femtrack bag play``) as separate processes, listens to
``/femtrack/state`` here, and compares each tracked pose with the bag's ``/femtrack/ground_truth/pose`` in the true
femur's anatomical frame (Grood & Suntay axes: X medio-lateral, Y
antero-posterior, Z long axis). DDS stays on loopback
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in the domain ``ROS_DOMAIN_ID``
(default :data:`DEMO_DOMAIN_ID`), so that a second terminal can watch:
``ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/femtrack topic echo /femtrack/pose``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from femtrack.msg import TrackerState
from femtrack_core.anatomy import model_anatomical_frame
from femtrack_core.datasets.shared_data import REPO_ROOT
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.ssm import ShapeModel
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.conversions import msg_to_pose, stamp_to_ns
from femtrack_ros.tools.sequence_bag import DEMO_MODEL

DEMO_BAG = REPO_ROOT / "bags" / "demo"
DEMO_DOMAIN_ID = "42"
STATUS_NAMES = {value: name[len("STATUS_"):] for name, value in vars(TrackerState).items()
                if name.startswith("STATUS_")}


def ground_truth(bag_path) -> dict[int, object]:
    """Stamp (ns) -> true anatomical frame in the world (SimilarityTransform, mm)."""
    reader = BagReader(bag_path)
    truths = {}
    for message in reader.messages([topics.resolve(topics.GROUND_TRUTH_POSE)]):
        pose = reader.deserialize(message)
        truths[stamp_to_ns(pose.header.stamp)] = msg_to_pose(pose.pose)
    return truths


def state_errors(state: TrackerState, truth, model) -> np.ndarray:
    """(6,) errors (deg, deg, deg, mm, mm, mm) of a state's pose, in the true anatomical frame."""
    weights = np.asarray(state.shape_weights, dtype=float)
    tracked = msg_to_pose(state.pose, state.scale) * model_anatomical_frame(model, weights)
    rotation, translation = np.split(pose_error(tracked, truth), 2)
    return np.concatenate([rotation, translation])


def print_report(states, truths, model, out=sys.stdout) -> np.ndarray:
    """Print one line per frame and the medians; returns the (N, 6) errors of the tracked frames."""
    header = ("frame", "status", "rX deg", "rY deg", "rZ deg", "tX mm", "tY mm", "tZ mm", "latency s")
    print(" ".join(f"{h:>9}" for h in header), file=out)
    errors = []
    for state in states:
        status = STATUS_NAMES.get(state.status, str(state.status))
        truth = truths.get(stamp_to_ns(state.header.stamp))
        if state.status in (TrackerState.STATUS_OK, TrackerState.STATUS_INITIALISING) and truth is not None:
            errors.append(state_errors(state, truth, model))
            values = " ".join(f"{e:>9.3f}" for e in errors[-1])
        else:
            values = " ".join(f"{'-':>9}" for _ in range(6))
        print(f"{state.frame_index:>9d} {status:>9} {values} {state.latency:>9.3f}", file=out)
    errors = np.array(errors).reshape(-1, 6)
    if len(errors):
        print(f"{'median|e|':>9} {'':>9} " + " ".join(f"{e:>9.3f}" for e in np.median(np.abs(errors), axis=0)),
              file=out)
    latencies = [s.latency for s in states[1:]]
    if latencies:
        print(f"latency (pair complete -> state published) after frame 0: median {np.median(latencies) * 1e3:.0f} ms, "
              f"max {np.max(latencies) * 1e3:.0f} ms; frame 0 (landmarks, GA, shape fit): "
              f"{states[0].latency:.1f} s", file=out)
    return errors


def run_live(bag_path, *, mode: str, model_path, timeout_s: float) -> list:
    """Run node + player processes and collect the states; returns them in arrival order."""
    environment = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    environment.setdefault("ROS_DOMAIN_ID", DEMO_DOMAIN_ID)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=environment["ROS_DOMAIN_ID"])
    expected = sum(1 for _ in BagReader(bag_path).messages([topics.resolve(topics.IMAGE_A)]))
    context = rclpy.Context()
    rclpy.init(context=context)
    # In the node's namespace: the relative topic names resolve as the node's do.
    node = rclpy.create_node("femtrack_demo_listener", namespace=topics.DEFAULT_NAMESPACE, context=context)
    states = []
    node.create_subscription(TrackerState, topics.STATE, states.append, topics.OUTPUT_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    processes = []
    try:
        processes.append(subprocess.Popen(
            [sys.executable, "-m", "femtrack_ros.node", "--ros-args", "-p", f"mode:={mode}",
             "-p", f"model_path:={model_path}", "-p", "queue_policy:=all"], env=environment))
        # Wait until the node is active (it publishes diagnostics only then), so
        # that the player's first frames are not ignored.
        diagnostics = []
        node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, diagnostics.append, 10)
        deadline = time.monotonic() + 60.0
        while not diagnostics:
            executor.spin_once(timeout_sec=0.1)
            if time.monotonic() > deadline or processes[0].poll() is not None:
                raise RuntimeError("the node did not start (see its log above)")
        print(f"femtrack demo: node up in domain {environment['ROS_DOMAIN_ID']}; replaying {bag_path} "
              f"({expected} frames, {mode} mode)", flush=True)
        processes.append(subprocess.Popen(
            [sys.executable, "-m", "femtrack_ros.tools.bag_commands", "play", str(bag_path),
             "--topics", *(topics.resolve(name) for name in (topics.IMAGE_A, topics.IMAGE_B, topics.CALIBRATION_A,
                                                            topics.CALIBRATION_B, topics.LANDMARKS)),
             "--wait-for-subscribers", "1", "--wait-timeout", "30", "--wait-for-all-acked", "5000"], env=environment))
        deadline = time.monotonic() + timeout_s
        while len(states) < expected and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        for process in reversed(processes):
            process.terminate()
        for process in processes:
            try:
                process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                process.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    if len(states) < expected:
        raise RuntimeError(f"received {len(states)} of {expected} states within {timeout_s:.0f} s")
    return states


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack demo", description=__doc__.splitlines()[0])
    parser.add_argument("--bag", default=str(DEMO_BAG), help="input bag with ground truth (default: bags/demo)")
    parser.add_argument("--model", default=str(DEMO_MODEL),
                        help="shape model of the node (default: the SSM without the demo's patient)")
    parser.add_argument("--mode", choices=("default", "paper"), default="default")
    parser.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    arguments = parser.parse_args(argv)
    try:
        states = run_live(arguments.bag, mode=arguments.mode, model_path=arguments.model, timeout_s=arguments.timeout)
    except RuntimeError as error:
        print(f"femtrack demo: {error}", file=sys.stderr)
        return 1
    print_report(states, ground_truth(arguments.bag), ShapeModel.load(arguments.model))
    return 0


if __name__ == "__main__":
    sys.exit(main())
