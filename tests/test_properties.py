"""Property-based tests (hypothesis): geometry and conversions round-trip, the synchroniser keeps
its promises, and random garbage never crashes our decoders with anything but our own errors."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from femtrack.msg import Landmark, Landmarks, XRayCalibration
from femtrack_core.validation.simulate import rig_view
from femtrack_core.transform import SimilarityTransform
from femtrack_ros.bag import MCAP_MAGIC, BagError, BagReader, BagWriter
from femtrack_ros.conversions import (IMAGE_ENCODINGS, ConversionError, calibration_to_view, camera_info_to_view,
                                      image_to_array, landmarks_to_arrays, msg_to_pose, ns_to_stamp, pose_to_msg,
                                      stamp_to_ns, view_to_calibration, view_to_camera_info)
from femtrack_ros.sync import PairSynchroniser

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------- geometries
@st.composite
def views(draw):
    """A random rig view: any angle, distances, pixel pitch, image size and isocentre."""
    size = (draw(st.integers(16, 2048)), draw(st.integers(16, 2048)))
    return rig_view(draw(st.floats(-180.0, 180.0)),
                    source_distance_mm=draw(st.floats(100.0, 2000.0)),
                    detector_distance_mm=draw(st.floats(50.0, 1500.0)),
                    image_size=size, pixel_spacing_mm=draw(st.floats(0.05, 3.0)),
                    centre=draw(st.tuples(*[st.floats(-500.0, 500.0)] * 3)))


@st.composite
def tilted_views(draw):
    """A rig view then rotated arbitrarily about a random centre (detectors not parallel to z)."""
    view = draw(views())
    rotation = Rotation.from_rotvec(draw(st.tuples(*[st.floats(-3.0, 3.0)] * 3)))
    return view.transformed(rotation.as_matrix(), centre=draw(st.tuples(*[st.floats(-200.0, 200.0)] * 3)))


@FAST
@given(view=tilted_views(), seed=st.integers(0, 2 ** 32 - 1))
def test_project_then_back_project_hits_the_points(view, seed):
    rng = np.random.default_rng(seed)
    pixels = rng.uniform(-0.5, 1.0, (20, 2)) * np.array(view.image_size)
    rays = view.back_project(pixels)
    distances = rng.uniform(1.0, 3.0, 20) * view.source_to_detector_distance
    points = rays.point_at(distances)
    np.testing.assert_allclose(view.project(points), pixels, atol=1e-6 * max(view.image_size))
    np.testing.assert_allclose(rays.distance_to(points), 0.0, atol=1e-6 * view.source_to_detector_distance)
    # Each ray ends on the detector at its pixel.
    np.testing.assert_allclose(view.project(view.pixels_to_world(pixels)), pixels, atol=1e-6 * max(view.image_size))


@FAST
@given(view=tilted_views(), stamp=st.integers(0, 2 ** 62))
def test_view_calibration_message_round_trip(view, stamp):
    message = view_to_calibration(view, Header(stamp=ns_to_stamp(stamp), frame_id="world"))
    back = calibration_to_view(message)
    scale = np.linalg.norm(view.source - view.detector_origin) + 1.0
    np.testing.assert_allclose(back.source, view.source, atol=1e-9 * scale)
    np.testing.assert_allclose(back.detector_origin, view.detector_origin, atol=1e-9 * scale)
    np.testing.assert_allclose(back.detector_u, view.detector_u, atol=1e-12)
    np.testing.assert_allclose(back.detector_v, view.detector_v, atol=1e-12)
    np.testing.assert_allclose(back.pixel_spacing, view.pixel_spacing, rtol=1e-12)
    assert back.image_size == view.image_size and stamp_to_ns(message.header.stamp) == stamp


@FAST
@given(view=tilted_views())
def test_view_camera_info_round_trip_keeps_the_projection(view):
    back = camera_info_to_view(view_to_camera_info(view, Header()), float(view.pixel_spacing[0]) / 1000.0)
    points = view.back_project(np.array([[0.0, 0.0], view.image_size, [view.image_size[0] / 2, 3.0]])).point_at(
        view.source_to_detector_distance * 0.6)
    np.testing.assert_allclose(back.project(points), view.project(points), atol=1e-5 * max(view.image_size))
    assert back.image_size == view.image_size


quaternions = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: 0.1 < np.linalg.norm(q))


@FAST
@given(quaternion=quaternions, translation=st.tuples(*[st.floats(-5000.0, 5000.0)] * 3),
       scale=st.floats(0.5, 2.0))
def test_pose_message_round_trip(quaternion, translation, scale):
    pose = SimilarityTransform(Rotation.from_quat(quaternion), np.array(translation), scale)
    message = pose_to_msg(pose)
    assert math.isclose(np.linalg.norm([message.orientation.x, message.orientation.y, message.orientation.z,
                                        message.orientation.w]), 1.0, rel_tol=1e-9)
    back = msg_to_pose(message, scale)
    np.testing.assert_allclose(back.translation, pose.translation, atol=1e-9 * 5000)
    np.testing.assert_allclose(back.rotation.as_matrix(), pose.rotation.as_matrix(), atol=1e-9)
    points = np.array([[10.0, -20.0, 30.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(back.apply(points), pose.apply(points), atol=1e-6)


# ------------------------------------------------------------- synchroniser
MS = 1_000_000


@st.composite
def stamp_streams(draw):
    """Interleaved arrivals of two views: jittered, with gaps, repeats and stamps going backwards."""
    events = []
    stamp = 0
    for _ in range(draw(st.integers(0, 80))):
        stamp += draw(st.integers(0, 40)) * MS
        for stream in draw(st.permutations([0, 1])):
            if draw(st.integers(0, 9)) == 0:
                continue  # this view's image is missing
            jitter = draw(st.integers(-15, 15)) * MS
            if draw(st.integers(0, 19)) == 0:
                jitter -= draw(st.integers(0, 200)) * MS  # late / out of order
            events.append((stream, max(0, stamp + jitter)))
    return events


@settings(max_examples=150, deadline=None)
@given(events=stamp_streams(), slop_ms=st.integers(0, 20), queue_size=st.integers(1, 12))
def test_synchroniser_pairs_within_slop_in_order_and_accounts_for_every_message(events, slop_ms, queue_size):
    synchroniser = PairSynchroniser(slop_ms * MS, queue_size)
    pairs = []
    for index, (stream, stamp) in enumerate(events):
        pairs += synchroniser.add(stream, stamp, (stream, stamp, index))
    used = set()
    for stamp, message_a, message_b, _ in pairs:
        assert message_a[0] == 0 and message_b[0] == 1
        assert stamp == message_a[1]
        assert abs(message_a[1] - message_b[1]) <= slop_ms * MS  # never farther apart than slop
        assert message_a[2] not in used and message_b[2] not in used  # each message in at most one pair
        used.update((message_a[2], message_b[2]))
    sequences = [pair.sequence for pair in pairs]
    assert sequences == sorted(sequences)  # a stamp going back by more than the slop starts a new one
    for sequence in set(sequences):
        for key in (1, 2):  # never out of order within a sequence, in either view
            stamps = [pair[key][1] for pair in pairs if pair.sequence == sequence]
            assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    counters = synchroniser.counters
    pending = synchroniser.pending()
    assert counters.paired == len(pairs)
    assert counters.received_a == counters.paired + counters.dropped_a + pending[0]
    assert counters.received_b == counters.paired + counters.dropped_b + pending[1]
    assert max(pending) <= queue_size


# ------------------------------------------------------------ garbage input
encodings = st.one_of(st.sampled_from(sorted(IMAGE_ENCODINGS) + ["rgb8", "bgr8", "16UC1", "64FC1", ""]),
                      st.text(max_size=12))
uint32 = st.integers(0, 2 ** 32 - 1)


@st.composite
def images(draw):
    message = Image(height=draw(st.one_of(st.integers(0, 64), uint32)),
                    width=draw(st.one_of(st.integers(0, 64), uint32)),
                    step=draw(st.one_of(st.integers(0, 256), uint32)),
                    encoding=draw(encodings), is_bigendian=draw(st.integers(0, 255)))
    if draw(st.booleans()) and message.height * message.step <= 1 << 16:
        size = message.height * message.step  # the right length: the pixels themselves are garbage
    else:
        size = draw(st.integers(0, 4096))
    message.data = draw(st.binary(min_size=size, max_size=size))
    return message


@settings(max_examples=300, deadline=None)
@given(message=images())
def test_image_decoder_raises_only_conversion_errors(message):
    try:
        array = image_to_array(message)
    except ConversionError:
        return
    assert array.shape == (message.height, message.width)
    assert array.dtype == IMAGE_ENCODINGS[message.encoding].newbyteorder("=")
    if array.dtype.kind == "f":
        assert np.all(np.isfinite(array))


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # overflow on huge coordinates: refused all the same
@FAST
@given(values=st.lists(any_float, min_size=14, max_size=14), size=st.tuples(uint32, uint32))
def test_calibration_decoder_raises_only_conversion_errors(values, size):
    message = XRayCalibration(width=size[0], height=size[1])
    fields = (message.source, message.detector_origin, message.detector_u, message.detector_v)
    for index, vector in enumerate(fields):
        for axis, name in enumerate(("x", "y", "z")):
            setattr(vector, name, values[3 * index + axis])
    message.pixel_spacing_u, message.pixel_spacing_v = values[12], values[13]
    try:
        calibration_to_view(message)
    except ConversionError:
        pass


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@FAST
@given(p=st.lists(any_float, min_size=12, max_size=12), size=st.tuples(uint32, uint32),
       spacing=any_float)
def test_camera_info_decoder_raises_only_conversion_errors(p, size, spacing):
    message = CameraInfo(width=size[0], height=size[1], p=p)
    try:
        camera_info_to_view(message, spacing)
    except ConversionError:
        pass


@FAST
@given(entries=st.lists(st.tuples(st.sampled_from(["a", "b", "c", "", "kneecap"]), st.lists(any_float, min_size=4,
                                                                                             max_size=4)),
                        max_size=8))
def test_landmark_decoder_raises_only_conversion_errors(entries):
    message = Landmarks(landmarks=[Landmark(name=name, u_a=v[0], v_a=v[1], u_b=v[2], v_b=v[3])
                                   for name, v in entries])
    try:
        pixels_a, pixels_b = landmarks_to_arrays(message, ["a", "b", "c"])
    except ConversionError:
        return
    assert pixels_a.shape == pixels_b.shape == (3, 2)
    # Each row is a click (finite) or NaN (not clicked in that view); every named landmark is in a view.
    for pixels in (pixels_a, pixels_b):
        assert np.all(np.isfinite(pixels) | np.isnan(pixels).all(axis=1, keepdims=True))
    named = {name for name, _ in entries}
    for index, name in enumerate(["a", "b", "c"]):
        assert (name in named) == bool(np.isfinite(pixels_a[index, 0]) or np.isfinite(pixels_b[index, 0]))


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    """A real small bag (two topics, a few chunks) whose bytes the garbage tests mutate."""
    from std_msgs.msg import String
    path = tmp_path_factory.mktemp("bags") / "small"
    with BagWriter(path, chunk_size=256) as bag:
        bag.add_topic("/a", "std_msgs/msg/String")
        bag.add_topic("/b", "sensor_msgs/msg/Image")
        for index in range(20):
            bag.write("/a", String(data=f"message {index}"), 1_000 + index)
            bag.write("/b", Image(height=1, width=2, step=2, encoding="mono8", data=[index, 1]), 1_000 + index)
    return next(path.glob("*.mcap")).read_bytes()


def _read_everything(path, recover):
    reader = BagReader(path, recover=recover)
    reader.info()
    for message in reader.messages():
        reader.deserialize(message)


def _only_bag_errors(tmp_path_factory, data, recover):
    path = tmp_path_factory.mktemp("garbage") / "garbage.mcap"
    path.write_bytes(data)
    try:
        _read_everything(path, recover)
    except BagError:
        pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2048), magic=st.booleans(), recover=st.booleans())
def test_bag_reader_on_random_bytes_raises_only_bag_errors(tmp_path_factory, data, magic, recover):
    _only_bag_errors(tmp_path_factory, (MCAP_MAGIC if magic else b"") + data, recover)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), recover=st.booleans())
def test_bag_reader_on_a_damaged_bag_raises_only_bag_errors(tmp_path_factory, small_bag, data, recover):
    damaged = bytearray(small_bag)
    for _ in range(data.draw(st.integers(1, 8))):
        position = data.draw(st.integers(0, len(damaged) - 1))
        damaged[position] = data.draw(st.integers(0, 255))
    cut = data.draw(st.one_of(st.none(), st.integers(0, len(damaged))))
    if cut is not None:
        damaged = damaged[:cut]
    assume(bytes(damaged) != small_bag)
    _only_bag_errors(tmp_path_factory, bytes(damaged), recover)


def test_bag_reader_on_a_bag_whose_chunk_offset_is_damaged(tmp_path_factory, small_bag):
    # Found by the test above: a damaged chunk offset makes the mcap library seek before the file's
    # start (OSError, EINVAL), which reached the caller instead of a BagError.
    damaged = bytearray(small_bag)
    damaged[12070] = 1
    for recover in (False, True):
        _only_bag_errors(tmp_path_factory, bytes(damaged), recover)
