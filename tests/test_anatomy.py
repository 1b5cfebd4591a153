"""Known-answer tests of the landmarks and anatomical frame (femtrack_core.anatomy)."""

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core.anatomy import (LANDMARK_NAMES, analyse_whole_femur, anatomical_frame, clicked_origin_offset,
                                   clicked_turn_about_long_axis, find_landmarks, locate_landmarks, measure_shaft_axis,
                                   model_anatomical_frame, model_shaft_axis)
from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.ssm import default_model
from femtrack_core.transform import SimilarityTransform

needs_llp26 = pytest.mark.skipif(lower_limb_dir() is None, reason="../shared/data/llp26-lower-limb not present")


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def anatomical_landmarks(model):
    """The mean model's landmarks in its anatomical frame, by name."""
    frame = model_anatomical_frame(model)
    return dict(zip(LANDMARK_NAMES, frame.inverse().apply(model.landmarks())))


def test_default_model_has_the_seven_named_landmarks(model):
    assert model.landmark_names == LANDMARK_NAMES
    assert len(set(model.landmark_vertices.tolist())) == 7


def test_landmarks_have_anatomical_geometry(anatomical_landmarks):
    lm = anatomical_landmarks
    # Origin mid-epicondylar, X along the transepicondylar axis: lateral -X, medial +X.
    np.testing.assert_allclose(lm["lateral_epicondyle"] + lm["medial_epicondyle"], 0.0, atol=1e-9)
    np.testing.assert_allclose(lm["medial_epicondyle"][1], 0.0, atol=1e-9)
    assert 60.0 < lm["medial_epicondyle"][0] - lm["lateral_epicondyle"][0] < 110.0
    for side, sign in (("lateral", -1), ("medial", 1)):
        # Condyle landmarks on their own side of the midline.
        assert sign * lm[f"{side}_condyle_distal"][0] > 5.0
        assert sign * lm[f"{side}_condyle_posterior"][0] > 5.0
        # Distal points 15-40 mm below the epicondyles, posterior points behind them.
        assert -40.0 < lm[f"{side}_condyle_distal"][2] < -15.0
        assert lm[f"{side}_condyle_posterior"][1] < -15.0
    # The trochlear groove is anterior, between the condyles, near the epicondylar height.
    groove = lm["trochlear_groove"]
    assert groove[1] > 20.0 and abs(groove[0]) < 15.0 and abs(groove[2]) < 10.0


def test_model_frame_orientation_matches_the_data(model):
    """LLP26 data (and the model frame): +x lateral, +y posterior, +z proximal."""
    rotation = model_anatomical_frame(model).rotation.as_matrix()
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    medial, anterior, proximal = rotation.T
    assert medial[0] < -0.9 and anterior[1] < -0.9 and proximal[2] > 0.9
    head = np.array(model.metadata["anatomy"]["femoral_head_centre_mm"])
    head_in_frame = model_anatomical_frame(model).inverse().apply(head[None])[0]
    np.testing.assert_allclose(head_in_frame[:2], 0.0, atol=1e-9)
    assert 350.0 < head_in_frame[2] < 480.0


def test_anatomical_frame_recovers_a_known_pose():
    local = np.array([[-40, 0, 0], [40, 0, 0], [-22, 5, -28], [22, 5, -30],
                      [-25, -25, -6], [24, -27, -6], [-3, 32, -4]], dtype=float)
    truth = SimilarityTransform(Rotation.from_euler("xyz", [20, -35, 110], degrees=True), np.array([5., 80., -9.]))
    frame = anatomical_frame(truth.apply(local), truth.rotation.apply([0.0, 0.0, 3.0]))
    assert frame.scale == 1.0
    np.testing.assert_allclose(frame.as_matrix(), truth.as_matrix(), atol=1e-12)


def test_landmarks_are_invariant_to_a_rigid_motion(model):
    axes = model.metadata["anatomy"]
    motion = SimilarityTransform(Rotation.from_rotvec([0.3, -1.2, 0.7]), np.array([100.0, -40.0, 20.0]))
    ids, long_axis = locate_landmarks(
        motion.apply(model.mean), model.faces, head_centre=motion.apply([axes["femoral_head_centre_mm"]])[0],
        long_axis=motion.rotation.apply(axes["shaft_axis"]), medial=motion.rotation.apply(axes["medial_axis"]))
    np.testing.assert_array_equal(ids, model.landmark_vertices)
    np.testing.assert_allclose(long_axis, motion.rotation.apply(axes["long_axis"]), atol=1e-12)


def test_find_landmarks_in_the_models_own_axes_is_a_fixed_point(model):
    axes = model.metadata["anatomy"]
    ids = find_landmarks(model.mean, model.faces, long_axis=axes["long_axis"], medial=axes["medial_axis"])
    np.testing.assert_array_equal(ids, model.landmark_vertices)


