"""Each bad input of the README's "Failure modes": a clear error, and the next good frame is still served.

Most cases run at the :class:`FrameProcessor` / :class:`InputAssembler` level
(no DDS); one live check publishes a message of the wrong type on an image
topic; the offline commands run as subprocesses (exit code, one-line reason,
no traceback, no output bag left).
"""

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String

from _ros_env import domain_for, loopback_process_environment

from femtrack.msg import Landmark, TrackerState
from femtrack_core.ga import GAConfig
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_core.ssm import default_model
from femtrack_core.tracker import TrackerConfig
from femtrack_ros import topics
from femtrack_ros.bag import BagWriter
from femtrack_ros.conversions import (MAX_IMAGE_PIXELS, ConversionError, array_to_image, arrays_to_landmarks,
                                      image_to_array, ns_to_stamp, view_to_calibration)
from femtrack_ros.processing import FrameProcessor, InputAssembler
from femtrack_ros.tools.sequence_bag import START_NS, SequenceFrame, write_sequence_bag

BAD = TrackerState.STATUS_BAD_INPUT
WAITING = TrackerState.STATUS_WAITING_FOR_LANDMARKS
PERIOD_NS = 100_000_000
SLOP_NS = 10_000_000


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=2, image_size=(128, 128), pixel_spacing_mm=2.4, seed=3)


def fast_config():
    # A small GA and no shape fit: initialisation in about a second (the defaults are tested elsewhere);
    # waiting for the clicks (initialisation "auto" would find the femur itself: tests/test_global_search.py).
    return TrackerConfig(mode="default", ga=GAConfig(population_size=8, generations=3), optimise_shape=False,
                         initialisation="landmarks")


class Rig:
    """An InputAssembler + FrameProcessor fed with messages built from the simulated sequence."""

    def __init__(self, model, sequence, *, calibrate=True):
        self.model, self.sequence = model, sequence
        self.inputs = InputAssembler(SLOP_NS, 10)
        self.processor = FrameProcessor(model, fast_config(), publish_overlays=False)
        self.index = 0
        if calibrate:
            for view, geometry in enumerate(sequence.frames[0].views):
                self.inputs.add_calibration(view, view_to_calibration(geometry, Header(stamp=ns_to_stamp(0))))

    def images(self, stamp_ns, frame=0):
        return [array_to_image((image * 255).astype(np.uint8), "mono8",
                               Header(stamp=ns_to_stamp(stamp_ns), frame_id=name))
                for image, name in zip(self.sequence.frames[frame].images, ("view_a", "view_b"))]

    def landmarks(self, stamp_ns):
        return arrays_to_landmarks(self.model.landmark_names, self.sequence.landmarks_a, self.sequence.landmarks_b,
                                   Header(stamp=ns_to_stamp(stamp_ns)))

    def next_stamp(self):
        self.index += 1
        return START_NS + self.index * PERIOD_NS

    def feed(self, images):
        """Add both images; returns the states of the frames they complete."""
        frames = []
        for view, image in enumerate(images):
            frames += self.inputs.add_image(view, image, time.monotonic())
        return [self.processor.process(frame).state for frame in frames]

    def good_frame(self, frame=0):
        return self.feed(self.images(self.next_stamp(), frame))


@pytest.fixture
def rig(model, sequence):
    return Rig(model, sequence)


def assert_bad(states, *words):
    assert len(states) == 1, states
    assert states[0].status == BAD, (states[0].status, states[0].message)
    for word in words:
        assert word in states[0].message, (word, states[0].message)


def assert_served(rig, status=WAITING):
    states = rig.good_frame()
    assert [s.status for s in states] == [status], [s.message for s in states]


# ------------------------------------------------------------------- images
def test_unsupported_encoding(rig):
    images = rig.images(rig.next_stamp())
    images[0].encoding = "bgr8"
    assert_bad(rig.feed(images), "view_a/image", "encoding", "'bgr8'")
    assert_served(rig)


def test_image_size_not_matching_its_calibration(rig):
    images = rig.images(rig.next_stamp())
    header = images[1].header
    images[1] = array_to_image(np.zeros((100, 128), np.uint8), "mono8", header)
    assert_bad(rig.feed(images), "view_b/image", "size 128 x 100", "128 x 128")
    assert_served(rig)


@pytest.mark.parametrize("change, words", [
    (dict(step=64), ("step", "expected >= 128", "got 64")),
    (dict(data=b"\0" * 100), ("data", "expected step * height = 16384 bytes", "got 100")),
], ids=["step shorter than a row", "data length"])
def test_step_or_data_length_inconsistent(rig, change, words):
    images = rig.images(rig.next_stamp())
    for name, value in change.items():
        setattr(images[0], name, value)
    assert_bad(rig.feed(images), "view_a/image", *words)
    assert_served(rig)


