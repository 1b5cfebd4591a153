"""Images unlike our renderer's default, both knees, known shapes (the real-fluoroscopy issue).

Known answers on silhouette scenes (``simulate_sequence``): the same femur
imaged bone bright and bone dark, 8 and 16 bit with a hot pixel, in an image
intensifier's disc, as a right knee; a mesh file as a known shape; and the
wrong settings (polarity, side) reported LOST, never OK.
"""

import numpy as np
import pytest
import trimesh
import yaml

from femtrack_core.silhouette import MeshTopology, contour_edge_mask, outer_contour_edges
from femtrack_core.ssm import ShapeModel, default_model, load_model
from femtrack_core.tracker import FemurTracker, TrackerConfig
from femtrack_core.transform import SimilarityTransform
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.validation.simulate import rig_view, simulate_sequence


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=3, flexion_step_deg=4.0, shape_sd=0.0, seed=5)


def _bright8(image):
    return (image * 200 + 20).astype(np.uint8)


def _track(model, sequence, to_image, **config):
    tracker = FemurTracker(model, TrackerConfig(seed=1, **config), shape_weights=np.zeros(model.n_modes))
    initial = tracker.initialise(sequence.frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    results = [tracker.track_images(frame.views, tuple(to_image(image) for image in frame.images))
               for frame in sequence.frames]
    return initial, results


def _errors(results, sequence):
    return np.array([np.abs(pose_error(r.pose, f.true_pose)) for r, f in zip(results, sequence.frames)])


def _disc(shape):
    rows, cols = np.ogrid[:shape[0], :shape[1]]
    return (cols - shape[1] / 2) ** 2 + (rows - shape[0] / 2) ** 2 <= (0.48 * min(shape)) ** 2


@pytest.fixture(scope="module")
def bright(model, sequence):
    _, results = _track(model, sequence, _bright8)
    assert not any(r.lost for r in results)
    assert _errors(results, sequence).max() < 0.5
    return results


@pytest.mark.parametrize("name, to_image", [
    ("bone dark", lambda image: 255 - _bright8(image)),
    ("16 bit, hot pixel", lambda image: np.where(np.arange(image.size).reshape(image.shape) == 777, 65535,
                                                 (image * 2040 + 1000)).astype(np.uint16)),
    ("bone dark in a disc", lambda image: np.where(_disc(image.shape), 255 - _bright8(image), 0).astype(np.uint8)),
])
def test_other_displays_track_like_the_bone_bright_8_bit_image(model, sequence, bright, name, to_image):
    _, results = _track(model, sequence, to_image)
    assert not any(r.lost for r in results), name
    for ours, reference in zip(results, bright):
        assert np.abs(pose_error(ours.pose, reference.pose)).max() < 0.1, name
    if "dark" in name:
        assert all(note.startswith("polarity dark (auto") for note in results[0].image_notes)
    if "disc" in name:
        assert all("field of view: circle" in note for note in results[0].image_notes)


def test_the_wrong_polarity_is_lost_and_says_so(model, sequence):
    _, results = _track(model, sequence, lambda image: 255 - _bright8(image), image_polarity="bright")
    assert all(r.lost for r in results)
    assert any("image_polarity" in r.lost_reason or "polarity" in r.lost_reason for r in results)


def test_a_right_knee_is_tracked_with_the_mirrored_model(model):
    right = model.mirrored()
    scene = simulate_sequence(right, n_frames=2, flexion_step_deg=4.0, shape_sd=0.0, seed=5)
    initial, results = _track(model, scene, _bright8)
    assert initial.side == "right" and "side auto" in initial.side_note
    assert not any(r.lost for r in results), [(r.lost_reason, r.determinacy.rise_mm) for r in results]
    assert _errors(results, scene).max() < 0.5
    # The other knee's model must not be tracked: its landmarks cannot fit the clicks.
    with pytest.raises(ValueError, match="landmarks: the clicks do not fit the model .*side left"):
        _track(model, scene, _bright8, side="left")


def test_the_mirrored_model_is_a_mirror_image_with_outward_faces(model):
    right = model.mirrored()
    assert (model.side, right.side) == ("left", "right")
    np.testing.assert_allclose(right.mean[:, 0], -model.mean[:, 0])
    assert trimesh.Trimesh(right.mean, right.faces, process=False).volume > 0
    np.testing.assert_allclose(right.mirrored().mean, model.mean)
    with pytest.raises(ValueError, match="side"):
        ShapeModel(model.mean, model.modes, model.variances, model.faces).mirrored()
    with pytest.raises(ValueError, match="side: the model's knee is unknown"):
        FemurTracker(ShapeModel(model.mean, np.zeros((0, model.n_vertices, 3)), np.zeros(0), model.faces),
                     TrackerConfig(side="right"))


@pytest.fixture()
def mesh_files(model, tmp_path):
    """The mean femur as an STL placed far from its origin (as a CT-derived mesh is), with its landmarks YAML."""
    offset = np.array([150.0, -80.0, 400.0])
    mesh = trimesh.Trimesh(model.mean + offset, model.faces, process=False)
    path = tmp_path / "femur.stl"
    mesh.export(path)
    landmarks = {name: (model.mean[i] + offset).tolist() for name, i in zip(model.landmark_names,
                                                                              model.landmark_vertices)}
    landmarks_path = tmp_path / "femur_landmarks.yaml"
    landmarks_path.write_text(yaml.safe_dump(landmarks, sort_keys=False))
    return path, landmarks_path, offset


def test_a_mesh_is_a_known_shape_whose_poses_are_in_its_file_coordinates(model, mesh_files):
    path, landmarks_path, offset = mesh_files
    known = load_model(path, landmarks_path)
    assert known.n_modes == 0 and known.landmark_names == model.landmark_names
    np.testing.assert_allclose(known.mean.mean(axis=0), 0.0, atol=1e-9)  # centred: turned about itself
    # Back through the source frame, the model's vertices are the file's (in the file's coordinates).
    in_file = known.source_frame.apply(known.mean)
    distances = np.min(np.linalg.norm(in_file[:, None, :] - (model.mean + offset)[None], axis=2), axis=1)
    assert distances.max() < 1e-3
    scene = simulate_sequence(known, n_frames=2, flexion_step_deg=4.0, shape_sd=0.0, seed=5)
    _, results = _track(known, scene, _bright8)
    assert not any(r.lost for r in results) and _errors(results, scene).max() < 0.3


def test_bad_mesh_inputs_name_the_argument(model, mesh_files, tmp_path):
    path, landmarks_path, _ = mesh_files
    with pytest.raises(ValueError, match="landmarks_path: a mesh model"):
        load_model(path)
    far = {name: [1e4, 0.0, 0.0] for name in model.landmark_names}
    (tmp_path / "far.yaml").write_text(yaml.safe_dump(far))
    with pytest.raises(ValueError, match="from its nearest vertex"):
        load_model(path, tmp_path / "far.yaml")
    (tmp_path / "broken.stl").write_text("not a mesh")
    with pytest.raises(ValueError, match="path"):
        load_model(tmp_path / "broken.stl", landmarks_path)
    with pytest.raises(ValueError, match="expected a .npz shape model or a"):
        load_model(tmp_path / "model.txt")


def test_outer_contour_edges_leave_out_the_folds_inside_the_projection():
    # Two spheres, one behind the other as seen from the source: the back one's outline is partly inside.
    front = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    back = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    back.apply_translation([12.0, 0.0, 0.0])
    both = trimesh.util.concatenate([front, back])
    topology = MeshTopology.from_faces(both.faces, len(both.vertices))
    view = rig_view(0.0, image_size=(256, 256), pixel_spacing_mm=0.5)
    world = SimilarityTransform.identity().apply(both.vertices)
    contour = contour_edge_mask(world, topology, view.source)
    outer = outer_contour_edges(world, topology, view)
    assert outer.sum() < contour.sum() and np.all(contour[outer])
    single = MeshTopology.from_faces(front.faces, len(front.vertices))
    convex = outer_contour_edges(np.asarray(front.vertices, float), single, view)
    assert np.array_equal(convex, contour_edge_mask(np.asarray(front.vertices, float), single, view.source))


def test_a_mesh_with_edges_shared_by_more_than_two_triangles_is_repaired_on_loading(model, mesh_files, tmp_path):
    path, landmarks_path, offset = mesh_files
    # A fin: one extra triangle on an edge of the surface (as segmentations and decimation leave), and a copy of
    # another triangle.
    a, b = model.faces[0, 0], model.faces[0, 1]
    apex = len(model.mean)
    vertices = np.vstack([model.mean + offset, (model.mean[a] + model.mean[b]) / 2 + offset + [0.0, 0.0, 5.0]])
    faces = np.vstack([model.faces, [[a, b, apex]], model.faces[10:11, [1, 2, 0]]])
    finned = tmp_path / "finned.stl"
    trimesh.Trimesh(vertices, faces, process=False).export(finned)
    known = load_model(finned, landmarks_path)
    MeshTopology.from_faces(known.faces, known.n_vertices)  # manifold now (raises otherwise)
    # The three triangles on the fin's edge (the fin and the surface's two there) and the copy.
    assert known.metadata["repair"].startswith("4 triangles") and len(known.faces) == len(faces) - 4