@needs_llp26
def test_whole_femur_axes_of_a_left_femur():
    vertices = trimesh.load(lower_limb_dir() / "S01_femur.ply", process=False).vertices
    axes = analyse_whole_femur(vertices)
    assert 18.0 < axes.head_radius < 30.0
    assert axes.head_centre[2] > vertices[:, 2].max() - 2 * axes.head_radius
    assert axes.shaft_axis[2] > 0.95 and axes.medial[0] < -0.8 and axes.anterior[1] < -0.8
    assert abs(axes.shaft_axis @ axes.medial) < 1e-12


@needs_llp26
def test_a_mirrored_right_femur_is_rejected():
    vertices = trimesh.load(lower_limb_dir() / "S01_femur.ply", process=False).vertices * [-1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="vertices: expected a left femur"):
        analyse_whole_femur(vertices)


def _distal_femur_like(shaft_top_mm: float, rotation: Rotation):
    """Surface points of a shaft (radius 13 mm) on wide condyles (an ellipsoid 80 x 60 x 50 mm), turned."""
    turns = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    heights = np.arange(35.0, shaft_top_mm, 2.0)
    shaft = np.column_stack([13.0 * np.cos(np.tile(turns, len(heights))), 13.0 * np.sin(np.tile(turns, len(heights))),
                             np.repeat(heights, len(turns))])
    condyles = trimesh.creation.icosphere(subdivisions=3).vertices * [40.0, 30.0, 25.0] + [0.0, 5.0, 25.0]
    return rotation.apply(np.vstack([shaft, condyles]))


def test_the_shaft_axis_of_a_distal_femur_is_the_line_of_its_shaft():
    rotation = Rotation.from_rotvec([0.3, -0.5, 0.2])
    axis = rotation.apply([0.0, 0.0, 1.0])
    vertices = _distal_femur_like(120.0, rotation)
    # The distal end: the wider one, or where given points lie; then the axis points proximally.
    for distal_points in (None, vertices[vertices @ axis < 5.0]):
        measured = measure_shaft_axis(vertices, distal_points)
        assert np.degrees(np.arccos(measured @ axis)) < 0.5
    mirror = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(measure_shaft_axis(vertices * mirror), measured * mirror, atol=1e-9)
    # Condyles with 30 mm of shaft above them have no shaft to measure.
    assert measure_shaft_axis(_distal_femur_like(70.0, rotation)) is None


def test_a_shape_models_stored_shaft_axis_is_used_and_a_known_shapes_is_measured(model):
    stored = np.asarray(model.metadata["anatomy"]["shaft_axis"])
    np.testing.assert_allclose(model_shaft_axis(model), stored / np.linalg.norm(stored))
    metadata = {"anatomy": {key: value for key, value in model.metadata["anatomy"].items() if key != "shaft_axis"}}
    known = dataclasses.replace(model, modes=np.zeros((0, model.n_vertices, 3)), variances=np.zeros(0),
                                metadata=metadata)
    measured = model_shaft_axis(known)
    # The mean's distal shaft, against the axis of the middle of the whole femurs' shafts.
    assert np.degrees(np.arccos(measured @ stored / np.linalg.norm(stored))) < 15.0
    # Without epicondyle landmarks it may not be a femur (an implant's longest extent is medio-lateral): no axis.
    names = tuple(f"point_{i}" for i in range(len(known.landmark_names)))
    assert model_shaft_axis(dataclasses.replace(known, landmark_names=names)) is None
    # Nor if the line it measures runs along the epicondyles (landmarks at the two ends of the bone).
    height = known.mean @ measured
    ends = known.landmark_vertices.copy()
    ends[:2] = [np.argmin(height), np.argmax(height)]
    assert model_shaft_axis(dataclasses.replace(known, landmark_vertices=ends)) is None


@needs_llp26
def test_an_instances_long_axis_runs_to_its_own_femoral_head():
    """S14 held out: with the mean's long axis its frame is 3.5 / 3.8 deg off about X / Y, with its own head < 1.5."""
    from femtrack_core.datasets.build_ssm import build_distal_femur_model
    from femtrack_core.validation.protocol import load_patient

    held_out = build_distal_femur_model(lower_limb_dir(), exclude=["S14"])
    patient = load_patient("S14", held_out)
    weights, pose = held_out.fit(patient.ct_model.mean)
    anatomy = held_out.metadata["anatomy"]
    means_axis = dataclasses.replace(held_out, metadata={**held_out.metadata, "anatomy": {
        key: value for key, value in anatomy.items() if key != "femoral_head_centre_modes_mm"}})

    def error_deg(shape_model):
        frame = pose * model_anatomical_frame(shape_model, weights)
        return np.degrees(np.abs((patient.anatomical_frame.rotation.inv() * frame.rotation).as_euler("xyz")))

    own, means = error_deg(held_out), error_deg(means_axis)
    assert own[:2].max() < 1.5 and means[:2].min() > 3.0, (own, means)
    # The mean's own head gives the stored long axis; a mirrored model's instance has the mirrored axis.
    np.testing.assert_allclose(model_anatomical_frame(held_out, np.zeros(3)).rotation.as_matrix(),
                               model_anatomical_frame(held_out).rotation.as_matrix(), atol=1e-9)
    reflect = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(model_anatomical_frame(held_out.mirrored(), weights).rotation.as_matrix()[:, 2],
                               model_anatomical_frame(held_out, weights).rotation.as_matrix()[:, 2] * reflect,
                               atol=1e-9)


