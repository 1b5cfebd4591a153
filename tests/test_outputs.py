"""Outputs people can see (issue 14.5): the anatomical pose, /tf, the mesh marker with the scale, the bag of
``femtrack track --with-inputs``; the RViz2 config, Foxglove layout and launch file against what really exists.

Before: the only pose was the model frame's (170 deg and 9 mm from the true anatomical frame on the demo),
the mesh was a world-frame snapshot of frame 0, and there was no /tf, viewer config or launch file.
"""

import ast
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from _sequences import write_small_bag

from femtrack_core.ssm import default_model
from femtrack_core.validation.evaluation import pose_error
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.conversions import msg_to_pose, stamp_to_ns
from femtrack_ros.parameters import BY_NAME, default_config
from femtrack_ros.tools.sequence_bag import DEMO_MODEL
from femtrack_ros.tools.track_command import track_bag

REPO = Path(__file__).resolve().parents[1]
DEMO_BAG = REPO / "bags" / "demo"
N_FRAMES = 3


def by_topic(path) -> dict:
    """Topic -> messages (deserialized, log-time order) of a bag."""
    reader = BagReader(path)
    messages = {}
    for message in reader.messages():
        messages.setdefault(message.topic, []).append(reader.deserialize(message))
    return messages


def name(relative: str) -> str:
    return topics.resolve(relative)


def transform_to_pose(transform):
    """A geometry_msgs/Transform as a SimilarityTransform (mm)."""
    from geometry_msgs.msg import Pose
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (transform.translation.x, transform.translation.y,
                                                         transform.translation.z)
    pose.orientation = transform.rotation
    return msg_to_pose(pose)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    folder = tmp_path_factory.mktemp("outputs")
    source = write_small_bag(folder / "input", n_frames=N_FRAMES)
    counts = track_bag(source, folder / "tracked", default_config(), with_inputs=True)
    assert counts["ok"] + counts["initialising"] == N_FRAMES, counts
    return source, by_topic(folder / "tracked")


def test_the_anatomical_pose_is_the_femurs_anatomical_frame(tracked):
    _, messages = tracked
    truths = {stamp_to_ns(m.header.stamp): msg_to_pose(m.pose) for m in messages[name(topics.GROUND_TRUTH_POSE)]}
    anatomical = messages[name(topics.POSE_ANATOMICAL)]
    assert len(anatomical) == N_FRAMES
    for message, model_frame in zip(anatomical, messages[name(topics.POSE)]):
        truth = truths[stamp_to_ns(message.header.stamp)]
        rotation, translation = np.split(np.abs(pose_error(msg_to_pose(message.pose), truth)), 2)
        # The truth is the true shape's frame, the estimate the fitted shape's: within 2 deg and 1 mm.
        assert rotation.max() < 2.0 and translation.max() < 1.0, (rotation, translation)
        # The model-frame pose is not the anatomical frame (what was published before).
        rotation, translation = np.split(np.abs(pose_error(msg_to_pose(model_frame.pose), truth)), 2)
        assert rotation.max() > 5.0 or translation.max() > 5.0


def test_tf_chains_world_femur_anatomical_to_the_published_poses(tracked):
    _, messages = tracked
    for tf, pose, anatomical in zip(messages[topics.TF], messages[name(topics.POSE)],
                                    messages[name(topics.POSE_ANATOMICAL)]):
        world_femur, femur_anatomical = tf.transforms
        assert (world_femur.header.frame_id, world_femur.child_frame_id) == ("world", "femur")
        assert (femur_anatomical.header.frame_id, femur_anatomical.child_frame_id) == ("femur", "femur_anatomical")
        assert world_femur.header.stamp == pose.header.stamp == femur_anatomical.header.stamp
        chained = transform_to_pose(world_femur.transform) * transform_to_pose(femur_anatomical.transform)
        np.testing.assert_allclose(pose_error(transform_to_pose(world_femur.transform), msg_to_pose(pose.pose)), 0,
                                   atol=1e-9)
        np.testing.assert_allclose(pose_error(chained, msg_to_pose(anatomical.pose)), 0, atol=1e-6)


