"""The JTML biplane example: the real frames through ``femtrack import`` + ``femtrack track``.

The tests on the real frames skip when ``../shared/data/jtml-biplane-tka`` is
absent. They check the committed inputs of ``make jtml`` (the implant's
landmarks, the frame-0 clicks), that three frames tracked through the
product path reproduce the committed default-mode poses and fit the images,
and the convention checks' own arithmetic. JTML's rotations are reported, not
judged (they are unresolved, see ``docs/jtml/README.md``).
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.datasets.jtml import comparison as jtml_comparison
from femtrack_core.datasets.jtml import data as jtml_data
from femtrack_core.datasets.jtml import implant as jtml_implant
from femtrack_core.datasets.shared_data import REPO_ROOT, jtml_dir
from femtrack_core.geometry import triangulate
from femtrack_core.pose_export import read_landmarks, read_pose_csv
from femtrack_core.ssm import ShapeModel, read_model_landmarks
from femtrack_core.transform import SimilarityTransform

DOCS = REPO_ROOT / "docs" / "jtml"
needs_data = pytest.mark.skipif(jtml_dir() is None, reason="../shared/data/jtml-biplane-tka is absent")
POSES_DEFAULT = DOCS / "poses_default.csv"


@pytest.fixture(scope="module")
def data():
    views, poses, vertices, faces = jtml_data.load()
    return views, poses, vertices, faces


@needs_data
def test_the_committed_implant_landmarks_are_the_rule_s(tmp_path):
    written = jtml_implant.write_model_landmarks(jtml_dir() / "STLs" / "femur0.stl", tmp_path / "landmarks.yaml")
    assert written.read_text() == (DOCS / "femur0_landmarks.yaml").read_text()
    assert tuple(read_model_landmarks(written)) == jtml_implant.IMPLANT_LANDMARK_NAMES


@needs_data
def test_clicks_file_loads_and_its_rays_meet(data):
    """The committed hand clicks: in the images, and rays of a landmark clicked in both views nearly meet."""
    views = data[0]
    pixels_a, pixels_b = read_landmarks(DOCS / "clicks_frame000.yaml", jtml_implant.IMPLANT_LANDMARK_NAMES)
    assert pixels_a.shape == pixels_b.shape == (len(jtml_implant.IMPLANT_LANDMARK_NAMES), 2)
    both = ~np.isnan(pixels_a).any(axis=1) & ~np.isnan(pixels_b).any(axis=1)
    assert both.sum() >= 2 and (~np.isnan(pixels_a).any(axis=1) | ~np.isnan(pixels_b).any(axis=1)).sum() >= 4
    for view, pixels in zip(views, (pixels_a, pixels_b)):
        clicked = pixels[~np.isnan(pixels).any(axis=1)]
        assert np.all(view.contains(clicked))
    _, gaps = triangulate(views[0].back_project(pixels_a[both]), views[1].back_project(pixels_b[both]))
    assert gaps.max() < 3.0  # mm: clicked by eye with the epipolar lines as a guide


@needs_data
def test_three_frames_through_import_and_track_reproduce_the_committed_track(data, tmp_path):
    """The product path: every frame OK, on the committed poses (0.3 mm, 0.3 deg), fitting the outline."""
    from femtrack_ros.benchmarks.jtml import read_states, run_tracks

    _, bags = run_tracks(jtml_dir(), 3, ["default"], DOCS / "clicks_frame000.yaml", DOCS / "femur0_landmarks.yaml",
                         tmp_path)
    track = read_states(bags["default"])
    assert track["statuses"] == ["INITIALISING", "OK", "OK"], track["messages"]
    assert "polarity dark (auto" in track["messages"][0] and "field of view: circle" in track["messages"][0]
    assert max(track["cost_mm"]) < 0.3  # mean point-to-ray distance of the fit, mm
    _, established = read_pose_csv(POSES_DEFAULT)
    for ours, reference in zip(track["poses"], established):
        assert np.linalg.norm(ours.translation - reference.translation) < 0.3
        assert np.degrees((ours.rotation.inv() * reference.rotation).magnitude()) < 0.3
    views = data[0]
    model = ShapeModel.from_mesh(jtml_dir() / "STLs" / "femur0.stl", read_model_landmarks(DOCS / "femur0_landmarks.yaml"))
    pictures = [tuple(jtml_data.image(jtml_dir(), camera, frame) for camera in (1, 2)) for frame in range(3)]
    fit = jtml_comparison.outline_fits(views, pictures, {"ours": track["poses"]}, model)["ours"]
    assert np.all(fit["median_px"] < 1.0) and np.all(fit["within_2px"] > 0.9)
    # Positions agree with JTML's (its rotations are a separate, unresolved matter).
    jtml = jtml_data.jts_to_world(data[1][0, 0], views[0])
    assert np.linalg.norm(track["poses"][0].translation - jtml.translation) < 1.5


@needs_data
def test_convention_fits_recover_a_known_reading(data):
    """A synthetic file written in JTML's own reading is matched exactly by that reading."""
    views = data[0]
    rotations = Rotation.from_euler("xyz", np.linspace([0, 0, 0], [30, 10, -20], 6), degrees=True).as_matrix()
    rows = []
    for rotation in rotations:
        in_camera, _ = jtml_data.world_to_camera(SimilarityTransform(Rotation.from_matrix(rotation), np.zeros(3)), views[0])
        # as_euler("ZXY") gives (z, x, y): the file's column order.
        rows.append([0, 0, 0, *Rotation.from_matrix(in_camera).as_euler(jtml_data.JT_EULER_SEQUENCE, degrees=True)])
    rows = np.array(rows)
    best = jtml_comparison.convention_fits(rotations, rows, views[0])[0]
    assert (best.sequence, best.inverse) == (jtml_data.JT_EULER_SEQUENCE, False)
    assert best.direct_deg[1] < 1e-6
