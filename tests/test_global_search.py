"""Automatic initialisation (``initialisation="auto"``) on silhouette scenes with a known pose.

The search (:mod:`femtrack_core.global_search`) proposes poses from the images alone; the tracker fits
them as a frame 0 and trusts one only if it passes the loss tests. Known answers: the click-initialised
frame 0 of the same images, and a frame without the bone, which must be LOST, never OK.
"""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from _sequences import uint8_images

from femtrack_core.global_search import _Outline, edge_field, orientation_grid, outline_scores, unit_edges
from femtrack_core.imaging import IntensityWindow
from femtrack_core.shaft_axis import ShaftLine, shaft_directions, shaft_lines
from femtrack_core.silhouette import MeshTopology
from femtrack_core.ssm import default_model
from femtrack_core.tracker import FemurTracker, TrackerConfig
from femtrack_core.validation.evaluation import pose_error
from femtrack_core.validation.simulate import simulate_sequence


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=3, image_size=(256, 256), pixel_spacing_mm=1.2, seed=3)


def test_the_orientation_grid_covers_so3_evenly():
    grid = orientation_grid(1000)
    assert len(grid) == 1000 and np.allclose(np.linalg.norm(grid.as_quat(), axis=1), 1.0)
    # Every rotation has a grid rotation within 20 deg (1000 random probes), and none is duplicated.
    probes = orientation_grid(1).random(1000, random_state=1)
    nearest = [np.degrees((grid.inv() * probe).magnitude()).min() for probe in probes]
    assert max(nearest) < 20.0
    assert len(np.unique(np.round(grid.as_quat(), 6), axis=0)) == 1000
    with pytest.raises(ValueError, match="n: expected a positive number"):
        orientation_grid(0)


def test_a_shaft_is_the_midline_of_two_facing_edges_and_its_direction_comes_from_two_views(sequence):
    # A bright bar 40 px wide, 10 deg from vertical, in soft tissue: its midline through (128, 128).
    rows, cols = np.mgrid[:256, :256]
    angle = np.radians(10.0)
    across = (cols - 128.0) * np.cos(angle) + (rows - 128.0) * np.sin(angle)
    image = np.where(np.abs(across) < 20.0, 200, 100).astype(np.uint8)
    image += np.random.default_rng(0).integers(0, 3, image.shape, dtype=np.uint8)
    unit = unit_edges(image, np.ones(image.shape, dtype=bool), 1, fine=True)
    line = shaft_lines(unit, (20.0, 60.0), "bright")[0]
    assert abs(abs(line.direction @ [-np.sin(angle), np.cos(angle)]) - 1.0) < 1e-3
    offset = np.array([128.0, 128.0]) - line.point
    assert abs(line.direction[0] * offset[1] - line.direction[1] * offset[0]) < 1.5 and abs(line.width - 40.0) < 2.0
    # Read as bone dark, the same edges face away from each other: no shaft.
    assert shaft_lines(unit, (20.0, 60.0), "dark") == []
    # A 3D line's projections in the two views give back its direction.
    views = sequence.frames[0].views
    point, direction = np.array([0.0, 0.0, 0.0]), np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    lines = []
    for view in views:
        ends = view.project(np.array([point, point + 50.0 * direction]))
        along = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
        lines.append([ShaftLine(ends[0], along, 100.0, 30.0)])
    (found,) = shaft_directions(views, *lines)
    assert abs(abs(found @ direction) - 1.0) < 1e-9
    # Views 10 deg apart about the line (as L0-L10) measure only the plane it lies in: a fan of directions in
    # it, 5 deg apart, tilted towards the sources by up to 40 deg; the line's own is within 3 deg of one.
    close = (views[0], views[0].transformed(Rotation.from_rotvec(np.radians(10.0) * direction).as_matrix(), point))
    lines = []
    for view in close:
        ends = view.project(np.array([point, point + 50.0 * direction]))
        lines.append([ShaftLine(ends[0], (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0]), 100.0, 30.0)])
    fan = np.array(shaft_directions(close, *lines))
    assert fan.shape == (17, 3) and np.allclose(np.linalg.norm(fan, axis=1), 1.0)
    assert np.degrees(np.arccos(np.abs(fan @ direction).max())) < 3.0


