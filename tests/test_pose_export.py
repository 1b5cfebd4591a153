"""Landmark files in, pose CSV and Autoscoper .tra out."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core import pose_export as pe
from femtrack_core.transform import SimilarityTransform

NAMES = ["p", "q", "r"]


@pytest.mark.parametrize("suffix", [".csv", ".yaml"])
def test_landmarks_round_trip(tmp_path, suffix):
    a = np.array([[1.0, 2.0], [3.5, 4.25], [5.0, 6.0]])
    b = a + 100
    path = pe.write_landmarks(tmp_path / f"clicks{suffix}", NAMES, a, b)
    got_a, got_b = pe.read_landmarks(path, NAMES[::-1])
    np.testing.assert_allclose(got_a, a[::-1])
    np.testing.assert_allclose(got_b, b[::-1])


def test_landmark_errors(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("name,view,u,v\np,a,1,2\np,b,1,2\nq,a,1,2\n")
    # q is hidden in view b: NaN there.
    a, b = pe.read_landmarks(path, ["p", "q"])
    np.testing.assert_array_equal(a, [[1, 2], [1, 2]]) and np.testing.assert_array_equal(b[0], [1, 2])
    assert np.isnan(b[1]).all()
    with pytest.raises(ValueError, match="unknown landmark\\(s\\) q"):
        pe.read_landmarks(path, ["p"])
    path.write_text("name,view,u,v\n")
    with pytest.raises(ValueError, match="no landmark clicked"):
        pe.read_landmarks(path, ["p"])
    path.write_text("name,view,u,v\np,c,1,2\n")
    with pytest.raises(ValueError, match="view"):
        pe.read_landmarks(path, ["p"])
    path.write_text("name,view,u,v\np,a,1,2\np,a,3,4\n")
    with pytest.raises(ValueError, match="twice"):
        pe.read_landmarks(path, ["p"])


def _poses():
    return [SimilarityTransform(Rotation.from_euler("xyz", [10, -20, 30], degrees=True), [1, 2, 3], 1.0),
            None,
            SimilarityTransform(Rotation.from_euler("xyz", [-5, 60, 170], degrees=True), [-40, 5.5, 900], 1.02)]


def test_pose_csv_round_trip_and_stated_euler_convention(tmp_path):
    path = pe.write_pose_csv(tmp_path / "poses.csv", [0.0, 0.1, 0.2], _poses())
    times, poses = pe.read_pose_csv(path)
    np.testing.assert_allclose(times, [0.0, 0.1, 0.2])
    assert poses[1] is None
    for got, want in zip(poses[::2], _poses()[::2]):
        np.testing.assert_allclose(got.as_matrix(), want.as_matrix(), atol=1e-7)
    header, first = path.read_text().splitlines()[:2]
    assert header.split(",") == list(pe.POSE_COLUMNS)
    values = [float(v) for v in first.split(",")]
    # Extrinsic x, then y, then z: R = Rz Ry Rx, written out.
    x, y, z = np.radians(values[8:11])
    rx = np.array([[1, 0, 0], [0, np.cos(x), -np.sin(x)], [0, np.sin(x), np.cos(x)]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rz = np.array([[np.cos(z), -np.sin(z), 0], [np.sin(z), np.cos(z), 0], [0, 0, 1]])
    np.testing.assert_allclose(rz @ ry @ rx, _poses()[0].rotation.as_matrix(), atol=1e-7)


def test_tra_is_row_major_with_nan_rows(tmp_path):
    path = pe.write_tra(tmp_path / "femur.tra", _poses())
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and lines[1] == ",".join(["NaN"] * 16)
    first = np.array([float(v) for v in lines[0].split(",")])
    np.testing.assert_allclose(first[[3, 7, 11]], [1, 2, 3])          # translation closes each row
    np.testing.assert_allclose(first[12:], [0, 0, 0, 1])
    back = pe.read_tra(path)
    assert back[1] is None
    np.testing.assert_allclose(back[2].as_matrix(), _poses()[2].as_matrix(), atol=1e-12)
