"""Silhouettes of a sphere and a cube from a point source against their analytic outlines."""

import numpy as np
import pytest
import trimesh

from femtrack_core.contours import mask_outline, render_mask
from femtrack_core.geometry import XRayView
from femtrack_core.silhouette import (MeshTopology, contour_edge_mask, contour_outline, contour_vertices,
                                     outer_contour_edges, outer_outline, sample_contour_edges)


def test_sphere_silhouette_matches_tangent_cone():
    radius, centre = 30.0, np.array([5.0, -3.0, 8.0])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    vertices = np.asarray(sphere.vertices) + centre
    topology = MeshTopology.from_faces(sphere.faces)
    source = np.array([-400.0, 50.0, -20.0])
    ids = contour_vertices(vertices, topology, source)
    assert len(ids) > 50
    # Analytic outline: the circle of tangency, where (X - c) . (X - S) = 0, i.e. the
    # angle at the source between the axis and the ray is asin(r / |c - S|).
    half_angle = np.arcsin(radius / np.linalg.norm(centre - source))
    axis = (centre - source) / np.linalg.norm(centre - source)
    rays = vertices[ids] - source
    angles = np.arccos(rays @ axis / np.linalg.norm(rays, axis=1))
    edge = np.mean(np.linalg.norm(np.diff(vertices[sphere.faces[:, :2]], axis=1)[:, 0], axis=1))
    tolerance = edge / np.linalg.norm(centre - source)  # one edge length, as an angle
    np.testing.assert_allclose(angles, half_angle, atol=tolerance)
    # The outline goes all the way round the axis.
    side = np.cross(axis, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    azimuth = np.arctan2(rays @ up, rays @ side)
    assert np.histogram(azimuth, bins=12, range=(-np.pi, np.pi))[0].min() > 0


def test_cube_contour_edges_are_the_hexagon():
    cube = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    vertices = np.asarray(cube.vertices)
    topology = MeshTopology.from_faces(cube.faces)
    # Seen from far along (1, 1, 1): faces +x, +y, +z are visible.
    source = np.array([10.0, 11.0, 12.0])
    edges = topology.edges[contour_edge_mask(vertices, topology, source)]
    # Each contour edge joins a visible face to a hidden one: exactly one of its
    # coordinates is constant at +1 and one at -1 along the edge.
    corners = vertices[edges]
    assert len(edges) == 6
    for a, b in corners:
        fixed = np.isclose(a, b)
        assert fixed.sum() == 2 and sorted(a[fixed]) == [-1.0, 1.0]
    # The diagonals splitting each square face are never contour edges.
    assert len(np.unique(edges)) == 6


def test_sampled_edges_follow_the_edges():
    cube = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    vertices = np.asarray(cube.vertices)
    topology = MeshTopology.from_faces(cube.faces)
    ends, weights = sample_contour_edges(vertices, topology, [10.0, 11.0, 12.0], spacing_mm=0.25)
    assert len(ends) == 6 * 9  # 8 segments of 0.25 mm per 2 mm edge, both ends included
    assert weights.min() == 0.0 and weights.max() == 1.0


def test_batched_mask_equals_single():
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    topology = MeshTopology.from_faces(sphere.faces)
    population = np.asarray(sphere.vertices)[None] + rng.normal(0, 5.0, (4, 1, 3))
    batched = contour_edge_mask(population, topology, [-300.0, 0.0, 0.0])
    for mesh, mask in zip(population, batched):
        np.testing.assert_array_equal(mask, contour_edge_mask(mesh, topology, [-300.0, 0.0, 0.0]))


def test_rendered_sphere_outline_is_the_projected_circle():
    view = XRayView.from_source_and_centre([-600.0, 0, 0], [400.0, 0, 0], [0, 0, 1], 0.5, (200, 200))
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=20.0)
    outline = mask_outline(render_mask(np.asarray(sphere.vertices), sphere.faces, view))
    # Centre projects to the image centre; the disc's radius in pixels follows
    # from the tangent cone: tan(half angle) * source-to-detector distance / pitch.
    radius_px = np.tan(np.arcsin(20.0 / 600.0)) * 1000.0 / 0.5
    distances = np.linalg.norm(outline - [99.5, 99.5], axis=1)
    np.testing.assert_allclose(distances, radius_px, atol=0.35)