def test_the_mesh_is_the_fitted_shape_in_the_model_frame_with_its_scale(tracked):
    _, messages = tracked
    (mesh,) = messages[name(topics.MESH)]  # the shape is fixed after frame 0: sent once (it is 185 kB)
    states = messages[name(topics.STATE)]
    assert mesh.header.frame_id == "femur" and mesh.frame_locked and mesh.header.stamp == states[0].header.stamp
    assert mesh.scale.x == mesh.scale.y == mesh.scale.z == pytest.approx(states[0].scale)
    model = default_model()
    vertices = model.instance(np.asarray(states[0].shape_weights))
    corners = np.array([[p.x, p.y, p.z] for p in mesh.points])
    np.testing.assert_allclose(corners, vertices[model.faces].reshape(-1, 3) / 1000.0, atol=1e-12)
    assert all(state.scale == states[0].scale for state in states)


def test_with_inputs_the_output_bag_holds_the_images_and_calibrations(tracked, tmp_path):
    source, messages = tracked
    inputs = {topic: len(list(BagReader(source).messages([topic]))) for topic in BagReader(source).topics()}
    assert {topic: len(messages.get(topic, [])) for topic in inputs} == inputs
    track_bag(source, tmp_path / "without", default_config())
    without = by_topic(tmp_path / "without")
    assert name(topics.IMAGE_A) not in without and name(topics.CALIBRATION_A) not in without
    assert name(topics.GROUND_TRUTH_POSE) in without  # topics that are not inputs are always copied


def test_a_model_without_anatomy_has_no_anatomical_pose(tracked, tmp_path):
    source, _ = tracked
    model = dataclasses.replace(default_model(), metadata={})  # e.g. an implant mesh
    path = model.save(tmp_path / "no_anatomy.npz")
    counts = track_bag(source, tmp_path / "tracked", default_config(model_path=str(path)))
    assert counts["ok"] + counts["initialising"] == N_FRAMES
    messages = by_topic(tmp_path / "tracked")
    assert name(topics.POSE_ANATOMICAL) not in messages and len(messages[name(topics.POSE)]) == N_FRAMES
    assert all([t.child_frame_id for t in tf.transforms] == ["femur"] for tf in messages[topics.TF])


# ------------------------------------------------------- viewers and launch
@pytest.fixture(scope="module")
def demo_output(tmp_path_factory):
    """What the README tells a reviewer to open: the demo bag tracked with its inputs and overlays."""
    output = tmp_path_factory.mktemp("demo") / "tracked"
    config = default_config(model_path=str(DEMO_MODEL), publish_overlays=True)
    track_bag(DEMO_BAG, output, config, with_inputs=True)
    reader = BagReader(output)
    first = {}
    for message in reader.messages():
        first.setdefault(message.topic, reader.deserialize(message))
    return reader.topics(), first


def tf_frames(first) -> set:
    transforms = first[topics.TF].transforms
    return {t.header.frame_id for t in transforms} | {t.child_frame_id for t in transforms}


def assert_field_path(message, path: str) -> None:
    value = message
    for field in path.split("."):
        assert field in value.get_fields_and_field_types(), (path, field)
        value = getattr(value, field)
    assert isinstance(value, (int, float)), path


def test_foxglove_layout_refers_only_to_topics_and_fields_the_demo_output_has(demo_output):
    available, first = demo_output
    layout = json.loads((REPO / "config" / "femtrack.foxglove.json").read_text())
    panels = layout["configById"]
    wanted = {}
    for panel_id, config in panels.items():
        kind = panel_id.split("!")[0]
        if kind == "Image":
            wanted[config["imageMode"]["imageTopic"]] = "sensor_msgs/msg/Image"
        elif kind == "3D":
            assert config["followTf"] in tf_frames(first)
            for frame in config["transforms"]:
                assert frame.removeprefix("frame:") in tf_frames(first)
            types = {name(topics.MESH): "visualization_msgs/msg/Marker",
                     name(topics.POSE_ANATOMICAL): "geometry_msgs/msg/PoseStamped",
                     name(topics.POSE): "geometry_msgs/msg/PoseStamped"}
            wanted.update({topic: types[topic] for topic in config["topics"]})
        elif kind == "Plot":
            for path in config["paths"]:
                topic, field = path["value"].split(".", 1)
                assert_field_path(first[topic], field)
        elif kind == "RawMessages":
            topic, _, field = config["topicPath"].partition(".")
            assert field in first[topic].get_fields_and_field_types()
        else:
            pytest.fail(f"panel {panel_id}: not checked by this test")
    assert {"sensor_msgs/msg/Image", "visualization_msgs/msg/Marker"} <= set(wanted.values())
    for topic, type_name in wanted.items():
        assert available[topic].type_name == type_name and topic in first, topic
    # Every panel is in the layout tree.
    placed = set(re.findall(r'"([A-Za-z0-9]+![a-z_]+)"', json.dumps(layout["layout"])))
    assert placed == set(panels)