def test_nan_float_pixels(rig):
    images = rig.images(rig.next_stamp())
    array = image_to_array(images[0]).astype(np.float32)
    array[3, 4] = np.nan
    images[0] = array_to_image(array, "32FC1", images[0].header)
    assert_bad(rig.feed(images), "view_a/image", "data", "NaN")
    assert_served(rig)


def test_huge_image_fails_on_the_size_check_before_allocating(rig):
    images = rig.images(rig.next_stamp())
    side = int(np.sqrt(MAX_IMAGE_PIXELS)) + 1
    huge = Image(header=images[0].header, height=side, width=side, encoding="mono8", step=side)
    huge.data = b"\0" * 16  # far less than height * step: the size check must come first
    images[0] = huge
    assert_bad(rig.feed(images), "view_a/image", "height, width", f"at most {MAX_IMAGE_PIXELS} pixels",
               f"{side} x {side}")
    assert_served(rig)


# -------------------------------------------------------------- calibration
def test_calibration_missing(model, sequence):
    rig = Rig(model, sequence, calibrate=False)
    geometry = sequence.frames[0].views[0]
    rig.inputs.add_calibration(0, view_to_calibration(geometry, Header()))  # view b never calibrated
    assert_bad(rig.good_frame(), "view_b/calibration", "no calibration received")
    rig.inputs.add_calibration(1, view_to_calibration(sequence.frames[0].views[1], Header()))
    assert_served(rig)


def _bad_calibrations(geometry):
    singular = view_to_calibration(geometry, Header())
    singular.detector_v = singular.detector_u  # parallel detector axes
    zero_axis = view_to_calibration(geometry, Header())
    zero_axis.detector_u.x = zero_axis.detector_u.y = zero_axis.detector_u.z = 0.0
    on_plane = view_to_calibration(geometry, Header())
    on_plane.source = on_plane.detector_origin  # the source in the detector plane
    nan_spacing = view_to_calibration(geometry, Header())
    nan_spacing.pixel_spacing_u = float("nan")
    return {
        "singular (parallel axes)": (singular, "detector_u, detector_v"),
        "singular (zero axis)": (zero_axis, "detector_u"),
        "source on the detector plane": (on_plane, "source"),
        "NaN pixel spacing": (nan_spacing, "pixel_spacing"),
    }


@pytest.mark.parametrize("case", ["singular (parallel axes)", "singular (zero axis)",
                                  "source on the detector plane", "NaN pixel spacing"])
def test_unusable_calibration_is_refused(model, sequence, case):
    rig = Rig(model, sequence, calibrate=False)
    rig.inputs.add_calibration(0, view_to_calibration(sequence.frames[0].views[0], Header()))
    message, field = _bad_calibrations(sequence.frames[1].views[1])[case]
    with pytest.raises(ConversionError, match="calibration") as raised:
        rig.inputs.add_calibration(1, message)
    assert field in str(raised.value)
    # The refused calibration is not used: the frame has none for view b.
    assert_bad(rig.good_frame(), "view_b/calibration", "no calibration received")
    rig.inputs.add_calibration(1, view_to_calibration(sequence.frames[0].views[1], Header()))
    assert_served(rig)


def test_unusable_calibration_keeps_the_previous_one(rig, sequence):
    message, _ = _bad_calibrations(sequence.frames[0].views[1])["source on the detector plane"]
    message.header.stamp = ns_to_stamp(START_NS)
    with pytest.raises(ConversionError):
        rig.inputs.add_calibration(1, message)
    assert_served(rig)


# ---------------------------------------------------------------- landmarks
def _landmark_cases(model, sequence, image_size):
    names = model.landmark_names
    cases = {}

    def make(edit):
        message = arrays_to_landmarks(names, sequence.landmarks_a, sequence.landmarks_b, Header())
        edit(message)
        return message

    cases["NaN"] = (make(lambda m: setattr(m.landmarks[2], "u_a", float("nan"))), ("landmarks[2]", "nan"))
    cases["outside the image"] = (make(lambda m: setattr(m.landmarks[1], "v_a", float(image_size[1] + 50))),
                                  (names[1], "outside the view_a image"))
    cases["duplicated"] = (make(lambda m: m.landmarks.append(Landmark(name=names[0], u_a=1.0, v_a=1.0,
                                                                      u_b=1.0, v_b=1.0))),
                           ("duplicated", repr(names[0])))
    cases["too few"] = (make(lambda m: m.landmarks.__delitem__(slice(3, None))), ("at least 4 landmarks",))
    cases["unknown name"] = (make(lambda m: setattr(m.landmarks[0], "name", "kneecap")), ("unknown", "kneecap"))

    def one_view(message):  # clicked in view a only: view b's coordinates NaN
        for landmark in message.landmarks:
            landmark.u_b = landmark.v_b = float("nan")
    cases["one view only"] = (make(one_view), ("3 of them in both views", "0 in both views"))
    return cases