def test_the_skin_inside_an_image_intensifiers_disc_is_not_taken_for_bone():
    # Bone dark: black outside the disc (radius 110), bright air inside it, a soft-tissue limb
    # (radius 60) and a dark bone bar 30 px wide across it.
    rows, cols = np.mgrid[:256, :256]
    radius = np.hypot(rows - 128.0, cols - 128.0)
    disc = radius < 110.0
    image = np.where(radius < 60.0, 150, 240)
    image = np.where((radius < 60.0) & (np.abs(cols - 128.0) < 15.0), 60, image)
    image = np.where(disc, image, 0).astype(np.uint8)
    image += np.random.default_rng(0).integers(0, 3, image.shape, dtype=np.uint8)
    window = IntensityWindow.from_image(image, disc).with_polarity("dark")
    edges = unit_edges(image, disc, 1, window, fine=True) != 0
    skin = edges & (np.abs(radius - 60.0) < 4.0) & (np.abs(cols - 128.0) > 25.0)
    bone = edges & (np.abs(np.abs(cols - 128.0) - 15.0) < 3.0) & (radius < 50.0)
    assert np.count_nonzero(skin) == 0 and np.count_nonzero(bone) > 100, (np.count_nonzero(skin), np.count_nonzero(bone))


def test_the_outline_score_is_highest_at_the_true_pose(model, sequence):
    frame = sequence.frames[0]
    topology = MeshTopology.from_faces(model.faces, len(model.mean))
    outline = _Outline.of(model.instance(sequence.true_weights), topology)
    pose = frame.true_pose
    shifts = np.array([[0, 0, 0], [8, 0, 0], [0, 8, 0], [0, 0, 8]], dtype=float)
    rotations = np.repeat(pose.rotation.as_matrix()[None], len(shifts), axis=0)
    for view, image, polarity in zip(frame.views, uint8_images(frame), ("bright", None)):
        field = edge_field(image, np.ones(image.shape, dtype=bool), 2)
        scores = outline_scores(outline, rotations, pose.translation + shifts, view, field, 2, polarity,
                                np.full(len(shifts), pose.scale))
        # (Only the outer outline of a silhouette image has edges: the folds inside score 0.)
        assert scores[0] > 0.15 and scores[0] > scores[1:].max(), scores
        # A bone-dark reading of a bone-bright image scores negative.
        assert outline_scores(outline, rotations[:1], pose.translation[None], view, field, 2, "dark",
                              [pose.scale])[0] < -0.15


#: Why every pose of an SSM shape fitted without clicks is LOST (FrameFitting._check_against_start).
UNVERIFIED = "not verified about the long axis: the shape was fitted from the images alone"


