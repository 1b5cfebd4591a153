"""The femtrack custom messages (msg_defs/msg, built into ``femtrack.msg``) and the
split between the ROS-free core and the rclpy layer."""

import subprocess
import sys

import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
from rclpy import serialization as rclpy_serialization
from std_msgs.msg import Header

# Built by tools/setup_venv.sh (or colcon): no skip, a missing build must fail.
from femtrack.msg import (
    Landmark,
    Landmarks,
    Silhouette,
    TrackerState,
    XRayCalibration,
)

FIELDS = {
    XRayCalibration: {
        "header": "std_msgs/Header",
        "source": "geometry_msgs/Point",
        "detector_origin": "geometry_msgs/Point",
        "detector_u": "geometry_msgs/Vector3",
        "detector_v": "geometry_msgs/Vector3",
        "pixel_spacing_u": "double",
        "pixel_spacing_v": "double",
        "width": "uint32",
        "height": "uint32",
    },
    Landmark: {"name": "string", "u_a": "double", "v_a": "double", "u_b": "double", "v_b": "double"},
    Landmarks: {"header": "std_msgs/Header", "landmarks": "sequence<femtrack/Landmark>"},
    Silhouette: {
        "header": "std_msgs/Header",
        "view": "string",
        "silhouette_u": "sequence<float>",
        "silhouette_v": "sequence<float>",
        "contour_u": "sequence<float>",
        "contour_v": "sequence<float>",
    },
    TrackerState: {
        "header": "std_msgs/Header",
        "status": "uint8",
        "message": "string",
        "frame_index": "uint64",
        "pose": "geometry_msgs/Pose",
        "scale": "double",
        "shape_weights": "sequence<double>",
        "cost": "double",
        "generations": "uint32",
        "cost_evaluations": "uint32",
        "latency": "double",
        "covariance": "double[36]",
        "landmark_names": "sequence<string>",
        "landmark_ray_gaps": "sequence<double>",
        "landmark_residuals": "sequence<double>",
        "landmark_rms": "double",
        "initialisation_stamp": "builtin_interfaces/Time",
    },
}


@pytest.mark.parametrize("msg_type", list(FIELDS), ids=lambda t: t.__name__)
def test_fields(msg_type):
    assert msg_type.get_fields_and_field_types() == FIELDS[msg_type]


def test_tracker_state_constants():
    assert TrackerState.STATUS_OK == 0
    assert TrackerState.STATUS_INITIALISING == 1
    assert TrackerState.STATUS_LOST == 2
    assert TrackerState.STATUS_BAD_INPUT == 3
    assert TrackerState.STATUS_WAITING_FOR_LANDMARKS == 4
    assert TrackerState().status == TrackerState.STATUS_OK
    assert len(TrackerState().covariance) == 36


def _header(frame_id):
    return Header(stamp=Time(sec=12, nanosec=345), frame_id=frame_id)


def _examples():
    yield XRayCalibration(
        header=_header("world"),
        source=Point(x=0.1, y=-1.2, z=0.3),
        detector_origin=Point(x=-0.2, y=0.5, z=0.1),
        detector_u=Vector3(x=1.0, y=0.0, z=0.0),
        detector_v=Vector3(x=0.0, y=0.0, z=-1.0),
        pixel_spacing_u=0.000139,
        pixel_spacing_v=0.000139,
        width=1024,
        height=768,
    )
    yield Landmarks(
        header=_header(""),
        landmarks=[
            Landmark(name="femoral_head", u_a=10.5, v_a=20.25, u_b=30.0, v_b=40.75),
            Landmark(name="medial_epicondyle", u_a=-1.0, v_a=0.0, u_b=1e3, v_b=2e-3),
        ],
    )
    yield Silhouette(
        header=_header("view_a"),
        view="view_a",
        silhouette_u=[1.5, 2.5],
        silhouette_v=[3.5, 4.5],
        contour_u=[0.0],
        contour_v=[1.0],
    )
    state = TrackerState(
        header=_header("world"),
        status=TrackerState.STATUS_WAITING_FOR_LANDMARKS,
        message="waiting for landmarks",
        frame_index=2**40,
        pose=Pose(position=Point(x=0.01, y=0.02, z=0.03), orientation=Quaternion(x=0.0, y=0.0, z=0.6, w=0.8)),
        scale=1.05,
        shape_weights=[1.0, -0.5, 2.0],
        cost=0.00042,
        generations=30,
        cost_evaluations=1234,
        latency=0.08,
    )
    state.covariance[0] = 1e-6
    state.covariance[35] = 1e-4
    yield state


@pytest.mark.parametrize("msg", list(_examples()), ids=lambda m: type(m).__name__)
def test_serialisation_round_trip(msg):
    data = rclpy_serialization.serialize_message(msg)
    assert isinstance(data, bytes) and data
    back = rclpy_serialization.deserialize_message(data, type(msg))
    assert back == msg


def test_core_does_not_import_rclpy():
    code = (
        "import sys, femtrack_core.geometry, femtrack_core.transform; "
        "assert 'rclpy' not in sys.modules, 'femtrack_core imported rclpy'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