def test_topology_of_open_mesh_and_bad_faces():
    box = trimesh.creation.box()
    open_faces = np.asarray(box.faces)[2:]  # remove one square side
    topology = MeshTopology.from_faces(open_faces, 8)
    assert len(topology.boundary_edges) == 4
    with pytest.raises(ValueError, match=r"faces: expected shape \(F, 3\)"):
        MeshTopology.from_faces(np.zeros((3, 4), int))
    with pytest.raises(ValueError, match="faces: expected a manifold mesh"):
        MeshTopology.from_faces(np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    with pytest.raises(ValueError, match=r"vertices: expected shape \(8, 3\)"):
        contour_edge_mask(np.zeros((7, 3)), MeshTopology.from_faces(box.faces), np.zeros(3))


def test_contour_outline_normals_point_out_of_a_projected_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    topology = MeshTopology.from_faces(sphere.faces, len(sphere.vertices))
    view = XRayView.from_source_and_centre([0.0, 0.0, -1000.0], [0.0, 0.0, 200.0], [0.0, 1.0, 0.0],
                                           0.5, (256, 256))
    pixels, normals = contour_outline(sphere.vertices, topology, view)
    centre = view.project(np.zeros((1, 3)))[0]
    radius = np.linalg.norm(pixels - centre, axis=1)
    # The projected sphere: a circle of radius 20 mm x magnification / pixel spacing.
    expected = 20.0 * 1200.0 / 1000.0 / 0.5
    assert len(pixels) > 20 and np.all(np.abs(radius - expected) < 0.03 * expected)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    # A sphere's outline normal is radial (within the mesh's facet angles).
    assert np.all(np.einsum("ij,ij->i", normals, (pixels - centre) / radius[:, None]) > 0.9)


def test_contour_edge_mask_has_the_bits_of_numpy_cross_and_dot():
    # The compiled facing test repeats NumPy's arithmetic: the same mask even for faces nearly edge-on.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    topology = MeshTopology.from_faces(sphere.faces, len(sphere.vertices))
    rng = np.random.default_rng(4)
    population = np.asarray(sphere.vertices)[None] + rng.normal(0.0, 0.5, (5, len(sphere.vertices), 3))
    source = np.array([-300.0, 7.0, 3.0])
    corners = population[:, topology.faces]
    normals = np.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])
    facing = np.einsum("pfi,pfi->pf", normals, corners[:, :, 0] - source) < 0.0
    expected = facing[:, topology.edge_faces[:, 0]] != facing[:, topology.edge_faces[:, 1]]
    np.testing.assert_array_equal(contour_edge_mask(population, topology, source), expected)


def test_outer_outline_is_the_contour_outline_of_the_outer_edges():
    # Two overlapping spheres: folds inside the projection, which the outer outline leaves out.
    front = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    back = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    back.apply_translation([12.0, 4.0, 30.0])
    both = trimesh.util.concatenate([front, back])
    topology = MeshTopology.from_faces(both.faces, len(both.vertices))
    view = XRayView.from_source_and_centre([0.0, 0.0, -1000.0], [0.0, 0.0, 200.0], [0.0, 1.0, 0.0],
                                           0.5, (256, 256))
    rng = np.random.default_rng(5)
    for _ in range(5):
        world = np.asarray(both.vertices) @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T
        pixels, normals = outer_outline(world, topology, view)
        expected = contour_outline(world, topology, view, outer_contour_edges(world, topology, view))
        assert 0 < len(pixels) < len(contour_outline(world, topology, view)[0])
        np.testing.assert_array_equal(pixels, expected[0])
        np.testing.assert_array_equal(normals, expected[1])
