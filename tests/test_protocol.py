"""The paper's protocol (femtrack_core.validation.protocol): the static and flexion variants.

Small images (512 px) and coarse voxels (1 mm) keep this to well under a
minute; the squat variant and the accuracy regression run are in
``test_accuracy.py``, the full protocol is ``make benchmark``. Skipped
without the llp26 data.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.datasets.shared_data import lower_limb_dir

pytestmark = pytest.mark.skipif(lower_limb_dir() is None, reason="../shared/data/llp26-lower-limb is absent")

PATIENT = "S05"


@pytest.fixture(scope="module")
def ssm(tmp_path_factory):
    from femtrack_core.validation.protocol import benchmark_ssm
    return benchmark_ssm(["S05", "S13", "S21"], tmp_path_factory.mktemp("ssm"))


@pytest.fixture(scope="module")
def patient(ssm):
    from femtrack_core.validation.protocol import load_patient
    return load_patient(PATIENT, ssm)


@pytest.fixture(scope="module")
def config():
    from femtrack_core.validation.protocol import ProtocolConfig
    return ProtocolConfig(n_frames=2, image_size=512, voxel_mm=(1.0, 1.0, 1.0))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("protocol")


@pytest.fixture(scope="module")
def static(patient, config, cache):
    from femtrack_core.validation.protocol import record
    return record(patient, "static", config, cache_dir=cache)


def test_patient_is_held_out_and_its_ct_shape_is_the_cropped_femur(ssm, patient):
    from femtrack_core.validation.protocol import load_patient
    assert PATIENT not in ssm.subjects
    assert patient.ct_model.n_modes == 0 and np.array_equal(patient.ct_model.faces, ssm.faces)
    kept = np.asarray(ssm.metadata["crop"]["kept_vertex_ids"])
    np.testing.assert_allclose(patient.rest_pose.apply(patient.ct_model.mean),
                               np.asarray(patient.whole_femur.vertices)[kept], atol=1e-9)
    # Anatomical X runs lateral -> medial: towards -x in the data frame (x lateral).
    assert patient.anatomical_frame.rotation.apply([1.0, 0.0, 0.0])[0] < -0.9
    with pytest.raises(ValueError, match="subject: expected a subject held out"):
        load_patient(ssm.subjects[0], ssm)


def test_static_variant_turns_the_views_about_the_ml_axis_and_keeps_the_femur(patient, config, static):
    sequence = static.sequence("L0-F")
    assert [f.index for f in sequence.frames] == [0, 1]
    assert sequence.frames[1].stamp == pytest.approx(config.frame_interval_s)
    np.testing.assert_allclose(sequence.frames[1].true_pose.as_matrix(), patient.rest_pose.as_matrix())
    first, second = (f.views[1] for f in sequence.frames)
    axes = [np.column_stack([v.detector_u, v.detector_v, v.normal]) for v in (first, second)]
    turn = Rotation.from_matrix(axes[1] @ axes[0].T)
    assert np.degrees(turn.magnitude()) == pytest.approx(config.step_deg, abs=1e-6)
    ml_axis = patient.anatomical_frame.rotation.apply([1.0, 0.0, 0.0])
    assert abs(turn.as_rotvec() @ ml_axis) / turn.magnitude() == pytest.approx(1.0, abs=1e-9)
    # Every view turns about the same axis through the knee centre: it stays put.
    for view_0, view_1 in zip(sequence.frames[0].views, sequence.frames[1].views):
        assert np.linalg.norm(view_0.source - patient.knee_centre) == pytest.approx(
            np.linalg.norm(view_1.source - patient.knee_centre))
    assert sequence.frames[0].images[0].dtype == np.uint8 and sequence.frames[0].images[0].shape == (512, 512)
    # L0 is shared by both set-ups, clicks included.
    other = static.sequence("L0-L10")
    np.testing.assert_array_equal(other.clicks[0], sequence.clicks[0])
    np.testing.assert_array_equal(other.frames[0].images[0], sequence.frames[0].images[0])
    truth = sequence.frames[0].views[0].project(sequence.frames[0].true_pose.apply(patient.ct_model.landmarks()))
    assert 0.5 < np.std(sequence.clicks[0] - truth) < 4.0  # 2 px noise
    with pytest.raises(ValueError, match="setup"):
        static.sequence("L10-F")


def test_cache_returns_the_same_images(patient, config, cache, static):
    from femtrack_core.validation.protocol import record
    again = record(patient, "static", config, cache_dir=cache)
    for name in static.images:
        np.testing.assert_array_equal(again.images[name], static.images[name])


def test_flexion_variant_moves_the_knee_in_a_static_rig(patient, config, cache):
    from femtrack_core.validation.protocol import record
    flexion = record(patient, "flexion", config, cache_dir=cache)
    sequence = flexion.sequence("L0-L10")
    views = [f.views for f in sequence.frames]
    np.testing.assert_array_equal(views[0][0].source, views[1][0].source)
    poses = [f.true_pose for f in sequence.frames]
    moved = np.linalg.norm(poses[1].translation - poses[0].translation)
    assert 0.0 < moved < 15.0
    assert not np.array_equal(sequence.frames[0].images[0], sequence.frames[1].images[0])


def test_a_ct_shape_segmented_from_the_voxels_lies_just_outside_the_true_femur(patient, tmp_path):
    from femtrack_core.silhouette import MeshTopology
    from femtrack_core.ssm import load_model
    from femtrack_core.validation.evaluation import signed_surface_distances
    from femtrack_core.validation.shapes import ct_shape_from_voxels, mesh_model_anatomical_frame
    mesh_path, landmarks_path = ct_shape_from_voxels(patient, (1.0, 1.0, 1.0), tmp_path)
    model = load_model(mesh_path, landmarks_path)  # as the node loads -p model_path / model_landmarks
    MeshTopology.from_faces(model.faces, model.n_vertices)
    in_world = model.source_frame.apply(model.mean)
    distances = signed_surface_distances(in_world, patient.whole_femur)
    # The bone threshold is below the middle of the soft tissue-to-cortex step: a few tenths of a mm outside.
    assert 0.1 < np.mean(distances) < 0.8 and np.percentile(np.abs(distances), 95) < 1.5
    # Cropped as the CT shape: no higher along the long axis.
    long_axis = np.asarray(patient.ct_model.metadata["anatomy"]["long_axis"])
    top = (patient.rest_pose.apply(patient.ct_model.mean) @ long_axis).max()
    assert (in_world @ long_axis).max() <= top + 1e-6
    # Its landmarks are the nearest vertices to the true ones (of a 12000-triangle reduction: edges of ~2 mm,
    # longer where the surface is flat); the evaluation frame is the CT shape's.
    true_landmarks = patient.rest_pose.apply(patient.ct_model.landmarks())
    assert np.linalg.norm(model.source_frame.apply(model.landmarks()) - true_landmarks, axis=1).max() < 3.5
    frame = mesh_model_anatomical_frame(model, patient)
    np.testing.assert_allclose(model.source_frame.apply(frame.apply(np.eye(3))),
                               patient.rest_pose.apply(patient.anatomical_frame.apply(np.eye(3))), atol=1e-9)


def test_a_deformed_femur_moves_by_the_asked_rms_and_leaves_the_ssm_s_span(ssm, patient):
    from femtrack_core.validation.shapes import deformed_patient, displacement_summary

    def residual(shape):
        weights, pose = ssm.fit(shape)
        return np.sqrt(np.mean(np.sum((pose.apply(ssm.instance(weights)) - shape) ** 2, axis=1)))

    deformed = deformed_patient(patient, 1.5, seed=0)
    summary = displacement_summary(patient, deformed)
    assert summary["rms_mm"] == pytest.approx(1.5) and summary["max_mm"] < 6.0
    assert deformed.whole_femur.is_watertight and deformed.whole_femur.volume > 0
    kept = np.asarray(ssm.metadata["crop"]["kept_vertex_ids"])
    np.testing.assert_allclose(deformed.rest_pose.apply(deformed.ct_model.mean),
                               np.asarray(deformed.whole_femur.vertices)[kept], atol=1e-9)
    # Much of the displacement is outside what the SSM can represent.
    assert residual(deformed.ct_model.mean) > residual(patient.ct_model.mean) + 0.2
    np.testing.assert_allclose(deformed_patient(patient, 1.5, seed=0).ct_model.mean, deformed.ct_model.mean)
    with pytest.raises(ValueError, match="rms_mm"):
        deformed_patient(patient, 0.0)
