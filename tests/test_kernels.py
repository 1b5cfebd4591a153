"""The Numba kernels against their references: cKDTree matching and the per-mesh NumPy cost."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.spatial import cKDTree

from femtrack_core.cost import ContourObservation, match_view, silhouette_cost
from femtrack_core.kernels import nearest_neighbours, population_costs
from femtrack_core.silhouette import MeshTopology, contour_vertices
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_core.ssm import default_model
from femtrack_core.pose_search import posed_population
from femtrack_core.tracker import PAPER_HALF_RANGE


@pytest.fixture(scope="module")
def truth():
    """A simulated frame: the true vertices and pose, the topology and both views' observations."""
    model = default_model()
    sequence = simulate_sequence(model, n_frames=1, seed=7)
    frame = sequence.frames[0]
    topology = MeshTopology.from_faces(model.faces, len(model.mean))
    observations = [ContourObservation(v, c) for v, c in zip(frame.views, frame.contours)]
    return sequence.true_vertices, frame.true_pose, topology, observations


@pytest.fixture(scope="module")
def scene(truth):
    vertices, pose, topology, observations = truth
    # A GA-like population: uniform within the paper's initial spread of the true pose.
    deltas = np.random.default_rng(5).uniform(-1.0, 1.0, (12, 7)) * np.asarray(PAPER_HALF_RANGE)
    posed, valid = posed_population(vertices, pose, deltas)
    assert valid.all()
    return topology, observations, posed


@pytest.mark.parametrize("n_points, n_queries", [(1, 20), (2, 50), (150, 1300), (2000, 1300)])
def test_nearest_neighbours_equals_cKDTree(n_points, n_queries):
    rng = np.random.default_rng(n_points)
    points = rng.uniform(0.0, 400.0, (n_points, 2))
    # Queries in contour order (a noisy circle) and scattered ones, some far outside the points' box.
    angle = np.linspace(0.0, 2.0 * np.pi, n_queries)
    circle = 200.0 + 150.0 * np.column_stack([np.cos(angle), np.sin(angle)]) + rng.normal(0.0, 1.0, (n_queries, 2))
    queries = np.vstack([circle, rng.uniform(-500.0, 900.0, (n_queries, 2))])
    nearest = nearest_neighbours(points, queries)
    distance, reference = cKDTree(points).query(queries)
    assert nearest.dtype == np.int64 and nearest.shape == (len(queries),)
    # Continuous random coordinates: no two points equally near a query.
    np.testing.assert_array_equal(nearest, reference)
    np.testing.assert_array_equal(np.linalg.norm(points[nearest] - queries, axis=1), distance)


def test_nearest_neighbours_breaks_ties_by_lowest_index():
    rng = np.random.default_rng(3)
    # Integer coordinates with repeated points: many queries are equally near several points.
    points = rng.integers(0, 6, (60, 2)).astype(float)
    queries = rng.integers(-2, 8, (500, 2)).astype(float)
    nearest = nearest_neighbours(points, queries)
    squared = np.sum((points[None, :, :] - queries[:, None, :]) ** 2, axis=2)
    np.testing.assert_array_equal(nearest, np.argmin(squared, axis=1))  # argmin: the first minimum
    # cKDTree may pick another of the tied points, never a farther one.
    distance, reference = cKDTree(points).query(queries)
    assert np.any(nearest != reference)
    np.testing.assert_array_equal(np.linalg.norm(points[nearest] - queries, axis=1), distance)


