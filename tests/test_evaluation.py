"""Known answers for the benchmark statistics (femtrack_core.validation.evaluation)."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core.validation.evaluation import (pose_error, kruskal_between, precision, signed_surface_distances,
                                      summarise_distances, summarise_errors)
from femtrack_core.transform import SimilarityTransform


def test_anatomical_error_reads_a_known_offset_in_the_true_frame():
    frame = SimilarityTransform(Rotation.from_euler("z", 90, degrees=True), np.array([1.0, 2.0, 3.0]))
    truth = SimilarityTransform(Rotation.from_euler("x", 30, degrees=True), np.array([10.0, 0.0, 0.0]))
    # Move the anatomical frame by 2 deg about its own X and 1.5 mm along its own Y.
    offset = SimilarityTransform(Rotation.from_euler("x", 2, degrees=True), np.array([0.0, 1.5, 0.0]))
    tracked = truth * frame * offset * frame.inverse()
    np.testing.assert_allclose(pose_error(tracked, truth, estimate_frame=frame, truth_frame=frame), [2, 0, 0, 0, 1.5, 0], atol=1e-9)
    np.testing.assert_allclose(pose_error(truth, truth, estimate_frame=frame, truth_frame=frame), np.zeros(6), atol=1e-9)


def test_precision_of_a_constant_offset_per_sequence_is_zero():
    errors = np.vstack([np.tile([1, 2, 3, 4, 5, 6], (5, 1)), np.tile([-1, 0, 1, 0, 2, 0], (4, 1))]).astype(float)
    ids = ["a"] * 5 + ["b"] * 4
    np.testing.assert_allclose(precision(errors, ids), 0.0, atol=1e-12)
    summary = summarise_errors(errors, ids)
    assert summary["n"] == 9
    assert summary["bias"]["rot_X"] == pytest.approx((5 - 4) / 9)
    assert summary["median_abs"]["rot_Y"] == pytest.approx(2.0)
    # A known spread around each sequence's mean: +-1 alternating has SD sqrt(n / (n - 1)).
    spread = np.tile([[1.0], [-1.0]], (3, 6))
    assert precision(spread + 7.0, ["s"] * 6) == pytest.approx(np.full(6, np.sqrt(6 / 5)))
    with pytest.raises(ValueError, match="sequence_ids"):
        precision(errors, ids[:-1])


def test_kruskal_wallis_between_identical_samples_finds_no_difference():
    sample = np.random.default_rng(1).normal(size=(20, 6))
    assert all(p == pytest.approx(1.0) for p in kruskal_between({"a": sample, "b": sample.copy()}).values())
    constant = {"a": np.ones((5, 2)), "b": np.ones((7, 2))}
    assert kruskal_between(constant) == {0: 1.0, 1: 1.0}
    shifted = kruskal_between({"a": sample, "b": sample + 10.0})
    assert all(p < 1e-6 for p in shifted.values())
    with pytest.raises(ValueError, match="groups"):
        kruskal_between({"a": sample})


def test_signed_distance_of_an_offset_sphere():
    true_sphere = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    shifted = trimesh.creation.icosphere(subdivisions=3, radius=20.0).vertices + [1.0, 0.0, 0.0]
    distances = signed_surface_distances(shifted, true_sphere)
    # Exact for a true sphere: |p - c| - r; the icosphere's facets are within 0.02 mm of it.
    expected = np.linalg.norm(shifted, axis=1) - 20.0
    np.testing.assert_allclose(distances, expected, atol=0.03)
    summary = summarise_distances(distances)
    assert abs(summary["mean"]) < 0.05 and summary["max_abs"] == pytest.approx(1.0, abs=0.03)
    inside = signed_surface_distances([[0.0, 0.0, 5.0], [0.0, 0.0, 25.0]], true_sphere)
    np.testing.assert_allclose(inside, [-15.0, 5.0], atol=0.03)
