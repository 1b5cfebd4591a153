"""Small input bags of the node for the tests: silhouette-only sequences of the default SSM, no shared data."""

import numpy as np

from femtrack_core.anatomy import model_anatomical_frame
from femtrack_core.ssm import default_model
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_ros import topics
from femtrack_ros.bag import BagReader, BagWriter
from femtrack_ros.tools.sequence_bag import START_NS, SequenceFrame, write_sequence_bag

PERIOD_NS = 100_000_000


def write_small_bag(path, *, n_frames: int = 3, seed: int = 3, namespace: str = topics.DEFAULT_NAMESPACE):
    """A 256 x 256 sequence with landmark clicks and the true anatomical frame as ground truth; returns ``path``."""
    model = default_model()
    sequence = small_sequence(model, n_frames, seed)
    frame = model_anatomical_frame(model, sequence.true_weights)
    frames = [SequenceFrame(START_NS + i * PERIOD_NS, tuple((image * 255).astype(np.uint8) for image in f.images),
                            f.true_pose * frame) for i, f in enumerate(sequence.frames)]
    write_sequence_bag(path, sequence.frames[0].views, frames, model.landmark_names,
                       sequence.landmarks_a, sequence.landmarks_b, namespace=namespace)
    return path


def write_small_bag_shape(folder, *, seed: int = 3) -> tuple:
    """The femur imaged in :func:`write_small_bag`'s bag of ``seed`` as a CT's would be given: ``(mesh, landmarks)``.

    A PLY surface and its landmarks' YAML (``name: [x, y, z]`` mm), in ``folder``.
    """
    model = default_model()
    weights = small_sequence(model, 1, seed).true_weights
    mesh, landmarks = folder / "femur.ply", folder / "femur_landmarks.yaml"
    model.mesh(weights).export(mesh)
    landmarks.write_text("".join(f"{name}: [{float(x)!r}, {float(y)!r}, {float(z)!r}]\n"
                                 for name, (x, y, z) in zip(model.landmark_names, model.landmarks(weights))))
    return mesh, landmarks


def small_sequence(model, n_frames: int, seed: int):
    # Clicks of 0.5 px SD, 0.6 mm: a rig's 2 px at 0.3 mm. 2 px of these coarse pixels would be 2.4 mm, and the
    # clicked epicondyles alone would then turn the frame by up to 4 deg, which frame 0 rightly refuses.
    # (The shape is drawn first: it does not depend on n_frames.)
    return simulate_sequence(model, n_frames=n_frames, image_size=(256, 256), pixel_spacing_mm=1.2, seed=seed,
                             click_noise_px=0.5)


def copy_bag(source, target, *, skip=()):
    """Copy a bag without the topics in ``skip``; returns ``target``."""
    reader = BagReader(source)
    with BagWriter(target) as bag:
        for name, info in reader.topics().items():
            if name not in skip:
                bag.add_topic(name, info.type_name, info.offered_qos)
        for message in reader.messages():
            if message.topic not in skip:
                bag.write(message.topic, message.data, message.log_time_ns)
    return target


def node_inputs(namespace: str = topics.DEFAULT_NAMESPACE) -> tuple:
    """The node's input topics in ``namespace`` (what a player sends it)."""
    return tuple(topics.resolve(name, namespace) for name in (topics.IMAGE_A, topics.IMAGE_B, topics.CALIBRATION_A,
                                                              topics.CALIBRATION_B, topics.LANDMARKS))


def uint8_images(frame):
    """A simulated frame's two images as 8-bit radiographs (bone bright)."""
    return tuple((image * 255).astype(np.uint8) for image in frame.images)