def test_nearest_neighbours_exact_on_runs_of_pixels():
    """Integer pixels grouped by tile (as the tracker's Z-ordered contours are), many ties among repeated points."""
    rng = np.random.default_rng(8)
    points = rng.integers(0, 60, (80, 2)).astype(float)
    pixels = np.unique(rng.integers(-30, 90, (4000, 2)), axis=0)
    pixels = pixels[np.lexsort((pixels[:, 1], pixels[:, 0], pixels[:, 1] // 8, pixels[:, 0] // 8))].astype(float)
    nearest = nearest_neighbours(points, pixels)
    squared = np.sum((points[None, :, :] - pixels[:, None, :]) ** 2, axis=2)
    np.testing.assert_array_equal(nearest, np.argmin(squared, axis=1))  # argmin: the first minimum
    # Some runs have equally near points: the tie rule is exercised.
    assert np.sum(squared == squared.min(axis=1, keepdims=True)) > len(pixels)


def test_nearest_neighbours_bad_input_raises():
    with pytest.raises(ValueError, match="points: expected at least 1 point, got 0"):
        nearest_neighbours(np.zeros((0, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"queries: expected shape \(N, 2\), got \(3, 3\)"):
        nearest_neighbours(np.zeros((4, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="points: expected finite values, got 1 NaN"):
        nearest_neighbours(np.array([[0.0, np.nan], [1.0, 1.0]]), np.zeros((3, 2)))


def reference_cost(mesh, topology, observations, silhouette):
    """F as the sum of match_view's distances over the views (inf if a view has no match)."""
    matches = [match_view(mesh, topology, o, silhouette=silhouette) for o in observations]
    return np.inf if any(m is None for m in matches) else sum(m.distances.sum() for m in matches)


@pytest.mark.parametrize("silhouette", ["contour_vertices", "contour_edges"])
def test_population_cost_equals_per_mesh_reference(scene, silhouette):
    topology, observations, posed = scene
    population = posed.copy()
    # Mesh 1 beside view 0's source, straddling its source plane: silhouette points behind the source.
    view = observations[0].view
    population[1] += view.source + 200.0 * view.detector_u - population[1].mean(axis=0)
    behind = ~view.in_front(population[1][contour_vertices(population[1], topology, view.source)])
    assert 0 < behind.sum() < len(behind)
    # Mesh 2 is collapsed to a point: no contour edge, an empty silhouette.
    population[2] = population[2].mean(axis=0)
    expected = np.array([reference_cost(mesh, topology, observations, silhouette) for mesh in population])
    assert match_view(population[1], topology, observations[0], silhouette=silhouette) is None
    assert np.isinf(expected[1]) and np.isinf(expected[2]) and np.isfinite(np.delete(expected, [1, 2])).all()
    costs = silhouette_cost(population, topology, observations, silhouette=silhouette)
    assert costs.shape == (len(population),)
    np.testing.assert_allclose(costs, expected, rtol=1e-9)
    with ThreadPoolExecutor(max_workers=2) as executor:  # the population in two halves, two threads: the same bits
        assert silhouette_cost(population, topology, observations, silhouette=silhouette,
                               executor=executor).tobytes() == costs.tobytes()
    assert silhouette_cost(population[0], topology, observations, silhouette=silhouette) == costs[0]
    assert silhouette_cost(population[:0], topology, observations, silhouette=silhouette).shape == (0,)


def test_a_pose_costs_the_same_bits_in_any_population(truth):
    """The GA reuses the cost of a repeated individual (femtrack_core.ga): a
    pose's vertices and cost must not depend on the poses evaluated with it."""
    vertices, pose, topology, observations = truth
    deltas = np.random.default_rng(8).uniform(-1.0, 1.0, (9, 7)) * np.asarray(PAPER_HALF_RANGE)
    posed, _ = posed_population(vertices, pose, deltas)
    costs = silhouette_cost(posed, topology, observations)
    subset = [7, 2, 5]
    alone, _ = posed_population(vertices, pose, deltas[subset])
    assert alone.tobytes() == posed[subset].tobytes()
    assert silhouette_cost(alone, topology, observations).tobytes() == costs[subset].tobytes()


def test_population_costs_bad_input_raises(scene):
    topology, observations, posed = scene
    view = observations[0]
    arguments = dict(vertices=posed, faces=topology.faces, edges=topology.edges, edge_faces=topology.edge_faces,
                     sources=[view.view.source], projections=[view.projection], contours=view.contour,
                     view_starts=[0, len(view.contour)], ray_origins=view.rays.origins,
                     ray_directions=view.rays.directions)
    assert population_costs(**arguments).shape == (len(posed),)
    with pytest.raises(ValueError, match=r"view_starts: expected 2 non-decreasing integers"):
        population_costs(**{**arguments, "view_starts": [0, 5]})
    with pytest.raises(ValueError, match=rf"faces: expected ids in \[0, {topology.n_vertices}\)"):
        population_costs(**{**arguments, "faces": topology.faces + 1})
    with pytest.raises(ValueError, match="edge_spacing_mm: expected a finite number > 0"):
        population_costs(**arguments, edge_spacing_mm=0.0)
    with pytest.raises(ValueError, match="vertices: expected finite values"):
        population_costs(**{**arguments, "vertices": np.full_like(posed, np.nan)})
    shape_message = rf"vertices: expected shape \(V, 3\) or \(P, V, 3\) with V = {topology.n_vertices}"
    with pytest.raises(ValueError, match=shape_message):
        silhouette_cost(posed[:, :10], topology, observations)
    with pytest.raises(ValueError, match="silhouette: expected one of"):
        silhouette_cost(posed, topology, observations, silhouette="nope")