def test_auto_initialisation_agrees_with_the_clicks_and_then_tracks(model, sequence):
    frames = sequence.frames
    clicked = FemurTracker(model, TrackerConfig(initialisation="landmarks"))
    clicked.initialise(frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    reference = clicked.track_images(frames[0].views, uint8_images(frames[0]))
    assert not reference.lost, reference.lost_reason  # the clicked epicondyles verified the fitted shape
    auto = FemurTracker(model, TrackerConfig(initialisation="auto"))
    result = auto.track_images(frames[0].views, uint8_images(frames[0]))
    # The SSM's shape fitted from the images alone: nothing checks its turn about the long axis, so no pose of
    # it is trusted, though the images support it (and it is the clicks' pose here).
    assert result.lost and result.passed_image_tests and result.lost_reason.startswith(UNVERIFIED), \
        result.lost_reason
    # (The shaft is found in both views: each knee's model turned about it, 2 x 72 orientations.)
    assert result.initialisation.startswith("global search: 288 orientations about 2 shaft directions") and \
        "left knee" in \
        result.initialisation, result.initialisation
    difference = reference.pose.inverse() * result.pose
    assert np.degrees(difference.rotation.magnitude()) < 2.0
    assert np.linalg.norm(result.pose.translation - reference.pose.translation) < 2.0
    # Then tracked frame by frame as after clicks, every pose still unverified.
    following = auto.track_images(frames[1].views, uint8_images(frames[1]))
    assert following.initialisation == "" and following.lost_reason.startswith(UNVERIFIED), following.lost_reason
    rotation, translation = np.split(np.abs(pose_error(following.pose, frames[1].true_pose)), 2)
    assert rotation.max() < 2.0 and translation.max() < 3.6  # deg; mm: 3 of this scene's 1.2 mm pixels
    # Clicks take over and verify the fit: trusted from then on.
    auto.initialise(frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    clicked_again = auto.track_images(frames[0].views, uint8_images(frames[0]))
    assert not clicked_again.lost, clicked_again.lost_reason
    # A known shape (a CT's) has nothing to trade: the same search is trusted.
    known = FemurTracker(model, TrackerConfig(initialisation="auto"), shape_weights=sequence.true_weights)
    found = known.track_images(frames[0].views, uint8_images(frames[0]))
    assert not found.lost and found.initialisation.startswith("global search"), found.lost_reason


def test_a_known_shape_without_a_stored_shaft_axis_is_turned_about_the_shaft_it_measures(model, sequence):
    frames = sequence.frames
    # The imaged femur as a known shape (a CT's or a mesh file's: no modes, no shaft axis from whole femurs).
    anatomy = {key: value for key, value in model.metadata["anatomy"].items() if key != "shaft_axis"}
    known = dataclasses.replace(model, mean=sequence.true_vertices, modes=np.zeros((0, model.n_vertices, 3)),
                                variances=np.zeros(0), metadata={"anatomy": anatomy})
    result = FemurTracker(known, TrackerConfig(initialisation="auto")).track_images(frames[0].views,
                                                                                     uint8_images(frames[0]))
    assert not result.lost, result.lost_reason
    assert result.initialisation.startswith("global search: 288 orientations about 2 shaft directions"), \
        result.initialisation
    rotation, translation = np.split(np.abs(pose_error(result.pose, frames[0].true_pose)), 2)
    assert rotation.max() < 1.0 and translation.max() < 2.4  # deg; mm: 2 of this scene's 1.2 mm pixels


def test_a_frame_without_the_bone_is_lost_and_searched_again_after_waits_that_double(model, sequence):
    frame = sequence.frames[0]
    blank = np.full((2, 256, 256), 30, dtype=np.uint8)  # no edges at all (a noisy frame is slow to refuse)
    tracker = FemurTracker(model, TrackerConfig(initialisation="auto", auto_orientations=200))
    reasons = []
    for _ in range(9):
        result = tracker.track_images(frame.views, tuple(blank))
        assert result.lost and result.lost_reason.startswith("automatic initialisation"), result.lost_reason
        assert tracker.pose is None  # nothing trusted: a later frame searches again
        reasons.append(result.lost_reason)
    # auto_backoff_after 3: searched at frames 0, 1, 2, then after waits of 1 and 3 frames: 4, 8.
    waiting = [reason.startswith("automatic initialisation: not searched in this frame") for reason in reasons]
    assert waiting == [False, False, False, True, False, True, True, True, False]
    assert reasons[3].endswith("the last 3 searches in a row found nothing (auto_backoff_after 3); the next one "
                               "in the next frame"), reasons[3]
    assert reasons[5].endswith("the last 4 searches in a row found nothing (auto_backoff_after 3); the next one "
                               "in 3 frames"), reasons[5]
    tracker.reset()  # and so do clicks or a pose: the next frame is searched
    assert not tracker.track_images(frame.views, tuple(blank)).lost_reason.startswith(
        "automatic initialisation: not searched")
    with pytest.raises(ValueError, match="auto_backoff_after: expected an integer >= 0, got -1"):
        TrackerConfig(auto_backoff_after=-1)


def test_a_search_whose_shape_fit_was_implausible_is_not_tried_again_until_a_reset(model, sequence):
    # Every fitted shape is implausible at this probability (the scene's shape is a draw from the prior).
    frames = sequence.frames
    tracker = FemurTracker(model, TrackerConfig(initialisation="auto", min_shape_probability=0.999))
    first = tracker.track_images(frames[0].views, uint8_images(frames[0]))
    assert first.lost and "the fitted shape is implausible" in first.lost_reason, first.lost_reason
    again = tracker.track_images(frames[1].views, uint8_images(frames[1]))
    assert again.lost_reason.startswith("automatic initialisation: not tried again: an earlier fit of this femur was "
                                        "not trusted (the fitted shape is implausible"), again.lost_reason
    assert tracker.pose is None
    tracker.reset()
    searched = tracker.track_images(frames[1].views, uint8_images(frames[1]))
    assert "the fitted shape is implausible" in searched.lost_reason, searched.lost_reason


def test_a_clicked_frame_0_lost_with_its_fitted_shape_is_searched_again(model, sequence):
    """Clicks whose frame 0 is lost leave a shape no later frame can be OK with: auto starts again without them."""
    frames = sequence.frames

    def after_a_lost_clicked_frame_0(initialisation):
        # Frame 0 made to fail its last test (its fit and shape are done), then the normal tests.
        tracker = FemurTracker(model, TrackerConfig(initialisation=initialisation, lost_residual_mm=1e-3))
        tracker.initialise(frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
        assert "lost_residual_mm" in tracker.track_images(frames[0].views, uint8_images(frames[0])).lost_reason
        tracker.reconfigure(TrackerConfig(initialisation=initialisation))
        return tracker, tracker.track_images(frames[1].views, uint8_images(frames[1]))

    _, searched = after_a_lost_clicked_frame_0("auto")
    # Found again, with the shape fitted again from the images alone: not verified (see above).
    assert searched.initialisation.startswith("global search") and searched.lost_reason.startswith(UNVERIFIED), \
        searched.lost_reason
    rotation, translation = np.split(np.abs(pose_error(searched.pose, frames[1].true_pose)), 2)
    assert rotation.max() < 1.0 and translation.max() < 3.6  # deg; mm: 3 of this scene's 1.2 mm pixels
    # With landmarks only, the track goes on with the untrusted shape: every frame LOST, saying why.
    tracker, kept = after_a_lost_clicked_frame_0("landmarks")
    assert kept.lost and kept.lost_reason.startswith("the shape fitted at frame 0 is not trusted"), kept.lost_reason
    assert tracker.pose is kept.pose


def test_a_clicked_frame_0_whose_shape_is_implausible_is_not_searched_again_until_new_clicks(model, sequence):
    # Every fitted shape is implausible at this probability (the scene's shape is a draw from the prior).
    frames = sequence.frames
    tracker = FemurTracker(model, TrackerConfig(initialisation="auto", min_shape_probability=0.999))
    tracker.initialise(frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    first = tracker.track_images(frames[0].views, uint8_images(frames[0]))
    assert first.lost and "the fitted shape is implausible" in first.lost_reason, first.lost_reason
    for frame in (frames[1], frames[2], frames[1], frames[2]):  # more than auto_backoff_after: still the reason
        again = tracker.track_images(frame.views, uint8_images(frame))
        assert again.lost_reason.startswith("automatic initialisation: not tried again: an earlier fit of this femur "
                                            "was not trusted (the fitted shape is implausible"), again.lost_reason
    # New clicks start again.
    tracker.initialise(frames[1].views, sequence.landmarks_a, sequence.landmarks_b)
    assert "not tried again" not in tracker.track_images(frames[1].views, uint8_images(frames[1])).lost_reason


def test_without_auto_a_tracker_needs_clicks_or_a_pose(model, sequence):
    frame = sequence.frames[0]
    with pytest.raises(RuntimeError, match="not initialised"):
        FemurTracker(model, TrackerConfig(initialisation="landmarks")).track_images(frame.views, uint8_images(frame))
    # Paper mode is the published method: it never searches the images, whatever initialisation says.
    assert TrackerConfig().searches_images and not TrackerConfig(mode="paper").searches_images
    with pytest.raises(RuntimeError, match="not initialised"):
        FemurTracker(model, TrackerConfig(mode="paper", initialisation="auto")).track_images(frame.views,
                                                                                            uint8_images(frame))
    with pytest.raises(ValueError, match="initialisation: expected one of"):
        TrackerConfig(initialisation="clicks")


def test_views_10_deg_apart_find_the_femur_about_a_fan_of_shaft_directions_and_track_on_from_it(model):
    """L0-L10: the shaft's plane, not its tilt, is measured; the pose found is not determined, and tracked on."""
    from femtrack_core.loss_detection import NOT_DETERMINED
    from femtrack_core.validation.simulate import rig_view

    views = tuple(rig_view(angle, image_size=(512, 512), pixel_spacing_mm=0.6) for angle in (0.0, 10.0))
    scene = simulate_sequence(model, n_frames=2, flexion_step_deg=4.0, views=views, seed=2)
    tracker = FemurTracker(model, TrackerConfig(initialisation="auto"), shape_weights=scene.true_weights)
    first, second = (tracker.track_images(frame.views, uint8_images(frame)) for frame in scene.frames)
    # Found about the fan (17 directions x 2 ways x 72 turns per knee), lost only because the views do not
    # determine it: the track starts from it, as from clicks, and the next frame is tracked, not searched.
    assert first.initialisation.startswith("global search: ") and "about 34 shaft directions" in first.initialisation, \
        first.initialisation
    assert first.lost_reason.startswith(NOT_DETERMINED) and first.passed_image_tests, first.lost_reason
    rotation, translation = np.split(np.abs(pose_error(first.pose, scene.frames[0].true_pose)), 2)
    assert rotation.max() < 2.0 and translation.max() < 3.0, (rotation, translation)
    assert second.initialisation == "" and second.lost_reason.startswith(NOT_DETERMINED), second.lost_reason
    rotation, translation = np.split(np.abs(pose_error(second.pose, scene.frames[1].true_pose)), 2)
    assert rotation.max() < 2.0 and translation.max() < 3.0, (rotation, translation)
