"""Topic and service names and QoS profiles of the femtrack node, in one place.

The node's own names are relative: they resolve in the node's namespace,
:data:`DEFAULT_NAMESPACE` (``/femtrack``) unless started with ``-r __ns:=/knee1``,
and each can be remapped (``-r state:=/other/state``). Tools that read or
write bags, and tests, use the absolute names :func:`resolve` gives
(``resolve(STATE) == "/femtrack/state"``). ``/diagnostics`` and ``/tf`` are
absolute, as everywhere in ROS.
"""

from __future__ import annotations

from pathlib import Path

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

#: The node's name and default namespace: ``/femtrack/femtrack_node``, topics ``/femtrack/...``.
NODE_NAME = "femtrack_node"
DEFAULT_NAMESPACE = "/femtrack"

# Inputs
IMAGE_A = "view_a/image"
IMAGE_B = "view_b/image"
CALIBRATION_A = "view_a/calibration"
CALIBRATION_B = "view_b/calibration"
LANDMARKS = "landmarks"
INITIAL_POSE = "initial_pose"

# Outputs
POSE = "pose"
POSE_WITH_COVARIANCE = "pose_with_covariance"
POSE_ANATOMICAL = "pose_anatomical"
STATE = "state"
SILHOUETTE_A = "silhouette/view_a"
SILHOUETTE_B = "silhouette/view_b"
OVERLAY_A = "overlay/view_a"
OVERLAY_B = "overlay/view_b"
MESH = "mesh"
TF = "/tf"
DIAGNOSTICS = "/diagnostics"
RESET_SERVICE = "reset"

# Ground truth of simulated bags (not used by the node; read by the demo and benchmarks).
GROUND_TRUTH_POSE = "ground_truth/pose"


def resolve(name: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """The absolute name of ``name`` in ``namespace`` (an absolute ``name`` is returned unchanged).

    Raises
    ------
    ValueError
        If ``namespace`` is not absolute.
    """
    if not namespace.startswith("/"):
        raise ValueError(f"namespace: expected an absolute namespace such as '/knee1', got {namespace!r}")
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


#: Inputs that describe the rig or the operator's clicks: every message matters.
RELIABLE_INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: Outputs: reliable, so that a listener gets one state per frame.
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: The mesh: latched, so that a viewer started later gets the bone.
MESH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: ``/tf`` as tf2_ros's TransformBroadcaster offers it.
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)

#: Reliable images with a deep queue: replays and reliable publishers lose nothing.
RELIABLE_IMAGE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: The Fast DDS profile shipped for a process that publishes images (a 16 MiB shared-memory segment,
#: a 50 ms heartbeat; why in the file): ``FASTRTPS_DEFAULT_PROFILES_FILE`` of the images' publisher.
IMAGE_PUBLISHER_FASTDDS_PROFILE = Path(__file__).with_name("fastdds_image_publisher.xml")

#: ``image_qos`` -> the profile the image subscriptions start with (``auto`` falls back to best
#: effort while a publisher offers only that, see the node).
IMAGE_QOS_CHOICES = {"auto": RELIABLE_IMAGE_QOS, "reliable": RELIABLE_IMAGE_QOS, "sensor_data": qos_profile_sensor_data}