@pytest.mark.parametrize("case", ["NaN", "outside the image", "duplicated", "too few", "unknown name",
                                  "one view only"])
def test_bad_landmarks_are_reported_once_then_waiting(model, sequence, rig, case):
    message, words = _landmark_cases(model, sequence, (128, 128))[case]
    message.header.stamp = ns_to_stamp(START_NS)
    rig.processor.set_landmarks(message)
    assert_bad(rig.good_frame(), "landmarks", *words)
    # Reported once for those clicks; the tracker keeps waiting for a valid set.
    assert_served(rig, WAITING)
    assert_served(rig, WAITING)


def test_after_bad_landmarks_a_valid_set_initialises(model, sequence, rig):
    message, _ = _landmark_cases(model, sequence, (128, 128))["NaN"]
    message.header.stamp = ns_to_stamp(START_NS)
    rig.processor.set_landmarks(message)
    assert_bad(rig.good_frame(), "landmarks")
    rig.processor.set_landmarks(rig.landmarks(START_NS + 1))
    # The valid set is applied (the tiny test GA may not converge: LOST is then the honest status).
    states = rig.good_frame()
    assert [s.status for s in states] in ([TrackerState.STATUS_INITIALISING], [TrackerState.STATUS_LOST]), \
        [s.message for s in states]
    assert rig.processor.tracker.pose is not None
    states = rig.good_frame(frame=1)
    assert [s.status for s in states] in ([TrackerState.STATUS_OK], [TrackerState.STATUS_LOST])


# -------------------------------------------------------------- pairing
def test_one_view_stopping_drops_and_counts_without_states(rig):
    counters = rig.inputs.synchroniser.counters
    for _ in range(15):  # view b stops: only view a's images arrive
        assert rig.feed(rig.images(rig.next_stamp())[:1]) == []
    assert rig.processor.counters.frames == 0  # no state for an image that never formed a frame
    assert counters.dropped_a >= 15 - 10  # beyond the queue size they are dropped and counted
    assert_served(rig)  # view b resumes: the next pair is tracked
    assert counters.dropped_a == 15 and counters.paired == 1


def test_stamps_out_of_order_are_dropped_and_counted(rig):
    assert_served(rig)
    counters = rig.inputs.synchroniser.counters
    old = START_NS + rig.index * PERIOD_NS - SLOP_NS // 2  # before the frame just paired, by less than the slop
    assert rig.feed(rig.images(old)) == []
    assert counters.out_of_order == 2 and counters.dropped_a == 1 and counters.dropped_b == 1
    assert_served(rig)


def test_a_replay_that_starts_again_is_a_new_sequence_tracked_from_its_landmarks(rig):
    # Before: stamps going back were "out of order" and every frame of a second
    # replay was dropped without a state. Now they start a new sequence.
    rig.processor.set_landmarks(rig.landmarks(START_NS + PERIOD_NS))
    first = [rig.good_frame()[0].status for _ in range(2)]
    assert first == [TrackerState.STATUS_INITIALISING, TrackerState.STATUS_OK]
    rig.index = 0  # the replay starts again: the same stamps
    again = [rig.good_frame()[0].status for _ in range(2)]
    assert again == first  # re-initialised from the same landmarks at their stamp
    assert rig.processor.counters.sequences == 1 and rig.inputs.synchroniser.counters.out_of_order == 0


def test_stamps_farther_apart_than_slop_are_dropped_and_counted(rig):
    counters = rig.inputs.synchroniser.counters
    stamp = rig.next_stamp()
    image_a, _ = rig.images(stamp)
    _, image_b = rig.images(stamp + 3 * SLOP_NS)
    assert rig.feed([image_a, image_b]) == []
    assert counters.dropped_a == 1 and counters.paired == 0
    assert rig.processor.counters.frames == 0
    assert_served(rig)
    assert counters.paired == 1