def test_rviz_config_refers_only_to_topics_types_and_frames_the_demo_output_has(demo_output):
    available, first = demo_output
    config = yaml.safe_load((REPO / "config" / "femtrack.rviz").read_text())
    manager = config["Visualization Manager"]
    types = {"rviz_default_plugins/Image": "sensor_msgs/msg/Image",
             "rviz_default_plugins/Marker": "visualization_msgs/msg/Marker",
             "rviz_default_plugins/Pose": "geometry_msgs/msg/PoseStamped"}
    shown = set()
    for display in manager["Displays"]:
        if display["Class"] in types:
            topic = display["Topic"]["Value"]
            assert available[topic].type_name == types[display["Class"]] and topic in first, topic
            shown.add(display["Class"])
        else:
            assert display["Class"] in ("rviz_default_plugins/Grid", "rviz_default_plugins/TF"), display["Class"]
    assert shown == set(types)
    assert manager["Global Options"]["Fixed Frame"] in tf_frames(first)
    assert manager["Views"]["Current"]["Target Frame"] in tf_frames(first)
    mesh = next(d for d in manager["Displays"] if d["Class"] == "rviz_default_plugins/Marker")
    assert mesh["Topic"]["Durability Policy"] == "Transient Local"  # the mesh is latched, sent once


def test_launch_file_compiles_and_refers_to_installed_executables_files_and_parameters():
    path = REPO / "launch" / "femtrack.launch.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    compile(tree, str(path), "exec")
    calls = [node for node in ast.walk(tree) if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)]

    def keywords(call):
        return {k.arg: k.value for k in call.keywords}

    nodes = [keywords(call) for call in calls if call.func.id == "Node"]
    femtrack = next(k for k in nodes if ast.literal_eval(k["package"]) == "femtrack")
    assert ast.literal_eval(femtrack["executable"]) == "femtrack_node"
    assert ast.literal_eval(femtrack["name"]) == topics.NODE_NAME
    cmake = (REPO / "CMakeLists.txt").read_text()
    # ros2 run femtrack femtrack_node: the script CMake writes and installs into lib/femtrack.
    assert "femtrack_cli/femtrack_node" in cmake and '"${_femtrack_node}" DESTINATION lib/${PROJECT_NAME}' in cmake
    assert "launch/femtrack.launch.py DESTINATION share/${PROJECT_NAME}/launch" in cmake
    package = (REPO / "package.xml").read_text()
    assert "<name>femtrack</name>" in package and "<exec_depend>launch_ros</exec_depend>" in package
    # Parameters it sets exist; the files it points to exist and are installed.
    for dictionary in (node for node in ast.walk(femtrack["parameters"]) if isinstance(node, ast.Dict)):
        for key in dictionary.keys:
            assert ast.literal_eval(key) in BY_NAME
    strings = {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}
    for file_name, source in (("femtrack_node.yaml", "femtrack_ros/femtrack_node.yaml"),
                              ("femtrack.rviz", "config/femtrack.rviz")):
        assert file_name in strings and (REPO / source).is_file() and source in cmake
    arguments = {ast.literal_eval(call.args[0]) for call in calls if call.func.id == "DeclareLaunchArgument"}
    assert arguments == {"namespace", "params_file", "mode", "bag", "rviz"}
