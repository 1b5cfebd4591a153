"""Write a simulated biplane sequence as an input bag of the node, with its ground truth.

``python -m femtrack_ros.sequence_bag -o bags/demo`` makes the committed demo
bag: DRRs of the LLP26 knee phantom (subject S05: femur, tibia+fibula,
patella, soft tissue; :mod:`femtrack_core.phantom`) in a static L0--F rig,
the knee flexing 5 deg per frame about its medio-lateral axis with a seeded
small out-of-plane wobble, landmark clicks at t = 0 with 2 px noise.

Topics (the node's inputs, :mod:`femtrack_ros.topics`, plus the truth):

* ``/femtrack/view_{a,b}/image`` ``sensor_msgs/Image`` mono8, one per frame;
* ``/femtrack/view_{a,b}/calibration`` ``femtrack/XRayCalibration``, once,
  latched (transient local);
* ``/femtrack/landmarks`` ``femtrack/Landmarks``, once, stamped with frame 0;
* ``/femtrack/ground_truth/pose`` ``geometry_msgs/PoseStamped``: the true
  femur's **anatomical frame** (Grood & Suntay axes of
  :mod:`femtrack_core.anatomy`) in the world, per frame. It is independent of
  the tracker's model, so that any model's result can be compared with it.

Requires ``../shared/data`` (the phantom's meshes); the bag itself is then
self-contained.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from std_msgs.msg import Header

from femtrack_core.anatomy import LANDMARK_NAMES, analyse_whole_femur, anatomical_frame
from femtrack_core.drr import render_drr, to_radiograph
from femtrack_core.phantom import build_knee_phantom
from femtrack_core.simulate import rig_view
from femtrack_core.ssm import default_model
from femtrack_core.transform import SimilarityTransform
from femtrack_ros import topics
from femtrack_ros.bag import BagWriter
from femtrack_ros.conversions import arrays_to_landmarks, array_to_image, ns_to_stamp, pose_to_msg, view_to_calibration

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: First stamp of a generated sequence (any fixed value; rosbag2 needs > 0).
START_NS = 1_700_000_000_000_000_000
#: How long before the first frame the calibrations and landmarks are logged, ns.
SETUP_LEAD_NS = 500_000_000


@dataclass(frozen=True)
class SequenceFrame:
    """One frame of a sequence to write.

    Attributes
    ----------
    stamp_ns : int
    images : ((H, W) uint8, (H, W) uint8)
    truth : SimilarityTransform
        The femur's anatomical frame in the world (mm).
    """

    stamp_ns: int
    images: tuple
    truth: SimilarityTransform


def write_sequence_bag(path, views, frames, landmark_names, clicks_a, clicks_b, *, world_frame="world") -> None:
    """Write frames, static calibrations, landmark clicks and the truth as a bag.

    Parameters
    ----------
    path : str or Path
        New bag directory.
    views : (XRayView, XRayView)
        The static rig.
    frames : sequence of SequenceFrame
    landmark_names : sequence of str
    clicks_a, clicks_b : (L, 2) float
        Landmark pixels ``(u, v)`` at frame 0.
    """
    with BagWriter(path) as bag:
        bag.add_topic(topics.IMAGE_A, "sensor_msgs/msg/Image", topics.RELIABLE_IMAGE_QOS)
        bag.add_topic(topics.IMAGE_B, "sensor_msgs/msg/Image", topics.RELIABLE_IMAGE_QOS)
        bag.add_topic(topics.CALIBRATION_A, "femtrack/msg/XRayCalibration", LATCHED)
        bag.add_topic(topics.CALIBRATION_B, "femtrack/msg/XRayCalibration", LATCHED)
        bag.add_topic(topics.LANDMARKS, "femtrack/msg/Landmarks", topics.RELIABLE_INPUT_QOS)
        bag.add_topic(topics.GROUND_TRUTH_POSE, "geometry_msgs/msg/PoseStamped", topics.OUTPUT_QOS)
        first = frames[0].stamp_ns
        world = Header(stamp=ns_to_stamp(first), frame_id=world_frame)
        # Logged ahead of the first images: a player then publishes the rig and
        # the clicks before the frames they belong to (topics are not ordered
        # with respect to each other).
        lead = first - SETUP_LEAD_NS
        for topic, view in zip((topics.CALIBRATION_A, topics.CALIBRATION_B), views):
            bag.write(topic, view_to_calibration(view, world), lead)
        bag.write(topics.LANDMARKS, arrays_to_landmarks(landmark_names, clicks_a, clicks_b, world), lead)
        for frame in frames:
            for topic, name, image in zip((topics.IMAGE_A, topics.IMAGE_B), ("view_a", "view_b"), frame.images):
                header = Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id=name)
                bag.write(topic, array_to_image(image, "mono8", header), frame.stamp_ns)
            truth = PoseStamped(header=Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id=world_frame),
                                pose=pose_to_msg(frame.truth))
            bag.write(topics.GROUND_TRUTH_POSE, truth, frame.stamp_ns)


def demo_sequence(*, n_frames: int = 8, flexion_step_deg: float = 5.0, image_size: int = 512,
                  pixel_spacing_mm: float = 0.6, subject: str = "S05", click_noise_px: float = 2.0,
                  frame_period_ns: int = 100_000_000, seed: int = 0):
    """Render the demo scene; returns ``(views, frames, landmark names, clicks_a, clicks_b)``.

    The knee moves and the rig stays: a DRR of the knee moved by ``T`` in a
    view equals the DRR of the static phantom in the view moved by ``T^-1``, so
    the phantom is voxelised once.
    """
    rng = np.random.default_rng(seed)
    phantom = build_knee_phantom(subject)
    model = default_model()
    whole = np.asarray(phantom.meshes["femur"].vertices)
    distal = whole[np.asarray(model.metadata["crop"]["kept_vertex_ids"])]
    centre = distal.mean(axis=0)
    landmarks = distal[model.landmark_vertices]
    # Long axis: mid-epicondylar point to the femoral head centre of the whole femur.
    epicondyles = landmarks[[LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]]
    long_axis = analyse_whole_femur(whole).head_centre - epicondyles.mean(axis=0)
    frame_in_phantom = anatomical_frame(landmarks, long_axis)
    views = tuple(rig_view(angle, centre=centre, image_size=(image_size, image_size),
                           pixel_spacing_mm=pixel_spacing_mm) for angle in (0.0, 90.0))
    frames = []
    for index in range(n_frames):
        wobble = rng.normal(0.0, 1.0, 3)
        motion = SimilarityTransform(
            Rotation.from_euler("xyz", [flexion_step_deg * index, wobble[1], wobble[2]], degrees=True),
            centre + rng.normal(0.0, 1.0, 3), 1.0) * SimilarityTransform(Rotation.identity(), -centre, 1.0)
        inverse = motion.inverse()
        images = [to_radiograph(render_drr(phantom.volume, view.transformed(inverse.rotation.as_matrix(),
                                                                            translation=inverse.translation)),
                                bits=8)
                  for view in views]
        frames.append(SequenceFrame(START_NS + index * frame_period_ns, tuple(images), motion * frame_in_phantom))
    true_landmarks = (frames[0].truth * frame_in_phantom.inverse()).apply(landmarks)
    clicks = [view.project(true_landmarks) + rng.normal(0.0, click_noise_px, (len(landmarks), 2)) for view in views]
    return views, frames, model.landmark_names, clicks[0], clicks[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.sequence_bag", description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", required=True, help="new bag directory")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--image-size", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    arguments = parser.parse_args(argv)
    views, frames, names, clicks_a, clicks_b = demo_sequence(n_frames=arguments.frames,
                                                             image_size=arguments.image_size, seed=arguments.seed)
    write_sequence_bag(arguments.output, views, frames, names, clicks_a, clicks_b)
    print(f"wrote {arguments.output}: {len(frames)} frames of {arguments.image_size}^2 x 2 views")
    return 0


if __name__ == "__main__":
    sys.exit(main())
