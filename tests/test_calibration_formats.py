"""Calibration readers: a 3D point lands on the same pixel through each format's own equations and our view."""

import numpy as np
import pytest

from femtrack_core import calibration_formats as cf
from femtrack_core.geometry import XRayView
from femtrack_core.datasets.shared_data import jtml_dir

K = np.array([[4500.0, 0.0, 400.0], [0.0, 4520.0, 580.0], [0.0, 0.0, 1.0]])
ANGLES = np.radians([20.0, -35.0, 10.0])
POINTS = np.array([[0.0, 0.0, 0.0], [30.0, -20.0, 15.0], [-45.0, 10.0, -25.0], [5.0, 40.0, 60.0]])


def _rotation():
    a, b, c = ANGLES
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


R = _rotation()
T = np.array([30.0, -120.0, 1300.0])


def _opencv_pixels(points):
    """The OpenCV pinhole written out: x_c = R X + t, u = fx x/z + cx, v = fy y/z + cy."""
    camera = points @ R.T + T
    return np.column_stack([K[0, 0] * camera[:, 0] / camera[:, 2] + K[0, 2],
                            K[1, 1] * camera[:, 1] / camera[:, 2] + K[1, 2]])


def _krt_text():
    def rows(m):
        return "\n".join(",".join(repr(float(x)) for x in row) for row in m)

    return (f"image size\n1024,1024\n\ncamera matrix\n{rows(K)}\n\nrotation\n{rows(R)}\n\n"
            f"translation\n" + "\n".join(repr(float(x)) for x in T) + "\n")


@pytest.mark.parametrize("reader", [cf.read_camcal, cf.read_mayacam2])
def test_camcal_and_mayacam_project_like_the_opencv_pinhole(tmp_path, reader):
    path = tmp_path / "cam.txt"
    path.write_text(_krt_text())
    view = reader(path)
    assert view.image_size == (1024, 1024)
    np.testing.assert_allclose(view.project(POINTS), _opencv_pixels(POINTS), atol=1e-6)


def test_camcal_round_trip(tmp_path):
    path = tmp_path / "cam.txt"
    path.write_text(_krt_text())
    view = cf.read_camcal(path)
    again = cf.read_camcal(cf.write_camcal(tmp_path / "again.txt", view))
    np.testing.assert_allclose(again.project(POINTS), view.project(POINTS), atol=1e-6)


def _dlt_pixels(coefficients, points):
    """Hedrick's dlt_inverse written out."""
    L = coefficients
    w = points @ L[8:11] + 1.0
    return np.column_stack([(points @ L[0:3] + L[3]) / w, (points @ L[4:7] + L[7]) / w])


@pytest.mark.parametrize("origin", ["bottom-left", "top-left"])
def test_dlt_projects_like_the_dlt_equations(tmp_path, origin):
    rng = np.random.default_rng(3)
    # DLT coefficients of a real-looking camera: normalise an OpenCV P so that P[2, 3] = 1.
    projection = K @ np.column_stack([R, T])
    coefficients = (projection / projection[2, 3]).ravel()[:11]
    other = coefficients * (1 + 0.01 * rng.standard_normal(11))
    path = tmp_path / "dlt.csv"
    path.write_text("\n".join(f"{float(a)!r},{float(b)!r}" for a, b in zip(other, coefficients)) + "\n")
    view = cf.read_dlt(path, (1024, 1000), camera=1, origin=origin)
    expected = _dlt_pixels(coefficients, POINTS)
    if origin == "bottom-left":
        expected[:, 1] = (1000 - 1) - expected[:, 1]
    np.testing.assert_allclose(view.project(POINTS), expected, atol=1e-6)
    np.testing.assert_allclose(cf.view_to_dlt(view, origin=origin), coefficients, rtol=1e-9)
    written = cf.write_dlt(tmp_path / "out.csv", [view], origin=origin)
    np.testing.assert_allclose(cf.read_dlt(written, (1024, 1000), origin=origin).project(POINTS),
                               view.project(POINTS), atol=1e-6)


def test_yaml_round_trip_and_geometry(tmp_path):
    view = XRayView.from_source_and_centre([0, -1000, 0], [0, 200, 0], [0, 0, 1], 0.4, (640, 480))
    path = cf.write_yaml(tmp_path / "view.yaml", view)
    again = cf.read_yaml(path)
    np.testing.assert_allclose(again.source, view.source)
    np.testing.assert_allclose(again.project(POINTS), view.project(POINTS), atol=1e-9)
    # The central ray hits the image centre: the geometry, written independently.
    np.testing.assert_allclose(again.project([[0.0, 0.0, 0.0]]), [[319.5, 239.5]], atol=1e-9)


def test_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("image size\n1024,1024\n\ncamera matrix\n1,2\n")
    with pytest.raises(ValueError, match="bad.txt"):
        cf.read_camcal(bad)
    with pytest.raises(ValueError, match="format"):
        cf.read_calibration(bad, "maya")
    with pytest.raises(ValueError, match="11 rows"):
        cf.read_dlt(bad, (10, 10))
    with pytest.raises(ValueError, match="missing"):
        (tmp_path / "v.yaml").write_text("source: [0, 0, 0]\n")
        cf.read_yaml(tmp_path / "v.yaml")


@pytest.mark.skipif(jtml_dir() is None, reason="../shared/data/jtml-biplane-tka is absent")
def test_jtml_camcal_files_read():
    for index in (1, 2):
        view = cf.read_camcal(jtml_dir() / "Camcal" / f"Camcal{index}.txt")
        assert view.image_size == (1024, 1024)
        # The world origin (the calibration object) is ~1.3 m in front of each source.
        assert 1200 < np.linalg.norm(view.source) < 1500


@pytest.mark.skipif(jtml_dir() is None, reason="../shared/data/jtml-biplane-tka is absent")
def test_jtml_reference_positions_agree_between_cameras():
    """Both cameras' JT_EULER_312 translations are the same world point (the camera-frame convention)."""
    from femtrack_core.datasets.jtml import data as jtml

    views = tuple(cf.read_camcal(jtml_dir() / "Camcal" / f"Camcal{i}.txt") for i in (1, 2))
    poses = np.stack([jtml.read_jts(jtml_dir() / f"Cam{i}" / "fem_poses.jts")[:40] for i in (1, 2)])
    assert poses.shape == (2, 40, 6)
    distances, _ = jtml.consistency(views, poses)
    assert distances.max() < 0.01
    # ... and lie inside both images.
    for view, rows in zip(views, poses):
        centre = jtml.jts_to_world(rows[0], view).translation
        assert np.all(view.contains(view.project(centre[None])))
