"""Known-answer tests of the statistical shape model (femtrack_core.ssm)."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from femtrack_core.anatomy import analyse_whole_femur
from femtrack_core.datasets.build_ssm import load_femurs
from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.datasets.build_ssm import crop_distal
from femtrack_core.ssm import ShapeModel, default_model, procrustes_align
from femtrack_core.transform import SimilarityTransform, register_similarity

N_VERTICES = 60
TRUE_VARIANCES = np.array([400.0, 100.0, 25.0])  # mm^2
needs_llp26 = pytest.mark.skipif(lower_limb_dir() is None, reason="../shared/data/llp26-lower-limb not present")


def synthetic_population(n_shapes=10, seed=0):
    """Shapes = mean + known orthonormal modes with known variances, in random rigid poses.

    The modes are made orthogonal to the six rigid motions of the mean, so the
    rigid GPA cannot absorb any of them, and the mode coefficients are centred
    and mutually orthogonal, so the sample covariance has exactly
    TRUE_VARIANCES as eigenvalues.
    """
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(N_VERTICES, 3))
    mean = 50.0 * np.array([1.0, 0.7, 0.4]) * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    mean -= mean.mean(axis=0)
    faces = ConvexHull(mean).simplices
    rigid = [np.tile(axis, (N_VERTICES, 1)).ravel() for axis in np.eye(3)]
    rigid += [np.cross(axis, mean).ravel() for axis in np.eye(3)]
    basis, _ = np.linalg.qr(np.column_stack(rigid + list(rng.normal(size=(3, 3 * N_VERTICES)))))
    modes = basis[:, 6:].T
    coefficients = rng.normal(size=(n_shapes, 3))
    coefficients, _ = np.linalg.qr(coefficients - coefficients.mean(axis=0))
    coefficients *= np.sqrt(TRUE_VARIANCES * (n_shapes - 1))
    shapes = (mean.ravel() + coefficients @ modes).reshape(n_shapes, N_VERTICES, 3)
    poses = [SimilarityTransform(Rotation.random(random_state=seed + index), rng.uniform(-100, 100, 3))
             for index in range(n_shapes)]
    posed = np.stack([pose.apply(shape) for pose, shape in zip(poses, shapes)])
    return mean, modes.reshape(3, N_VERTICES, 3), faces, posed


@pytest.fixture(scope="module")
def population():
    return synthetic_population()


@pytest.fixture(scope="module")
def model(population):
    _, _, faces, shapes = population
    return ShapeModel.build(shapes, faces, landmark_vertices=[0, 5, 9], landmark_names=("a", "b", "c"),
                            metadata={"source": "synthetic"})


def test_build_recovers_mean_modes_and_variances(population, model):
    true_mean, true_modes, _, _ = population
    assert model.n_modes == 3
    np.testing.assert_allclose(model.variances, TRUE_VARIANCES, rtol=1e-8)
    np.testing.assert_allclose(model.standard_deviations, np.sqrt(TRUE_VARIANCES), rtol=1e-8)
    # The model frame is the true frame up to one rigid motion.
    to_true = register_similarity(model.mean, true_mean, with_scale=False)
    np.testing.assert_allclose(to_true.apply(model.mean), true_mean, atol=1e-7)
    np.testing.assert_allclose(model.mean.mean(axis=0), 0.0, atol=1e-9)
    for mode, true_mode in zip(model.modes, true_modes):
        overlap = np.sum(to_true.rotation.apply(mode) * true_mode)
        assert abs(overlap) == pytest.approx(1.0, abs=1e-8)


def test_gpa_poses_map_shapes_onto_aligned(population):
    _, _, _, shapes = population
    aligned, poses, iterations = procrustes_align(shapes)
    assert iterations < 100
    for pose, shape, target in zip(poses, shapes, aligned):
        assert pose.scale == 1.0
        np.testing.assert_allclose(pose.apply(shape), target, atol=1e-9)


def test_gpa_is_rigid_so_size_stays_in_the_modes():
    rng = np.random.default_rng(3)
    base = rng.normal(size=(40, 3)) * 30.0
    shapes = np.stack([base * scale for scale in (0.9, 1.0, 1.1)])
    model = ShapeModel.build(shapes, ConvexHull(base).simplices)
    assert model.n_modes == 1
    np.testing.assert_allclose(model.mean, base - base.mean(axis=0), atol=1e-8)
    size_direction = (base - base.mean(axis=0)).ravel() / np.linalg.norm(base - base.mean(axis=0))
    assert abs(model.modes[0].ravel() @ size_direction) == pytest.approx(1.0, abs=1e-9)


def test_at_most_o_minus_1_modes_and_optional_limits():
    rng = np.random.default_rng(1)
    shapes = rng.normal(size=(5, 30, 3)) * 10.0
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    assert ShapeModel.build(shapes, faces).n_modes == 4
    assert ShapeModel.build(shapes, faces, n_modes=2).n_modes == 2
    full = ShapeModel.build(shapes, faces)
    fraction = full.variances[0] / full.variances.sum()
    assert ShapeModel.build(shapes, faces, variance_fraction=fraction).n_modes == 1
    assert ShapeModel.build(shapes, faces, variance_fraction=fraction + 1e-6).n_modes == 2
    np.testing.assert_allclose(np.sum(full.explained_variance_ratio), 1.0)


def test_instance_follows_eq2_with_missing_trailing_weights(model):
    np.testing.assert_array_equal(model.instance(), model.mean)
    np.testing.assert_allclose(model.instance([2.0]), model.mean + 2.0 * model.modes[0])
    np.testing.assert_allclose(model.instance([2.0, 0.0, 0.0]), model.instance([2.0]))
    weights = np.array([3.0, -1.0, 0.5])
    np.testing.assert_allclose(model.landmarks(weights), model.instance(weights)[[0, 5, 9]])
    np.testing.assert_allclose(model.landmark("b", weights), model.instance(weights)[5])
    mesh = model.mesh(weights)
    assert isinstance(mesh, trimesh.Trimesh)
    np.testing.assert_allclose(mesh.vertices, model.instance(weights))


def test_fit_recovers_weights_and_pose(model):
    rng = np.random.default_rng(7)
    weights = rng.normal(size=3) * model.standard_deviations
    pose = SimilarityTransform(Rotation.random(random_state=11), np.array([10.0, -200.0, 35.0]))
    fitted_weights, fitted_pose = model.fit(pose.apply(model.instance(weights)))
    np.testing.assert_allclose(fitted_weights, weights, atol=1e-6)
    np.testing.assert_allclose(fitted_pose.as_matrix(), pose.as_matrix(), atol=1e-8)


def test_save_load_round_trip_is_exact_and_deterministic(model, tmp_path):
    first = model.save(tmp_path / "model.npz")
    loaded = ShapeModel.load(first)
    for name in ("mean", "modes", "variances", "faces", "landmark_vertices"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
        assert getattr(loaded, name).dtype.kind == getattr(model, name).dtype.kind
    assert loaded.landmark_names == model.landmark_names
    assert loaded.subjects == model.subjects
    assert loaded.metadata == model.metadata
    second = model.save(tmp_path / "again.npz")
    assert first.read_bytes() == second.read_bytes()


def test_crop_keeps_slab_and_largest_component():
    big = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    small = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    small.apply_translation([50.0, 0.0, -18.0])
    both = trimesh.util.concatenate([big, small])
    kept, faces = crop_distal(both.vertices, both.faces, axis=[0, 0, 2.0], length_mm=15.0)
    vertices = both.vertices[kept]
    # Only the big sphere's vertices (ids below its count) and only the slab.
    assert kept.max() < len(big.vertices)
    assert np.all(vertices[:, 2] <= both.vertices[:, 2].min() + 15.0)
    assert np.all(np.diff(kept) > 0)
    assert faces.min() == 0 and faces.max() == len(kept) - 1
    cropped = trimesh.Trimesh(vertices, faces, process=False)
    assert len(cropped.split(only_watertight=False)) == 1
    # The rule depends only on the mean: the kept faces are original faces, reindexed.
    original_faces = {tuple(face) for face in both.faces.tolist()}
    assert all(tuple(face) in original_faces for face in kept[faces].tolist())


@pytest.mark.parametrize("call, match", [
    (lambda p: ShapeModel.build(p[3][:, :, :2], p[2]), "shapes"),
    (lambda p: ShapeModel.build(np.where(np.arange(3) == 0, np.nan, p[3]), p[2]), "shapes"),
    (lambda p: ShapeModel.build(p[3][:1], p[2]), "shapes"),
    (lambda p: ShapeModel.build(p[3], p[2] + N_VERTICES), "faces"),
    (lambda p: ShapeModel.build(p[3], p[2], subjects=("a", "b")), "subjects"),
    (lambda p: ShapeModel.build(p[3], p[2], variance_fraction=1.5), "variance_fraction"),
    (lambda p: ShapeModel.build(p[3], p[2], n_modes=0), "n_modes"),
    (lambda p: ShapeModel.build(p[3], p[2], landmark_vertices=[0, 1], landmark_names=("a",)),
     "landmark_vertices"),
    (lambda p: ShapeModel(p[0], np.stack([p[1][0], p[1][0]]), [2.0, 1.0], p[2]), "modes"),
    (lambda p: ShapeModel(p[0], p[1][:2], [1.0, 2.0], p[2]), "variances"),
    (lambda p: crop_distal(p[0], p[2], axis=[0, 0, 0]), "axis"),
    (lambda p: crop_distal(p[0], p[2], axis=[0, 0, 1], length_mm=-1), "length_mm"),
])
def test_bad_input_raises_naming_the_argument(population, call, match):
    with pytest.raises(ValueError, match=match):
        call(population)


def test_bad_model_calls_raise_naming_the_argument(model, tmp_path):
    with pytest.raises(ValueError, match="weights"):
        model.instance(np.zeros(model.n_modes + 1))
    with pytest.raises(ValueError, match="weights"):
        model.instance([np.nan])
    with pytest.raises(ValueError, match="shape"):
        model.fit(model.mean[:-1])
    with pytest.raises(ValueError, match="name"):
        model.landmark("nowhere")
    with pytest.raises(ValueError, match="path"):
        model.save(tmp_path / "model.pkl")
    with pytest.raises(ValueError, match="path"):
        ShapeModel.load(tmp_path / "missing.npz")


def test_default_model_is_embedded_and_complete():
    model = default_model()
    assert model.n_vertices == 1297 and len(model.faces) == 2565
    assert len(model.subjects) == 23 and model.n_modes == 22
    assert len(model.landmark_names) == 7
    assert "MPL-2.0" in model.metadata["licence"]
    assert len(model.metadata["crop"]["kept_vertex_ids"]) == model.n_vertices
    np.testing.assert_allclose(model.mean.mean(axis=0), 0.0, atol=1e-9)
    # Mode 1 of a rigid (unscaled) model is mainly size: +3 sigma is bigger.
    bigger = model.instance([3 * model.standard_deviations[0]])
    smaller = model.instance([-3 * model.standard_deviations[0]])
    assert np.ptp(bigger, axis=0).prod() > np.ptp(smaller, axis=0).prod()


@needs_llp26
def test_default_model_crop_is_reproducible_and_fits_every_training_subject():
    model = default_model()
    subjects, whole_shapes, whole_faces = load_femurs(lower_limb_dir())
    assert subjects == model.subjects
    whole_mean = procrustes_align(whole_shapes)[0].mean(axis=0)
    kept, faces = crop_distal(whole_mean, whole_faces, axis=analyse_whole_femur(whole_mean).shaft_axis,
                              length_mm=model.metadata["crop"]["length_mm"])
    np.testing.assert_array_equal(kept, model.metadata["crop"]["kept_vertex_ids"])
    np.testing.assert_array_equal(faces, model.faces)
    assert len(trimesh.Trimesh(model.mean, model.faces, process=False).split(only_watertight=False)) == 1
    for subject in ("S01", "S12", "S23"):
        vertices = whole_shapes[subjects.index(subject)][kept]
        weights, pose = model.fit(vertices)
        residual = pose.apply(model.instance(weights)) - vertices
        assert np.sqrt(np.mean(np.sum(residual ** 2, axis=1))) < 1e-6
        assert np.linalg.norm(weights) < 4 * np.linalg.norm(model.standard_deviations)
