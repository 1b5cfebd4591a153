"""Bit-for-bit reproducibility (femtrack_core.reproducible) and paper mode on emulated machines."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.kernels import posed_vertices
from femtrack_core.reproducible import det3, exp, inverse3, sin_cos_degrees, solve_spd, svd3
from femtrack_core.transform import euler_quaternions
from femtrack_ros.benchmarks.reproducibility import COMPILED_ALIKE, compare, run_variants


def test_sin_cos_degrees_match_numpy():
    angles = np.random.default_rng(0).uniform(-720.0, 720.0, 20000)
    sine, cosine = sin_cos_degrees(angles)
    exact = np.radians(angles.astype(np.longdouble))
    assert np.max(np.abs(sine - np.sin(exact))) < 3e-16 and np.max(np.abs(cosine - np.cos(exact))) < 3e-16
    sine, cosine = sin_cos_degrees([90.0, 180.0, -90.0])
    assert sine.tolist() == [1.0, 0.0, -1.0] and cosine.tolist() == [0.0, -1.0, 0.0]  # exact at right angles
    with pytest.raises(ValueError, match="angles: expected finite values"):
        sin_cos_degrees([np.nan])


def test_exp_matches_numpy_and_underflows_to_zero():
    values = np.random.default_rng(1).uniform(-700.0, 700.0, 20000)
    np.testing.assert_allclose(exp(values), np.exp(values), rtol=5e-16)
    assert exp([-746.0, -1e9]).tolist() == [0.0, 0.0] and exp([0.0])[0] == 1.0
    with pytest.raises(ValueError, match="values: expected finite values below 709"):
        exp([710.0])


def test_svd3_det3_inverse3_and_solve_spd_match_linalg():
    rng = np.random.default_rng(2)
    for matrix in [rng.normal(size=(3, 3)) for _ in range(20)] + [np.diag([3.0, -2.0, 1.0])]:
        u, singular, vt = svd3(matrix)
        reference = np.linalg.svd(matrix, compute_uv=False)
        np.testing.assert_allclose(singular, reference, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(u * singular @ vt, matrix, atol=1e-14)
        np.testing.assert_allclose(u.T @ u, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(vt @ vt.T, np.eye(3), atol=1e-14)
        assert det3(matrix) == pytest.approx(np.linalg.det(matrix), abs=1e-13)
        np.testing.assert_allclose(inverse3(matrix) @ matrix, np.eye(3), atol=1e-12)
    # Rank 1 and 0: u is still orthonormal.
    for matrix in (np.outer([1.0, 2.0, 3.0], [1.0, 0.0, 1.0]), np.zeros((3, 3))):
        u, singular, vt = svd3(matrix)
        np.testing.assert_allclose(u * singular @ vt, matrix, atol=1e-14)
        np.testing.assert_allclose(u.T @ u, np.eye(3), atol=1e-14)
    with pytest.raises(ValueError, match="matrix: expected an invertible matrix"):
        inverse3(np.ones((3, 3)))
    a = rng.normal(size=(22, 22))
    a = a @ a.T + np.eye(22)
    b = rng.normal(size=22)
    np.testing.assert_allclose(solve_spd(a, b), np.linalg.solve(a, b), rtol=1e-10)
    with pytest.raises(ValueError, match="matrix: expected a positive definite matrix"):
        solve_spd(-np.eye(3), np.ones(3))


def test_euler_quaternions_and_posed_vertices_match_scipy():
    rng = np.random.default_rng(3)
    angles = rng.uniform(-90.0, 90.0, (200, 3))
    ours = Rotation.from_quat(euler_quaternions(angles)).as_matrix()
    np.testing.assert_allclose(ours, Rotation.from_euler("xyz", angles, degrees=True).as_matrix(), atol=1e-15)
    vertices = rng.normal(0.0, 40.0, (50, 3))
    scales, translations = rng.uniform(0.9, 1.1, 200), rng.normal(0.0, 100.0, (200, 3))
    expected = scales[:, None, None] * np.einsum("pij,vj->pvi", ours, vertices) + translations[:, None]
    np.testing.assert_allclose(posed_vertices(vertices, ours, scales, translations), expected, atol=1e-12)
    with pytest.raises(ValueError, match=r"angles: expected shape \(..., 3\)"):
        euler_quaternions(np.zeros(2))


def test_paper_mode_is_bitwise_identical_on_emulated_machines(tmp_path):
    """The same paper-mode track (landmarks, GA, shape fit, GA per frame, from the images) in subprocesses
    that make OpenBLAS, NumPy and glibc pick other code and use 1 thread: the same poses, bit for bit."""
    results = run_variants(COMPILED_ALIKE, "scene", 2, tmp_path, cache_root=tmp_path, log=lambda line: None)
    lines = compare(results)
    assert all(line.endswith("bitwise identical") for line in lines), lines
    assert len(results[COMPILED_ALIKE[0]]["track"]["poses"]) == 2
