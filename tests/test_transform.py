"""Known-answer tests of similarity transforms and their registration."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.transform import SimilarityTransform, refine_similarity_l1, register_similarity


def known_transform():
    return SimilarityTransform(Rotation.from_euler("xyz", [20, -35, 50], degrees=True), [10.0, -4.0, 7.5], 1.07)


def test_matrix_and_params_round_trip():
    transform = known_transform()
    again = SimilarityTransform.from_matrix(transform.as_matrix())
    np.testing.assert_allclose(again.as_matrix(), transform.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(SimilarityTransform.from_params(transform.as_params()).as_matrix(),
                               transform.as_matrix(), atol=1e-12)
    assert transform.as_quat()[3] > 0 or np.isclose(np.linalg.norm(transform.as_quat()), 1.0)


def test_inverse_and_composition():
    rng = np.random.default_rng(0)
    points = rng.normal(0, 30, (20, 3))
    a, b = known_transform(), SimilarityTransform(Rotation.from_rotvec([0.1, 0.2, -0.3]), [1, 2, 3], 0.9)
    np.testing.assert_allclose(a.inverse().apply(a.apply(points)), points, atol=1e-10)
    np.testing.assert_allclose((a * b).apply(points), a.apply(b.apply(points)), atol=1e-10)


def test_perturbed_rotates_about_model_origin():
    start = known_transform()
    moved = start.perturbed([0, 0, 30, 0, 0, 0, 0])
    # The model origin stays put; the scale and translation are unchanged.
    np.testing.assert_allclose(moved.apply(np.zeros((1, 3)))[0], start.translation)
    assert moved.scale == start.scale
    np.testing.assert_allclose(start.perturbed([0, 0, 0, 1, 2, 3, 0.1]).translation, start.translation + [1, 2, 3])


def test_register_similarity_recovers_known_transform():
    rng = np.random.default_rng(1)
    source = rng.normal(0, 40, (7, 3))
    truth = known_transform()
    estimate = register_similarity(source, truth.apply(source))
    np.testing.assert_allclose(estimate.as_matrix(), truth.as_matrix(), atol=1e-9)
    rigid = register_similarity(source, truth.apply(source), with_scale=False)
    assert rigid.scale == 1.0


def test_l1_refinement_resists_one_bad_landmark():
    rng = np.random.default_rng(2)
    source = rng.normal(0, 40, (7, 3))
    truth = known_transform()
    target = truth.apply(source)
    target[0] += [15.0, 0.0, 0.0]  # one badly clicked landmark
    least_squares = register_similarity(source, target)
    refined = refine_similarity_l1(source, target, least_squares)
    error = lambda t: np.abs(t.apply(source[1:]) - truth.apply(source[1:])).max()
    assert error(refined) < error(least_squares)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="source: expected at least 3 point pairs, got 2"):
        register_similarity(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="source: expected at least 3 non-collinear points"):
        register_similarity(np.outer(np.arange(5.0), [1, 0, 0]), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"target: expected shape \(4, 3\)"):
        register_similarity(np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="scale: expected a finite number > 0"):
        SimilarityTransform(Rotation.identity(), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="matrix: expected scale times a rotation"):
        SimilarityTransform.from_matrix(np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="translation: expected finite values"):
        SimilarityTransform(Rotation.identity(), [np.nan, 0, 0])
