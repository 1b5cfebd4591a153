"""``femtrack track INPUT -o OUTPUT``: track a bag offline, without DDS.

Reads the node's input topics from INPUT in log-time order, pairs and tracks
them exactly as the live node does (:class:`~femtrack_ros.processing.InputAssembler`
and :class:`~femtrack_ros.processing.FrameProcessor`, same parameters, same
seed), and writes the node's output topics to the new bag OUTPUT, each at its
frame's stamp. Topics other than the inputs (e.g. the ground truth) are
copied unchanged, the inputs too with ``--with-inputs`` (then OUTPUT alone
shows the images under the overlays in Foxglove), so OUTPUT holds everything
needed to evaluate the run.

Exit status 0 when at least one frame got a pose; 1 when none did (the output
bag is kept, and the reason printed), or on bad input or parameters; 130 when
interrupted (Ctrl-C, SIGTERM, SIGHUP: no output is left behind).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from femtrack.msg import TrackerState
from femtrack_ros import topics
from femtrack_ros.bag import BagError, BagReader, BagWriter
from femtrack_ros.conversions import ConversionError
from femtrack_ros.parameters import NodeConfig, ParameterError, config_from_overrides
from femtrack_ros.processing import FrameOutputs, FrameProcessor, InputAssembler

#: FrameOutputs field -> the node's output topic(s) (relative names), type and QoS, in the order written per frame.
OUTPUT_TOPICS = {
    "pose": (topics.POSE, "geometry_msgs/msg/PoseStamped", topics.OUTPUT_QOS),
    "pose_with_covariance": (topics.POSE_WITH_COVARIANCE, "geometry_msgs/msg/PoseWithCovarianceStamped",
                             topics.OUTPUT_QOS),
    "pose_anatomical": (topics.POSE_ANATOMICAL, "geometry_msgs/msg/PoseStamped", topics.OUTPUT_QOS),
    "transforms": (topics.TF, "tf2_msgs/msg/TFMessage", topics.TF_QOS),
    "mesh": (topics.MESH, "visualization_msgs/msg/Marker", topics.MESH_QOS),
    "silhouettes": ((topics.SILHOUETTE_A, topics.SILHOUETTE_B), "femtrack/msg/Silhouette", topics.OUTPUT_QOS),
    "overlays": ((topics.OVERLAY_A, topics.OVERLAY_B), "sensor_msgs/msg/Image", topics.OUTPUT_QOS),
    "state": (topics.STATE, "femtrack/msg/TrackerState", topics.OUTPUT_QOS),
}
_POSED = (TrackerState.STATUS_OK, TrackerState.STATUS_INITIALISING)


class _Interrupted(BaseException):
    """SIGTERM or SIGHUP: stop as on Ctrl-C.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way (the bag
    reader's deserialisation guard, say) turns the signal into an ordinary error.
    """


def track_bag(input_path, output_path, config: NodeConfig, *, progress=None, with_inputs: bool = False,
              namespace: str = topics.DEFAULT_NAMESPACE) -> dict:
    """Track INPUT into OUTPUT; returns counts of frames by status.

    Parameters
    ----------
    input_path, output_path : str or Path
    config : NodeConfig
    progress : callable, optional
        Called with the processor's counters after each frame.
    with_inputs : bool
        Copy the input topics (images, calibrations, landmarks, initial poses) too.
    namespace : str
        Namespace of the input and output topics (the node's, ``/femtrack`` by default).

    Returns
    -------
    dict
        ``frames``, ``ok``, ``initialising``, ``lost``, ``bad_input``,
        ``waiting``, ``sequences``, ``unpaired_a``, ``unpaired_b``, and
        ``no_pose_reason``: the message of the last frame without a pose ("" if none).

    Raises
    ------
    BagError
        If INPUT cannot be read or lacks the image or calibration topics.
    """
    def name(relative: str) -> str:
        return topics.resolve(relative, namespace)

    images = {name(topics.IMAGE_A): 0, name(topics.IMAGE_B): 1}
    calibrations = {name(topics.CALIBRATION_A): 0, name(topics.CALIBRATION_B): 1}
    landmarks, initial_pose = name(topics.LANDMARKS), name(topics.INITIAL_POSE)
    reader = BagReader(input_path)
    available = reader.topics()
    missing = [topic for topic in (*images, *calibrations) if topic not in available]
    if missing:
        raise BagError(f"{input_path}: missing input topic(s) {', '.join(missing)}")
    counts = {topic.name: topic.message_count for topic in reader.info().topics}
    empty = [topic for topic in (*images, *calibrations) if counts.get(topic, 0) == 0]
    if empty:
        raise BagError(f"{input_path}: no messages on input topic(s) {', '.join(empty)}")
    # A message of another type on an input topic is refused here, not met as an AttributeError later.
    calibration_type = ("femtrack/msg/XRayCalibration" if config.calibration_type == "xray"
                        else "sensor_msgs/msg/CameraInfo")
    expected = {**dict.fromkeys(images, "sensor_msgs/msg/Image"), **dict.fromkeys(calibrations, calibration_type),
                landmarks: "femtrack/msg/Landmarks", initial_pose: "geometry_msgs/msg/PoseWithCovarianceStamped"}
    for topic, type_name in expected.items():
        if topic in available and available[topic].type_name != type_name:
            raise BagError(f"{input_path}: topic {topic} has type {available[topic].type_name}, expected {type_name}")
    processor = FrameProcessor.from_config(config)
    inputs = InputAssembler.from_config(config)
    outputs = {key: tuple(map(name, relative)) if isinstance(relative, tuple) else name(relative)
               for key, (relative, _, _) in OUTPUT_TOPICS.items()
               if key != "pose_anatomical" or processor.has_anatomy}
    bag, reason = None, ""
    try:
        bag = BagWriter(output_path)
        for key, topic_names in outputs.items():
            _, type_name, qos = OUTPUT_TOPICS[key]
            for topic in topic_names if isinstance(topic_names, tuple) else (topic_names,):
                bag.add_topic(topic, type_name, qos)
        for topic, info in available.items():
            if topic not in expected or with_inputs:
                bag.add_topic(topic, info.type_name, info.offered_qos)
        for message in reader.messages():
            if message.topic not in expected or with_inputs:
                bag.write(message.topic, message.data, message.log_time_ns)
            if message.topic not in expected:
                continue
            decoded = reader.deserialize(message)
            if message.topic in calibrations:
                try:
                    inputs.add_calibration(calibrations[message.topic], decoded)
                except ConversionError as error:
                    print(f"femtrack track: {message.topic}: {error}", file=sys.stderr)
            elif message.topic == landmarks:
                processor.set_landmarks(decoded)
            elif message.topic == initial_pose:
                processor.set_initial_pose(decoded)
            elif message.topic in images:
                for frame in inputs.add_image(images[message.topic], decoded, time.monotonic()):
                    result = processor.process(frame)
                    _write(bag, outputs, result, frame.stamp_ns)
                    if result.state.status not in _POSED:
                        reason = result.state.message
                    if progress is not None:
                        progress(processor.counters)
        bag.close()
    except BaseException:
        if bag is not None:
            bag.discard()  # no half-written output left looking valid, or blocking the next run
        raise
    counters = processor.counters
    return {"frames": counters.frames, "ok": counters.ok, "initialising": counters.initialising,
            "lost": counters.lost, "bad_input": counters.bad_input, "waiting": counters.waiting,
            "sequences": counters.sequences, "unpaired_a": inputs.synchroniser.counters.dropped_a,
            "unpaired_b": inputs.synchroniser.counters.dropped_b, "no_pose_reason": reason}


def _write(bag: BagWriter, outputs: dict, result: FrameOutputs, stamp_ns: int) -> None:
    for key, topic_names in outputs.items():
        value = getattr(result, key)
        if isinstance(topic_names, tuple):
            for topic, message in zip(topic_names, value):
                bag.write(topic, message, stamp_ns)
        elif value is not None:
            bag.write(topic_names, value, stamp_ns)


def _raise_interrupted(signal_number, frame):
    raise _Interrupted(signal.Signals(signal_number).name)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack track", description=__doc__.splitlines()[0])
    parser.add_argument("input", help="input bag (directory or .mcap)")
    parser.add_argument("-o", "--output", required=True, help="output bag directory (must not exist)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="node parameter, as with --ros-args -p (repeatable; after the params files)")
    parser.add_argument("--params-file", action="append", default=[], metavar="FILE",
                        help="ROS params file, as with --ros-args --params-file (repeatable)")
    parser.add_argument("--namespace", default=topics.DEFAULT_NAMESPACE,
                        help=f"namespace of the bag's node topics (default {topics.DEFAULT_NAMESPACE})")
    parser.add_argument("--with-inputs", action="store_true",
                        help="copy the images, calibrations and landmarks into OUTPUT too (one file to review)")
    arguments = parser.parse_args(argv)
    # Also when a shell started it in the background with SIGINT ignored (as bag record does).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for signal_number in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signal_number, _raise_interrupted)
    try:
        config = config_from_overrides(arguments.param, arguments.params_file, arguments.namespace)
        counts = track_bag(arguments.input, arguments.output, config, with_inputs=arguments.with_inputs,
                           namespace=arguments.namespace,
                           progress=lambda c: print(f"\rframes: {c.frames}", end="", file=sys.stderr))
    except (BagError, ParameterError, ValueError) as error:
        print(f"\nfemtrack track: {error}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, _Interrupted):
        print(f"\nfemtrack track: interrupted; no output written to {arguments.output}", file=sys.stderr)
        return 130
    reason = counts.pop("no_pose_reason")
    print("\n" + ", ".join(f"{key} {value}" for key, value in counts.items()))
    if counts["ok"] + counts["initialising"] == 0:
        why = reason or "no image pair formed (stamps of the two views farther apart than sync_slop?)"
        print(f"femtrack track: no frame got a pose: {why} (the states are in {arguments.output})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
