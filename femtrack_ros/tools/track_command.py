"""``femtrack track INPUT -o OUTPUT``: track a bag offline, without DDS.

Reads the node's input topics from INPUT in log-time order, pairs and tracks
them exactly as the live node does (:class:`~femtrack_ros.processing.InputAssembler`
and :class:`~femtrack_ros.processing.FrameProcessor`, same parameters, same
seed), and writes the node's output topics to the new bag OUTPUT, each at its
frame's stamp. Topics other than the inputs (e.g. the ground truth) are
copied unchanged, so OUTPUT holds everything needed to evaluate the run.
"""

from __future__ import annotations

import argparse
import sys
import time

from femtrack_ros import topics
from femtrack_ros.bag import BagError, BagReader, BagWriter
from femtrack_ros.conversions import ConversionError
from femtrack_ros.parameters import NodeConfig, config_from_overrides
from femtrack_ros.processing import FrameOutputs, FrameProcessor, InputAssembler

_IMAGES = {topics.IMAGE_A: 0, topics.IMAGE_B: 1}
_CALIBRATIONS = {topics.CALIBRATION_A: 0, topics.CALIBRATION_B: 1}
_OUTPUTS = {
    "pose": (topics.POSE, "geometry_msgs/msg/PoseStamped"),
    "pose_with_covariance": (topics.POSE_WITH_COVARIANCE, "geometry_msgs/msg/PoseWithCovarianceStamped"),
    "state": (topics.STATE, "femtrack/msg/TrackerState"),
    "silhouette_a": (topics.SILHOUETTE_A, "femtrack/msg/Silhouette"),
    "silhouette_b": (topics.SILHOUETTE_B, "femtrack/msg/Silhouette"),
    "overlay_a": (topics.OVERLAY_A, "sensor_msgs/msg/Image"),
    "overlay_b": (topics.OVERLAY_B, "sensor_msgs/msg/Image"),
    "mesh": (topics.MESH, "visualization_msgs/msg/Marker"),
}


def track_bag(input_path, output_path, config: NodeConfig, *, progress=None) -> dict:
    """Track INPUT into OUTPUT; returns counts of frames by status.

    Raises
    ------
    BagError
        If INPUT cannot be read or lacks the image or calibration topics.
    """
    reader = BagReader(input_path)
    available = reader.topics()
    missing = [name for name in (*_IMAGES, *_CALIBRATIONS) if name not in available]
    if missing:
        raise BagError(f"{input_path}: missing input topic(s) {', '.join(missing)}")
    counts = {topic.name: topic.message_count for topic in reader.info().topics}
    empty = [name for name in (*_IMAGES, *_CALIBRATIONS) if counts.get(name, 0) == 0]
    if empty:
        raise BagError(f"{input_path}: no messages on input topic(s) {', '.join(empty)}")
    # A message of another type on an input topic is refused here, not met as an AttributeError later.
    calibration_type = ("femtrack/msg/XRayCalibration" if config.calibration_type == "xray"
                        else "sensor_msgs/msg/CameraInfo")
    expected = {**dict.fromkeys(_IMAGES, "sensor_msgs/msg/Image"), **dict.fromkeys(_CALIBRATIONS, calibration_type),
                topics.LANDMARKS: "femtrack/msg/Landmarks",
                topics.INITIAL_POSE: "geometry_msgs/msg/PoseWithCovarianceStamped"}
    for name, type_name in expected.items():
        if name in available and available[name].type_name != type_name:
            raise BagError(f"{input_path}: topic {name} has type {available[name].type_name}, expected {type_name}")
    processor = FrameProcessor.from_config(config)
    inputs = InputAssembler.from_config(config)
    inputs_topics = {*_IMAGES, *_CALIBRATIONS, topics.LANDMARKS, topics.INITIAL_POSE}
    bag = BagWriter(output_path)
    try:
        _track_into(reader, available, inputs_topics, inputs, processor, bag, progress)
    except BaseException:
        bag.discard()  # no half-written output left looking valid
        raise
    bag.close()
    counters = processor.counters
    return {"frames": counters.frames, "ok": counters.ok, "initialising": counters.initialising,
            "lost": counters.lost, "bad_input": counters.bad_input, "waiting": counters.waiting,
            "unpaired_a": inputs.synchroniser.counters.dropped_a,
            "unpaired_b": inputs.synchroniser.counters.dropped_b}


def _track_into(reader, available, inputs_topics, inputs, processor, bag, progress) -> None:
    """Feed the bag's messages in log-time order through the node's input logic into ``bag``."""
    for topic, type_name in _OUTPUTS.values():
        bag.add_topic(topic, type_name, topics.OUTPUT_QOS)
    for name, info in available.items():
        if name not in inputs_topics:
            bag.add_topic(name, info.type_name, info.offered_qos)
    for message in reader.messages():
        if message.topic not in inputs_topics:
            bag.write(message.topic, message.data, message.log_time_ns)
            continue
        decoded = reader.deserialize(message)
        if message.topic in _CALIBRATIONS:
            try:
                inputs.add_calibration(_CALIBRATIONS[message.topic], decoded)
            except ConversionError as error:
                print(f"femtrack track: {message.topic}: {error}", file=sys.stderr)
        elif message.topic == topics.LANDMARKS:
            processor.set_landmarks(decoded)
        elif message.topic == topics.INITIAL_POSE:
            processor.set_initial_pose(decoded)
        else:
            for frame in inputs.add_image(_IMAGES[message.topic], decoded, time.monotonic()):
                _write(bag, processor.process(frame), frame.stamp_ns)
                if progress is not None:
                    progress(processor.counters)


def _write(bag: BagWriter, outputs: FrameOutputs, stamp_ns: int) -> None:
    if outputs.pose is not None:
        bag.write(topics.POSE, outputs.pose, stamp_ns)
    if outputs.pose_with_covariance is not None:
        bag.write(topics.POSE_WITH_COVARIANCE, outputs.pose_with_covariance, stamp_ns)
    for topic, message in zip((topics.SILHOUETTE_A, topics.SILHOUETTE_B), outputs.silhouettes):
        bag.write(topic, message, stamp_ns)
    for topic, message in zip((topics.OVERLAY_A, topics.OVERLAY_B), outputs.overlays):
        bag.write(topic, message, stamp_ns)
    if outputs.mesh is not None:
        bag.write(topics.MESH, outputs.mesh, stamp_ns)
    bag.write(topics.STATE, outputs.state, stamp_ns)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack track", description=__doc__.splitlines()[0])
    parser.add_argument("input", help="input bag (directory or .mcap)")
    parser.add_argument("-o", "--output", required=True, help="output bag directory (must not exist)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="node parameter, as with --ros-args -p (repeatable)")
    arguments = parser.parse_args(argv)
    try:
        config = config_from_overrides(arguments.param)
        counts = track_bag(arguments.input, arguments.output, config,
                           progress=lambda c: print(f"\rframes: {c.frames}", end="", file=sys.stderr))
    except (BagError, ValueError) as error:
        print(f"\nfemtrack track: {error}", file=sys.stderr)
        return 1
    print("\n" + ", ".join(f"{key} {value}" for key, value in counts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
