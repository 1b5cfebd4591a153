"""Topic names and QoS profiles of the femtrack node, in one place.

Every name is relative to the node's namespace and remappable; the defaults
below are what ``femtrack node`` uses with no remapping.
"""

from __future__ import annotations

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

# Inputs
IMAGE_A = "/femtrack/view_a/image"
IMAGE_B = "/femtrack/view_b/image"
CALIBRATION_A = "/femtrack/view_a/calibration"
CALIBRATION_B = "/femtrack/view_b/calibration"
LANDMARKS = "/femtrack/landmarks"
INITIAL_POSE = "/femtrack/initial_pose"

# Outputs
POSE = "/femtrack/pose"
POSE_WITH_COVARIANCE = "/femtrack/pose_with_covariance"
STATE = "/femtrack/state"
SILHOUETTE_A = "/femtrack/silhouette/view_a"
SILHOUETTE_B = "/femtrack/silhouette/view_b"
OVERLAY_A = "/femtrack/overlay/view_a"
OVERLAY_B = "/femtrack/overlay/view_b"
MESH = "/femtrack/mesh"
DIAGNOSTICS = "/diagnostics"
RESET_SERVICE = "/femtrack/reset"

# Ground truth of simulated bags (not used by the node; read by the demo and benchmarks).
GROUND_TRUTH_POSE = "/femtrack/ground_truth/pose"

#: Inputs that describe the rig or the operator's clicks: every message matters.
RELIABLE_INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: Outputs: reliable, so that a listener gets one state per frame.
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: Reliable images with a deep queue (``image_qos: reliable``), for replays that must lose nothing.
RELIABLE_IMAGE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

IMAGE_QOS_CHOICES = {"sensor_data": qos_profile_sensor_data, "reliable": RELIABLE_IMAGE_QOS}
