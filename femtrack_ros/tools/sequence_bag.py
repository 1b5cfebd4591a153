"""Write a simulated biplane sequence as an input bag of the node, with its ground truth.

``python -m femtrack_ros.tools.sequence_bag -o bags/demo`` makes the committed demo
bag, tracked with :data:`DEMO_MODEL` (an SSM that has not seen the patient):
the flexion variant of the validation protocol (:mod:`femtrack_core.validation.protocol`)
for subject S05's knee phantom (femur, tibia+fibula, patella, soft tissue), view
pair L0--F of a static rig, 6 frames of 1024 x 1024 DRRs, landmark clicks at
t = 0 with 2 px noise.

Topics (the node's inputs, :mod:`femtrack_ros.topics`, plus the truth; in the
node's default namespace unless ``namespace`` says otherwise):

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
import itertools
import sys
from dataclasses import dataclass

from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from femtrack_core.datasets.shared_data import REPO_ROOT
from femtrack_core.validation.protocol import ProtocolConfig, load_patient, record
from femtrack_core.ssm import ShapeModel
from femtrack_core.transform import SimilarityTransform
from femtrack_ros import topics
from femtrack_ros.bag import BagWriter
from femtrack_ros.conversions import arrays_to_landmarks, array_to_image, ns_to_stamp, pose_to_msg, view_to_calibration

#: The demo's shape model: the LLP26 SSM built without the demo's patient, S05
#: (``python -m femtrack_core.datasets.build_ssm --exclude S05 --output bags/ssm_without_S05.npz``).
DEMO_MODEL = REPO_ROOT / "bags" / "ssm_without_S05.npz"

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
    truth : SimilarityTransform or None
        The femur's anatomical frame in the world (mm); ``None`` for real
        data without a ground truth (then no ground-truth message is written).
    """

    stamp_ns: int
    images: tuple
    truth: SimilarityTransform | None = None


def write_sequence_bag(path, views, frames, landmark_names, clicks_a=None, clicks_b=None, *,
                       world_frame="world", namespace: str = topics.DEFAULT_NAMESPACE) -> None:
    """Write frames, static calibrations, landmark clicks and the truth as a bag.

    Parameters
    ----------
    path : str or Path
        New bag directory.
    views : (XRayView, XRayView)
        The static rig.
    frames : iterable of SequenceFrame
        Written as they come (a long sequence need not be in memory).
    landmark_names : sequence of str
    clicks_a, clicks_b : (L, 2) float, optional
        Landmark pixels ``(u, v)`` at frame 0; ``None``: no landmarks message.
    namespace : str
        The namespace of the topics (a node in another namespace tracks them).
    """
    images, calibrations, landmarks, truth_topic = _topic_names(namespace)
    frames = iter(frames)
    first_frame = next(frames, None)
    if first_frame is None:
        raise ValueError("frames: expected at least one frame, got none")
    with BagWriter(path) as bag:
        for topic in images:
            bag.add_topic(topic, "sensor_msgs/msg/Image", topics.RELIABLE_IMAGE_QOS)
        for topic in calibrations:
            bag.add_topic(topic, "femtrack/msg/XRayCalibration", LATCHED)
        first = first_frame.stamp_ns
        world = Header(stamp=ns_to_stamp(first), frame_id=world_frame)
        # Logged ahead of the first images: a player then publishes the rig and
        # the clicks before the frames they belong to (topics are not ordered
        # with respect to each other).
        lead = first - SETUP_LEAD_NS
        for topic, view in zip(calibrations, views):
            bag.write(topic, view_to_calibration(view, world), lead)
        if clicks_a is not None and clicks_b is not None:
            bag.add_topic(landmarks, "femtrack/msg/Landmarks", topics.RELIABLE_INPUT_QOS)
            bag.write(landmarks, arrays_to_landmarks(landmark_names, clicks_a, clicks_b, world), lead)
        for frame in itertools.chain([first_frame], frames):
            for topic, name, image in zip(images, ("view_a", "view_b"), frame.images):
                header = Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id=name)
                bag.write(topic, array_to_image(image, _encoding(image), header), frame.stamp_ns)
            if frame.truth is None:
                continue
            bag.add_topic(truth_topic, "geometry_msgs/msg/PoseStamped", topics.OUTPUT_QOS)
            truth = PoseStamped(header=Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id=world_frame),
                                pose=pose_to_msg(frame.truth))
            bag.write(truth_topic, truth, frame.stamp_ns)


def _topic_names(namespace: str):
    """(image topics, calibration topics, landmarks topic, ground-truth topic) in ``namespace``."""
    def names(*relative):
        return tuple(topics.resolve(name, namespace) for name in relative)

    return (names(topics.IMAGE_A, topics.IMAGE_B), names(topics.CALIBRATION_A, topics.CALIBRATION_B),
            *names(topics.LANDMARKS, topics.GROUND_TRUTH_POSE))


def _encoding(image) -> str:
    """Image encoding of an array: 8-bit as mono8, 16-bit as mono16 (e.g. DICOM), float32 as 32FC1."""
    encodings = {"uint8": "mono8", "uint16": "mono16", "float32": "32FC1"}
    dtype = str(getattr(image, "dtype", type(image).__name__))
    if dtype not in encodings:
        raise ValueError(f"frames: expected uint8, uint16 or float32 images, got {dtype}")
    return encodings[dtype]


def demo_sequence(*, n_frames: int = 6, subject: str = "S05", seed: int = 0):
    """The demo scene: the flexion variant of the validation protocol, view pair L0--F.

    :mod:`femtrack_core.validation.protocol`'s flexion variant: a static rig, the tibia
    flexing 8 deg per frame, the whole knee moving a little out of plane,
    1024 x 1024 DRRs, 2 px landmark clicks. Returns ``(views, frames,
    landmark names, clicks_a, clicks_b)`` for :func:`write_sequence_bag`.
    """
    model = ShapeModel.load(DEMO_MODEL)
    patient = load_patient(subject, model)
    recording = record(patient, "flexion", ProtocolConfig(n_frames=n_frames, seed=seed), cache_dir=None)
    sequence = recording.sequence("L0-F")
    frames = [SequenceFrame(START_NS + int(round(frame.stamp * 1e9)), frame.images,
                            frame.true_pose * patient.anatomical_frame) for frame in sequence.frames]
    return (sequence.frames[0].views, frames, patient.ct_model.landmark_names, *sequence.clicks)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.tools.sequence_bag", description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", required=True, help="new bag directory")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    arguments = parser.parse_args(argv)
    views, frames, names, clicks_a, clicks_b = demo_sequence(n_frames=arguments.frames, seed=arguments.seed)
    write_sequence_bag(arguments.output, views, frames, names, clicks_a, clicks_b)
    print(f"wrote {arguments.output}: {len(frames)} frames x 2 views of {views[0].image_size}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
