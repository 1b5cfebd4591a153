"""Known-answer tests of the X-ray view geometry and triangulation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.geometry import Rays, XRayView, pixels_to_rowcol, rowcol_to_pixels, triangulate


def make_view(angle_deg=0.0, size=(640, 480), spacing=(0.3, 0.4)):
    beam = Rotation.from_euler("z", angle_deg, degrees=True).apply([1.0, 0.0, 0.0])
    return XRayView.from_source_and_centre(-600.0 * beam, 400.0 * beam, (0, 0, 1), spacing, size)


def random_points(rng, n=50):
    return rng.uniform(-60.0, 60.0, (n, 3))


def test_project_back_project_round_trip():
    rng = np.random.default_rng(1)
    view = make_view(25.0)
    points = random_points(rng)
    pixels = view.project(points)
    rays = view.back_project(pixels)
    # Each point lies on the ray through its own projection.
    np.testing.assert_allclose(rays.distance_to(points), 0.0, atol=1e-9)
    np.testing.assert_allclose(rays.origins, np.broadcast_to(view.source, (50, 3)))
    # Detector points project onto themselves.
    np.testing.assert_allclose(view.project(view.pixels_to_world(pixels)), pixels, atol=1e-9)


def test_central_ray_hits_the_image_centre_and_magnification():
    view = make_view(0.0, size=(641, 481), spacing=(0.5, 0.5))
    np.testing.assert_allclose(view.project([[0.0, 0.0, 0.0]]), [[320.0, 240.0]], atol=1e-9)
    # 10 mm along +z (up) at the isocentre: magnification 1000/600, up = smaller v.
    pixel = view.project([[0.0, 0.0, 10.0]])[0]
    assert pixel[1] == pytest.approx(240.0 - 10.0 * (1000 / 600) / 0.5)
    assert view.source_to_detector_distance == pytest.approx(1000.0)


def test_projection_matrix_and_pinhole_round_trips():
    rng = np.random.default_rng(2)
    view = make_view(40.0)
    points = random_points(rng)
    projection = view.as_projection_matrix()
    homogeneous = np.column_stack([points, np.ones(len(points))]) @ projection.T
    assert np.all(homogeneous[:, 2] > 0)
    np.testing.assert_allclose(homogeneous[:, :2] / homogeneous[:, 2:], view.project(points), atol=1e-9)

    # A scaled, sign-flipped P describes the same view.
    rebuilt = XRayView.from_projection_matrix(-3.0 * projection, view.image_size, view.pixel_spacing[0])
    for name in ("source", "detector_origin", "detector_u", "detector_v", "pixel_spacing"):
        np.testing.assert_allclose(getattr(rebuilt, name), getattr(view, name), atol=1e-7)

    intrinsic, rotation, translation = view.as_pinhole()
    assert np.allclose(np.tril(intrinsic, -1), 0) and intrinsic[2, 2] == pytest.approx(1.0)
    assert np.all(np.diag(intrinsic) > 0)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    camera = points @ rotation.T + translation
    pixels = camera @ intrinsic.T
    np.testing.assert_allclose(pixels[:, :2] / pixels[:, 2:], view.project(points), atol=1e-8)
    # Focal length in pixels = source-to-detector distance / pixel pitch.
    assert intrinsic[0, 0] == pytest.approx(1000.0 / 0.3)
    again = XRayView.from_pinhole(intrinsic, rotation, translation, view.image_size, view.pixel_spacing[0])
    np.testing.assert_allclose(again.project(points), view.project(points), atol=1e-8)
    np.testing.assert_allclose(again.source, view.source, atol=1e-8)


def test_transformed_view_sees_the_rotated_scene():
    rng = np.random.default_rng(3)
    view = make_view(0.0)
    rotation = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    points = random_points(rng)
    np.testing.assert_allclose(view.transformed(rotation).project(points @ rotation.T),
                               view.project(points), atol=1e-9)


def test_pixel_order_conversions():
    pixels = np.array([[3.0, 7.0], [10.5, 2.0]])
    np.testing.assert_array_equal(pixels_to_rowcol(pixels), [[7.0, 3.0], [2.0, 10.5]])
    np.testing.assert_array_equal(rowcol_to_pixels(pixels_to_rowcol(pixels)), pixels)


def test_contains():
    view = make_view(0.0, size=(100, 50))
    inside = view.contains([[0, 0], [99, 49], [-0.6, 10], [50, 49.6]])
    np.testing.assert_array_equal(inside, [True, True, False, False])


def test_triangulate_exact_rays():
    rng = np.random.default_rng(4)
    view_a, view_b = make_view(0.0), make_view(90.0)
    points = random_points(rng, 7)
    estimate, gaps = triangulate(view_a.back_project(view_a.project(points)),
                                 view_b.back_project(view_b.project(points)))
    np.testing.assert_allclose(estimate, points, atol=1e-8)
    np.testing.assert_allclose(gaps, 0.0, atol=1e-8)


def test_triangulate_skew_rays_gives_midpoint_of_common_perpendicular():
    # Ray a along x at z = 0, ray b along y at z = 2: perpendicular from (0,0,0) to (0,0,2).
    rays_a = Rays(np.array([[-5.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    rays_b = Rays(np.array([[0.0, -5.0, 2.0]]), np.array([[0.0, 1.0, 0.0]]))
    point, gap = triangulate(rays_a, rays_b)
    np.testing.assert_allclose(point, [[0.0, 0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(gap, [2.0])


def test_triangulate_noisy_clicks_error_is_bounded():
    rng = np.random.default_rng(5)
    view_a, view_b = make_view(0.0), make_view(90.0)
    points = random_points(rng, 200)
    noisy_a = view_a.project(points) + rng.normal(0, 2.0, (200, 2))
    noisy_b = view_b.project(points) + rng.normal(0, 2.0, (200, 2))
    estimate, gaps = triangulate(view_a.back_project(noisy_a), view_b.back_project(noisy_b))
    error = np.linalg.norm(estimate - points, axis=1)
    # 2 px at ~0.2 mm per pixel at the isocentre: errors of a few tenths of a mm.
    assert np.median(error) < 0.6 and error.max() < 2.5
    assert np.all(gaps >= 0)


def test_parallel_rays_raise():
    rays = Rays(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    shifted = Rays(np.array([[0.0, 0, 1], [1.0, 1, 1]]), np.array([[2.0, 0, 0], [0, 1.0, 0]]))
    with pytest.raises(ValueError, match="rays_a, rays_b: expected non-parallel ray pairs.*2 parallel"):
        triangulate(rays, shifted)


@pytest.mark.parametrize("kwargs, message", [
    (dict(source=[0, 0]), "source: expected shape"),
    (dict(source=[np.nan, 0, 0]), "source: expected finite values"),
    (dict(pixel_spacing=[0.3, 0.0]), "pixel_spacing: expected values > 0"),
    (dict(image_size=(0, 10)), "image_size: expected two integers >= 1"),
    (dict(detector_v=[1.0, 0.0, 0.0]), "detector_u, detector_v: expected non-parallel axes"),
    (dict(detector_u=[2.0, 0.0, 0.0]), "detector_u: expected a unit vector"),
    (dict(source=[0.0, 0.0, 0.0]), "source: expected a point off the detector plane"),
])
def test_bad_view_raises(kwargs, message):
    arguments = dict(source=[0, 0, -500.0], detector_origin=[0.0, 0.0, 0.0], detector_u=[1.0, 0, 0],
                     detector_v=[0, 1.0, 0], pixel_spacing=[0.3, 0.3], image_size=(10, 10))
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=message):
        XRayView(**arguments)


def test_bad_inputs_to_operations_raise():
    view = make_view()
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        view.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="points: expected points in front of the source, got 1"):
        view.project([[-700.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="pixels: expected finite values"):
        view.back_project([[np.nan, 1.0]])
    with pytest.raises(ValueError, match="projection: expected an invertible left 3x3 block"):
        XRayView.from_projection_matrix(np.zeros((3, 4)), (10, 10))
    with pytest.raises(ValueError, match="rotation: expected a proper rotation matrix"):
        XRayView.from_pinhole(np.eye(3), 2 * np.eye(3), np.zeros(3), (10, 10))
    with pytest.raises(ValueError, match="directions: expected non-zero vectors"):
        Rays(np.zeros((1, 3)), np.zeros((1, 3)))
