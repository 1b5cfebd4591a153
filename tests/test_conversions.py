"""Known-answer tests of the message <-> array conversions (units, conventions, errors)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from femtrack.msg import Landmark, Landmarks
from femtrack_core.validation.simulate import rig_view
from femtrack_core.transform import SimilarityTransform
from femtrack_ros.conversions import (ConversionError, array_to_image, arrays_to_landmarks, calibration_to_view,
                                      camera_info_to_view, image_to_array, landmarks_to_arrays, msg_to_pose,
                                      ns_to_stamp, pose_to_msg, stamp_to_ns, view_to_calibration,
                                      view_to_camera_info)


@pytest.mark.parametrize("encoding, dtype", [("mono8", np.uint8), ("mono16", np.uint16), ("32FC1", np.float32)])
def test_image_round_trip(encoding, dtype):
    rng = np.random.default_rng(0)
    array = (rng.random((7, 5)) * 200).astype(dtype)
    message = array_to_image(array, encoding, Header())
    np.testing.assert_array_equal(image_to_array(message), array)


def test_image_with_padded_rows_and_big_endian():
    array = np.arange(12, dtype=np.uint16).reshape(3, 4)
    rows = np.zeros((3, 12), dtype=np.uint8)  # 8 bytes of pixels + 4 of padding per row
    rows[:, :8] = array.astype(">u2").view(np.uint8).reshape(3, 8)
    message = Image(height=3, width=4, encoding="mono16", is_bigendian=1, step=12)
    message.data = rows.tobytes()
    np.testing.assert_array_equal(image_to_array(message), array)


@pytest.mark.parametrize("change, match", [
    (dict(encoding="bgr8"), "encoding: expected one of"),
    (dict(step=3), "step: expected >= 4 bytes"),
    (dict(height=0), "height, width: expected a non-empty image"),
    (dict(height=3), "data: expected step \\* height = 12 bytes, got 8"),
])
def test_bad_images_raise(change, match):
    message = array_to_image(np.zeros((2, 4), np.uint8), "mono8", Header())
    for key, value in change.items():
        setattr(message, key, value)
    with pytest.raises(ConversionError, match=match):
        image_to_array(message)


def test_nan_float_image_raises():
    message = array_to_image(np.full((2, 2), np.nan, np.float32), "32FC1", Header())
    with pytest.raises(ConversionError, match="data: expected finite 32FC1 pixels"):
        image_to_array(message)


def test_calibration_round_trip_is_in_metres():
    view = rig_view(30.0, image_size=(320, 240), pixel_spacing_mm=0.5, centre=(10.0, 20.0, 30.0))
    message = view_to_calibration(view, Header(frame_id="world"))
    assert message.source.x == pytest.approx(view.source[0] / 1000.0)
    assert message.pixel_spacing_u == pytest.approx(0.0005)
    again = calibration_to_view(message)
    points = np.random.default_rng(1).uniform(-50, 50, (10, 3))
    np.testing.assert_allclose(again.project(points), view.project(points), atol=1e-9)


def test_singular_calibration_raises():
    message = view_to_calibration(rig_view(0.0), Header())
    message.detector_v = message.detector_u
    with pytest.raises(ConversionError, match="calibration: detector_u, detector_v: expected non-parallel axes"):
        calibration_to_view(message)
    message = view_to_calibration(rig_view(0.0), Header())
    message.source = message.detector_origin
    with pytest.raises(ConversionError, match="calibration: source: expected a point off the detector plane"):
        calibration_to_view(message)


def test_camera_info_mapping_projects_like_the_view():
    view = rig_view(45.0, image_size=(400, 300), pixel_spacing_mm=0.4)
    info = view_to_camera_info(view, Header(frame_id="world"))
    # P maps world metres to pixels.
    points = np.random.default_rng(2).uniform(-50, 50, (10, 3))
    homogeneous = np.column_stack([points / 1000.0, np.ones(10)]) @ np.reshape(info.p, (3, 4)).T
    np.testing.assert_allclose(homogeneous[:, :2] / homogeneous[:, 2:], view.project(points), atol=1e-6)
    again = camera_info_to_view(info, 0.0004)
    np.testing.assert_allclose(again.project(points), view.project(points), atol=1e-6)
    np.testing.assert_allclose(again.source, view.source, atol=1e-6)


def test_pose_round_trip_metres_and_quaternion_order():
    pose = SimilarityTransform(Rotation.from_euler("xyz", [10, 20, 30], degrees=True), [100.0, -20.0, 5.0], 1.02)
    message = pose_to_msg(pose)
    assert message.position.x == pytest.approx(0.1)
    np.testing.assert_allclose([message.orientation.x, message.orientation.y, message.orientation.z,
                                message.orientation.w], pose.as_quat())
    again = msg_to_pose(message, 1.02)
    np.testing.assert_allclose(again.as_matrix(), pose.as_matrix(), atol=1e-9)
    message.orientation.w = 5.0
    with pytest.raises(ConversionError, match="orientation: expected a unit quaternion"):
        msg_to_pose(message)


def test_landmarks_in_model_order_and_errors():
    names = ("a", "b", "c")
    message = arrays_to_landmarks(names[::-1], [[5, 6], [3, 4], [1, 2]], [[50, 60], [30, 40], [10, 20]], Header())
    pixels_a, pixels_b = landmarks_to_arrays(message, names)
    np.testing.assert_array_equal(pixels_a, [[1, 2], [3, 4], [5, 6]])
    np.testing.assert_array_equal(pixels_b, [[10, 20], [30, 40], [50, 60]])
    duplicated = Landmarks(landmarks=[Landmark(name="a"), Landmark(name="a")])
    with pytest.raises(ConversionError, match="landmarks\\[1\\].name: duplicated landmark 'a'"):
        landmarks_to_arrays(duplicated, names)
    # Landmarks not clicked are NaN rows; one hidden in a view has NaN u, v there.
    partial = landmarks_to_arrays(Landmarks(landmarks=[Landmark(name="a", u_b=float("nan"), v_b=float("nan"))]),
                                  names)
    np.testing.assert_array_equal(partial[0][0], [0, 0])
    assert np.isnan(partial[1]).all() and np.isnan(partial[0][1:]).all()
    hidden = Landmarks(landmarks=[Landmark(name="a", u_a=float("nan"), v_a=float("nan"), u_b=float("nan"),
                                           v_b=float("nan"))])
    with pytest.raises(ConversionError, match="not in both views"):
        landmarks_to_arrays(hidden, names)
    # A landmark clicked in neither view is left out of the message, so the round trip holds (femtrack import
    # of a clicks file naming 4 of the 7 landmarks was refused before).
    clicks_a, clicks_b = np.array([[1.0, 2.0], [np.nan, np.nan], [5, 6]]), np.array([[10.0, 20], [np.nan, np.nan],
                                                                                        [np.nan, np.nan]])
    some = arrays_to_landmarks(names, clicks_a, clicks_b, Header())
    assert [landmark.name for landmark in some.landmarks] == ["a", "c"]
    round_trip = landmarks_to_arrays(some, names)
    np.testing.assert_array_equal(round_trip[0], clicks_a)
    np.testing.assert_array_equal(round_trip[1], clicks_b)
    with pytest.raises(ConversionError, match="unknown landmark names \\['z'\\]"):
        landmarks_to_arrays(Landmarks(landmarks=[Landmark(name="z")]), names)
    nan = Landmarks(landmarks=[Landmark(name="a", u_a=float("nan"))])
    with pytest.raises(ConversionError, match="landmarks\\[0\\] \\('a'\\): expected finite"):
        landmarks_to_arrays(nan, names)


def test_stamps():
    assert stamp_to_ns(ns_to_stamp(1_700_000_000_123_456_789)) == 1_700_000_000_123_456_789
    with pytest.raises(ConversionError, match="stamp: expected a time >= 0 ns"):
        ns_to_stamp(-1)
