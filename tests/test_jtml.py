"""The JTML biplane example (``femtrack_core.datasets.jtml``): masks, landmarks, conventions, a short track.

The tests on the real frames skip when ``../shared/data/jtml-biplane-tka`` is
absent. They check what ``python -m femtrack_core.datasets.jtml`` established (its
outputs kept in ``docs/jtml``): the landmarks file, the default-mode poses,
and that JTML's rotations do not fit the images.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.datasets.jtml import comparison as jtml_comparison
from femtrack_core.datasets.jtml import data as jtml_data
from femtrack_core.datasets.jtml import implant as jtml_implant
from femtrack_core.datasets.jtml import preprocessing as jtml_preprocessing
from femtrack_core.datasets.jtml import settings as jtml_settings
from femtrack_core.datasets.jtml import tracking as jtml_tracking
from femtrack_core.datasets.shared_data import REPO_ROOT
from femtrack_core.geometry import triangulate
from femtrack_core.pose_export import read_landmarks, read_pose_csv
from femtrack_core.datasets.shared_data import jtml_dir
from femtrack_core.transform import SimilarityTransform

DOCS = REPO_ROOT / "docs" / "jtml"
needs_data = pytest.mark.skipif(jtml_dir() is None, reason="../shared/data/jtml-biplane-tka is absent")
POSES_DEFAULT = DOCS / "poses_default.csv"


@pytest.fixture(scope="module")
def data():
    views, poses, vertices, faces = jtml_data.load()
    return views, poses, vertices, faces


@pytest.fixture(scope="module")
def implant(data):
    _, _, vertices, faces = data
    return jtml_implant.load_implant(vertices, faces, jtml_settings.Settings().mesh_faces)


def test_bad_settings_and_polarity_name_the_argument():
    with pytest.raises(ValueError, match="polarity"):
        jtml_settings.Settings(polarity="grey")
    with pytest.raises(ValueError, match="min_support"):
        jtml_settings.Settings(min_support=1.5)
    with pytest.raises(ValueError, match="polarity"):
        jtml_preprocessing.tracking_image(np.zeros((4, 4)), "grey")
    with pytest.raises(ValueError, match="n_faces"):
        jtml_implant.load_implant(np.eye(3), [[0, 1, 2]], 0)


def test_dark_polarity_inverts():
    picture = np.array([[0.0, 10.0], [200.0, 255.0]])
    assert np.array_equal(jtml_preprocessing.tracking_image(picture, "dark"), [[255.0, 245.0], [55.0, 0.0]])
    assert np.array_equal(jtml_preprocessing.tracking_image(picture, "bright"), picture)


@needs_data
def test_fov_mask_is_the_exposed_disc():
    settings = jtml_settings.Settings()
    for camera in (1, 2):
        picture = jtml_data.image(jtml_dir(), camera, 0)
        mask, (u, v, radius) = jtml_preprocessing.fov_mask(picture, threshold=settings.fov_threshold,
                                             margin_px=settings.fov_margin_px)
        assert abs(u - 511.5) < 30 and abs(v - 511.5) < 30
        assert 480 < radius < 540
        # The disc less a collimator blade's wedge.
        assert 0.9 < mask.sum() / (np.pi * (radius - settings.fov_margin_px) ** 2) <= 1.0
        # Inside: exposed; the black surround is left out.
        assert np.mean(picture[mask] > settings.fov_threshold) > 0.999
        assert np.mean(mask[picture <= settings.fov_threshold]) < 0.001


@needs_data
def test_landmarks_file_loads_and_its_rays_meet(data):
    views = data[0]
    pixels_a, pixels_b = read_landmarks(DOCS / "landmarks_frame000.yaml", jtml_implant.IMPLANT_LANDMARK_NAMES)
    assert pixels_a.shape == pixels_b.shape == (len(jtml_implant.IMPLANT_LANDMARK_NAMES), 2)
    for view, pixels in zip(views, (pixels_a, pixels_b)):
        assert np.all(view.contains(pixels))
    _, gaps = triangulate(views[0].back_project(pixels_a), views[1].back_project(pixels_b))
    assert gaps.max() < 0.2  # projections of one pose, rounded to 0.1 px


@needs_data
def test_jtml_rotations_do_not_fit_frame_0_but_positions_do(data):
    """The convention check on frame 0: JTML's reading of either file misses the outline, ours fits."""
    from femtrack_core.contours import render_mask

    views, poses, vertices, faces = data
    settings = jtml_settings.Settings()
    ours = read_pose_csv(POSES_DEFAULT)[1][0]
    for camera, view in enumerate(views, start=1):
        picture = jtml_data.image(jtml_dir(), camera, 0)
        fov, _ = jtml_preprocessing.fov_mask(picture)
        expected = render_mask(ours.apply(vertices), faces, view, supersample=1) > 0.5
        region = jtml_preprocessing.implant_region(picture, fov, expected, jtml_preprocessing.level_threshold(picture, fov, expected))

        def iou(pose):
            covered = render_mask(pose.apply(vertices), faces, view, supersample=1) > 0.5
            return (covered & region).sum() / (covered | region).sum()

        assert iou(ours) > 0.9
        for file_camera in (1, 2):
            theirs = jtml_data.jts_to_world(poses[file_camera - 1, 0], views[file_camera - 1])
            assert iou(theirs) < 0.6
            assert np.linalg.norm(theirs.translation - ours.translation) < 1.0
            assert np.degrees((theirs.rotation.inv() * ours.rotation).magnitude()) > 60.0


@needs_data
def test_no_reading_of_the_files_turns_the_implant_as_the_images_do(data):
    """Convention-free: the turn from frame 0 to the last frame, ours vs every reading of each file."""
    poses = data[1]
    _, ours = read_pose_csv(POSES_DEFAULT)
    ours_turn = jtml_comparison.turn_from_first(np.array([pose.rotation.as_matrix() for pose in ours]))[-1]
    assert ours_turn > 20.0
    for camera in (0, 1):
        turns = jtml_comparison.jts_turns(poses[camera, :len(ours)])[:, -1]
        assert np.all(np.abs(turns - ours_turn) > 5.0)


@needs_data
def test_two_default_mode_frames_from_the_landmarks_reproduce_the_established_track(data, implant):
    """Tolerance: 0.3 mm and 0.3 deg of the default-mode poses in ``docs/jtml/poses_default.csv``."""
    views = data[0]
    landmarks = read_landmarks(DOCS / "landmarks_frame000.yaml", jtml_implant.IMPLANT_LANDMARK_NAMES)
    track = jtml_tracking.track_sequence(implant, views, jtml_dir(), [0, 1], "default", landmarks, jtml_settings.Settings())
    _, established = read_pose_csv(POSES_DEFAULT)
    assert not track.lost.any()
    for ours, reference in zip(track.stl_poses, established):
        assert np.linalg.norm(ours.translation - reference.translation) < 0.3
        assert np.degrees((ours.rotation.inv() * reference.rotation).magnitude()) < 0.3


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