def test_bad_input_raises_naming_the_argument(model):
    landmarks = model.landmarks()
    with pytest.raises(ValueError, match="landmarks"):
        anatomical_frame(landmarks[:6], [0, 0, 1])
    with pytest.raises(ValueError, match="long_axis"):
        anatomical_frame(landmarks, [0, 0, 0])
    with pytest.raises(ValueError, match="long_axis"):
        anatomical_frame(landmarks, [np.nan, 0, 1])
    transepicondylar = landmarks[1] - landmarks[0]
    with pytest.raises(ValueError, match="landmarks: expected a direction not parallel"):
        anatomical_frame(landmarks, transepicondylar)
    with pytest.raises(ValueError, match="faces"):
        find_landmarks(model.mean, model.faces + model.n_vertices, long_axis=[0, 0, 1], medial=[-1, 0, 0])
    with pytest.raises(ValueError, match="medial"):
        find_landmarks(model.mean, model.faces, long_axis=[0, 0, 1], medial=[0, 0, 2])
    with pytest.raises(ValueError, match="vertices"):
        analyse_whole_femur(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="vertices"):
        measure_shaft_axis(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="model"):
        model_anatomical_frame(dataclasses.replace(model, metadata={}))
    one_head_mode = {**model.metadata["anatomy"], "femoral_head_centre_modes_mm": [[0.0, 0.0, 1.0]]}
    with pytest.raises(ValueError, match=r"femoral_head_centre_modes_mm.*expected shape"):
        model_anatomical_frame(dataclasses.replace(model, metadata={**model.metadata, "anatomy": one_head_mode}),
                               np.zeros(2))


@pytest.mark.parametrize("side", ["left", "right"])
def test_clicked_epicondyles_turned_about_the_long_axis_are_measured(side):
    """Epicondyles turned 5 deg about the posed instance's long axis read +5 deg; both knees; NaN unclicked."""
    model = default_model() if side == "left" else default_model().mirrored()
    rng = np.random.default_rng(4)
    weights = rng.normal(0.0, 1.0, len(model.variances)) * np.sqrt(model.variances)
    pose = SimilarityTransform(Rotation.from_rotvec([0.3, -0.5, 1.1]), np.array([10.0, -20.0, 500.0]), 1.05)
    clicked = pose.apply(model.landmarks(weights))
    assert clicked_turn_about_long_axis(model, weights, pose, clicked) == pytest.approx(0.0, abs=1e-9)
    frame = pose * model_anatomical_frame(model, weights)
    long_axis = frame.rotation.apply([0.0, 0.0, 1.0])
    epicondyles = [LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]
    middle = clicked[epicondyles].mean(axis=0)
    turned = clicked.copy()
    turned[epicondyles] = middle + Rotation.from_rotvec(np.radians(5.0) * long_axis).apply(clicked[epicondyles] - middle)
    assert clicked_turn_about_long_axis(model, weights, pose, turned) == pytest.approx(5.0, abs=1e-6)
    turned[epicondyles[1]] = np.nan
    assert np.isnan(clicked_turn_about_long_axis(model, weights, pose, turned))
    with pytest.raises(ValueError, match="landmarks_3d: expected shape"):
        clicked_turn_about_long_axis(model, weights, pose, clicked[:5])


@pytest.mark.parametrize("side", ["left", "right"])
def test_clicked_epicondyles_moved_along_an_anatomical_axis_move_the_origin_by_as_much(side):
    """Both epicondyles moved 2 mm along the posed instance's anatomical Y read (0, 2, 0) mm; NaN unclicked."""
    model = default_model() if side == "left" else default_model().mirrored()
    rng = np.random.default_rng(5)
    weights = rng.normal(0.0, 1.0, len(model.variances)) * np.sqrt(model.variances)
    pose = SimilarityTransform(Rotation.from_rotvec([-0.4, 0.2, 0.9]), np.array([-15.0, 5.0, 480.0]), 0.95)
    clicked = pose.apply(model.landmarks(weights))
    np.testing.assert_allclose(clicked_origin_offset(model, weights, pose, clicked), 0.0, atol=1e-9)
    anterior = (pose * model_anatomical_frame(model, weights)).rotation.apply([0.0, 1.0, 0.0])
    epicondyles = [LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]
    moved = clicked.copy()
    moved[epicondyles] += 2.0 * anterior
    np.testing.assert_allclose(clicked_origin_offset(model, weights, pose, moved), [0.0, 2.0, 0.0], atol=1e-9)
    moved[epicondyles[0]] = np.nan
    assert np.all(np.isnan(clicked_origin_offset(model, weights, pose, moved)))
    with pytest.raises(ValueError, match="pose: expected SimilarityTransform"):
        clicked_origin_offset(model, weights, None, clicked)