# ---------------------------------------------------------- wrong type (live)
def node_calibration_qos():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def test_wrong_message_type_on_an_image_topic_does_not_stop_the_node(model, sequence):
    domain = domain_for("test_bad_input")
    with loopback_process_environment(domain):
        from femtrack_ros.node import FemtrackNode
        # The wrong-type publisher needs a DDS participant of its own (Fast DDS refuses two types on one
        # topic within a participant): its own context. The node and the good publisher share the other.
        contexts = [rclpy.Context(), rclpy.Context()]
        for context in contexts:
            rclpy.init(context=context)
        nodes, executors = [], []
        try:
            node = FemtrackNode(context=contexts[0], parameter_overrides=[
                rclpy.parameter.Parameter("autostart", value=False),
                rclpy.parameter.Parameter("image_qos", value="reliable"),
                rclpy.parameter.Parameter("initialisation", value="landmarks"),
                rclpy.parameter.Parameter("publish_overlays", value=False)])
            nodes.append(node)
            node.trigger_configure()
            node.trigger_activate()
            # In the node's namespace: the relative topic names resolve as the node's do.
            helper = rclpy.create_node("test_good_publisher", namespace=topics.DEFAULT_NAMESPACE,
                                       context=contexts[0])
            intruder = rclpy.create_node("test_wrong_type_publisher", namespace=topics.DEFAULT_NAMESPACE,
                                         context=contexts[1])
            nodes += [helper, intruder]
            states = []
            helper.create_subscription(TrackerState, topics.STATE, states.append, topics.OUTPUT_QOS)
            wrong = intruder.create_publisher(String, topics.IMAGE_A, topics.RELIABLE_IMAGE_QOS)
            images = (helper.create_publisher(Image, topics.IMAGE_A, topics.RELIABLE_IMAGE_QOS),
                      helper.create_publisher(Image, topics.IMAGE_B, topics.RELIABLE_IMAGE_QOS))
            calibrations = (helper.create_publisher(type(view_to_calibration(sequence.frames[0].views[0], Header())),
                                                    topics.CALIBRATION_A, node_calibration_qos()),
                            helper.create_publisher(type(view_to_calibration(sequence.frames[0].views[0], Header())),
                                                    topics.CALIBRATION_B, node_calibration_qos()))
            for context, members in zip(contexts, ((node, helper), (intruder,))):
                executor = SingleThreadedExecutor(context=context)
                for member in members:
                    executor.add_node(member)
                executors.append(executor)

            def spin_until(condition, timeout_s):
                deadline = time.monotonic() + timeout_s
                while not condition() and time.monotonic() < deadline:
                    for executor in executors:
                        executor.spin_once(timeout_sec=0.02)
                return condition()

            assert spin_until(lambda: all(p.get_subscription_count() >= 1 for p in (*images, *calibrations)), 30.0)
            # The intruder sees the node's Image subscription on the topic, but DDS does not match the types.
            assert spin_until(lambda: intruder.count_subscribers(topics.IMAGE_A) >= 1, 10.0)
            for _ in range(5):
                wrong.publish(String(data="not an image"))
                spin_until(lambda: False, 0.05)
            assert wrong.get_subscription_count() == 0
            for publisher, geometry in zip(calibrations, sequence.frames[0].views):
                publisher.publish(view_to_calibration(geometry, Header(stamp=ns_to_stamp(0))))
            spin_until(lambda: False, 0.5)
            for publisher, image in zip(images, Rig(model, sequence, calibrate=False).images(START_NS)):
                publisher.publish(image)
            assert spin_until(lambda: states, 30.0), "no state for the good frame after the wrong-type messages"
            assert [s.status for s in states] == [WAITING], [s.message for s in states]
        finally:
            for executor in executors:
                executor.shutdown()
            for member in reversed(nodes):
                member.destroy_node()
            for context in contexts:
                rclpy.shutdown(context=context)


# ------------------------------------------------------------------ offline
@pytest.fixture(scope="module")
def input_bag(model, sequence, tmp_path_factory):
    frames = [SequenceFrame(START_NS + i * PERIOD_NS, tuple((image * 255).astype(np.uint8) for image in f.images),
                            None) for i, f in enumerate(sequence.frames)]
    path = tmp_path_factory.mktemp("bags") / "input"
    write_sequence_bag(path, sequence.frames[0].views, frames, model.landmark_names,
                       sequence.landmarks_a, sequence.landmarks_b)
    return path


def _truncated(source, target):
    shutil.copytree(source, target)
    mcap = next(target.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 2 // 3])


def _corrupt(source, target):
    shutil.copytree(source, target)
    mcap = next(target.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes((b ^ 0xFF) for b in data[middle:middle + 64])  # CRCs no longer match
    mcap.write_bytes(bytes(data))


def _non_mcap(source, target):
    shutil.copytree(source, target)
    next(target.glob("*.mcap")).write_bytes(b"PK\x03\x04 this is a zip file, not MCAP" * 100)


def _plain_text_file(source, target):
    target.write_text("not a bag at all\n")


def _corrupt_summary(source, target):
    shutil.copytree(source, target)
    mcap = next(target.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    end = len(data) - 8 - 29  # before the footer record and the closing magic: inside the summary
    data[end - 64:end] = bytes((b ^ 0xFF) for b in data[end - 64:end])
    mcap.write_bytes(bytes(data))


def _copy(source, target, *, skip=(), retype=None):
    """Copy a bag, leaving out topics containing a word of ``skip``; ``retype``: topic -> (type, writer hook)."""
    from femtrack_ros.bag import BagReader
    reader = BagReader(source)
    retype = retype or {}
    with BagWriter(target) as bag:
        for name, info in reader.topics().items():
            if any(word in name for word in skip):
                continue
            if name in retype:
                bag.add_topic(name, retype[name][0], info.offered_qos, type_hash="")
            else:
                bag.add_topic(name, info.type_name, info.offered_qos)
        for message in reader.messages():
            if any(word in message.topic for word in skip):
                continue
            data = retype[message.topic][1](message.data) if message.topic in retype else message.data
            bag.write(message.topic, data, message.log_time_ns)


def _unknown_schema(source, target):
    import femtrack_ros.bag.writer as bag_module
    original = bag_module.message_definition
    with pytest.MonkeyPatch.context() as patch:  # let the writer store a type that is not installed
        patch.setattr(bag_module, "message_definition",
                      lambda name: original("sensor_msgs/msg/Image" if name.startswith("nosuch_msgs") else name))
        _copy(source, target, retype={topics.resolve(topics.IMAGE_A): ("nosuch_msgs/msg/Image", lambda data: data)})


def _without_calibration(source, target):
    _copy(source, target, skip=("calibration",))


def _calibration_topics_empty(source, target):
    from femtrack_ros.bag import BagReader
    reader = BagReader(source)
    with BagWriter(target) as bag:
        for name, info in reader.topics().items():
            bag.add_topic(name, info.type_name, info.offered_qos)  # declared, but no calibration message
        for message in reader.messages():
            if "calibration" not in message.topic:
                bag.write(message.topic, message.data, message.log_time_ns)


def _wrong_type_on_image_topic(source, target):
    from rclpy.serialization import serialize_message
    _copy(source, target, retype={topics.resolve(topics.IMAGE_A): ("std_msgs/msg/String",
                                                   lambda data: serialize_message(String(data="not an image")))})


BROKEN = {"truncated": _truncated, "corrupt": _corrupt, "corrupt summary": _corrupt_summary, "non-MCAP": _non_mcap,
          "plain file": _plain_text_file, "unknown schema": _unknown_schema,
          "without calibration": _without_calibration, "calibration topics empty": _calibration_topics_empty,
          "wrong type on an image topic": _wrong_type_on_image_topic}


def _run(*arguments):
    return subprocess.run([sys.executable, "-m", "femtrack_ros.cli", *arguments], capture_output=True, text=True,
                          timeout=120)


def _assert_one_line_failure(result):
    assert result.returncode != 0, result.stdout
    assert "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr


@pytest.mark.parametrize("case", list(BROKEN))
def test_offline_track_refuses_a_broken_bag(input_bag, tmp_path, case):
    broken = tmp_path / "broken"
    BROKEN[case](input_bag, broken)
    output = tmp_path / "out"
    result = _run("track", str(broken), "-o", str(output))
    _assert_one_line_failure(result)
    assert not output.exists() and not list(tmp_path.glob("out*"))


@pytest.mark.parametrize("case", ["truncated", "corrupt summary", "non-MCAP", "plain file"])
def test_bag_info_refuses_a_broken_bag(input_bag, tmp_path, case):
    # (bag info reads the summary only: corruption inside a chunk is found by track / play, above.)
    broken = tmp_path / "broken"
    BROKEN[case](input_bag, broken)
    _assert_one_line_failure(_run("bag", "info", str(broken)))


def test_bag_info_lists_an_unknown_schema(input_bag, tmp_path):
    # Like ros2 bag info: a type that is not installed is listed, not refused (track refuses it, above).
    broken = tmp_path / "broken"
    _unknown_schema(input_bag, broken)
    result = _run("bag", "info", str(broken))
    assert result.returncode == 0 and "nosuch_msgs/msg/Image" in result.stdout, result.stderr
