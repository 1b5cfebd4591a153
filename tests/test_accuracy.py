"""Accuracy regression through the product path (issue 13): a femur that moves, and one negative case.

A CI-sized run of the validation benchmark: patient S05's squat variant (the
whole leg moving relative to a static rig) at 512 px with 1 mm voxels,
4 frames, both set-ups, the CT shape, through
:func:`femtrack_ros.benchmarks.driver.run_sequence` (InputAssembler +
FrameProcessor with the node's defaults), at half the benchmark's speed
(1.5-2.5 deg and 1-2 mm per frame: at 3-5 deg and 2-5 mm the default mode
loses the femur and its recovery search takes about a minute a frame, see
``docs/benchmark/README.md``). The tolerances are about twice the medians
measured at this size (:data:`MEASURED_MEDIANS`), so a change that costs
accuracy fails here; ``make benchmark`` measures the full size. No pose may
be OK and wrong: L0-L10's views, 10 deg apart, do not determine the depth,
so its frames are LOST ("pose not determined by the views") while their
poses are still tracked (and measured here). One negative case (a view
panned off the bone) must never be OK. Also the conditions'
known answers (the mirrored leg, the displays, the calibration error) and
the benchmark's provenance. Skipped without the llp26 data.
"""

import dataclasses

import numpy as np
import pytest

from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.validation.protocol import ProtocolConfig

pytestmark = pytest.mark.skipif(lower_limb_dir() is None, reason="../shared/data/llp26-lower-limb is absent")

PATIENT = "S05"

#: Median |error| per axis (deg X, Y, Z, mm X, Y, Z) of the tracked poses (published or not), measured at
#: this size (512 px, 1 mm voxels, 4 half-speed squat frames, CT shape, default mode).
MEASURED_MEDIANS = {"L0-F": (0.28, 0.02, 0.28, 0.03, 0.10, 0.07),
                    "L0-L10": (1.11, 8.35, 1.34, 2.13, 0.43, 2.99)}
#: The CI-sized squat: 4 frames at 512 px, 1 mm voxels, half the benchmark's speed.
SQUAT_CONFIG = ProtocolConfig(n_frames=4, image_size=512, voxel_mm=(1.0, 1.0, 1.0), squat_step_deg=(1.5, 2.5),
                              squat_step_mm=(1.0, 2.0))
#: Below this a doubled median is noise (deg, mm): the tolerance's floor.
TOLERANCE_FLOOR = 0.1


@pytest.fixture(scope="module")
def ssm(tmp_path_factory):
    from femtrack_core.validation.protocol import benchmark_ssm
    return benchmark_ssm([PATIENT], tmp_path_factory.mktemp("ssm"))


@pytest.fixture(scope="module")
def patient(ssm):
    from femtrack_core.validation.protocol import load_patient
    return load_patient(PATIENT, ssm)


@pytest.fixture(scope="module")
def squat(patient, tmp_path_factory):
    from femtrack_core.validation.protocol import record
    return record(patient, "squat", SQUAT_CONFIG, cache_dir=tmp_path_factory.mktemp("images"))


def _run(sequence, model, condition, **parameters):
    from femtrack_core.validation.conditions import apply_condition
    from femtrack_ros.benchmarks.driver import run_sequence
    from femtrack_ros.parameters import default_config
    tracked = apply_condition(sequence, condition, model.landmark_names)
    run = run_sequence(tracked, model, default_config(**condition.parameters, **parameters))
    run.update(patient=PATIENT, setup=sequence.setup, shape="CT")
    return run


def test_the_squat_moves_the_femur_relative_to_a_static_rig(patient, squat):
    config = SQUAT_CONFIG
    sequence = squat.sequence("L0-L10")
    centre = patient.knee_centre - patient.ct_centroid  # in the CT model frame
    for before, after in zip(sequence.frames[:-1], sequence.frames[1:]):
        np.testing.assert_array_equal(before.views[0].source, after.views[0].source)
        step = after.true_pose * before.true_pose.inverse()
        assert config.squat_step_deg[0] <= np.degrees(step.rotation.magnitude()) <= config.squat_step_deg[1]
        moved = np.linalg.norm(after.true_pose.apply(centre[None]) - before.true_pose.apply(centre[None]))
        assert config.squat_step_mm[0] <= moved <= config.squat_step_mm[1]
        assert not np.array_equal(before.images[0], after.images[0])


@pytest.fixture(scope="module")
def nominal_runs(patient, squat):
    from femtrack_core.validation.conditions import BY_NAME
    return {setup: _run(squat.sequence(setup), patient.ct_model, BY_NAME["nominal"]) for setup in ("L0-F", "L0-L10")}


@pytest.mark.parametrize("setup", ["L0-F", "L0-L10"])
def test_a_moving_femur_is_tracked_as_accurately_as_measured(nominal_runs, setup):
    # The fit of every tracked frame: L0-L10's are LOST as not determined, but the track goes on from them.
    medians = np.median(np.abs([e for e in nominal_runs[setup]["errors"] if e is not None]), axis=0)
    tolerance = np.maximum(2.0 * np.array(MEASURED_MEDIANS[setup]), TOLERANCE_FLOOR)
    assert np.all(medians <= tolerance), (medians.round(3).tolist(), tolerance.tolist())


def test_the_moving_femur_has_no_false_ok_in_l0_f(nominal_runs):
    from femtrack_core.validation.report import status_summary
    summary = status_summary([nominal_runs["L0-F"]])
    assert summary["false_ok"] == 0 and summary["true_ok_rate"] == 1.0, nominal_runs["L0-F"]["reasons"]
    # The clicks started it and it never lost the femur: the tracker did not search for it.
    assert nominal_runs["L0-F"]["initialisation"] == [""] * len(nominal_runs["L0-F"]["status"])


def test_the_moving_femur_has_no_false_ok_in_l0_l10(nominal_runs):
    # Measured before the determinacy test: L0-L10 initialised about 6 deg off about Y (support 0.69 / 0.70,
    # region 0.80 / 0.85) and stayed there with status OK. Views 10 deg apart do not determine such a pose.
    from femtrack_core.validation.report import status_summary
    run = nominal_runs["L0-L10"]
    assert status_summary([run])["false_ok"] == 0
    assert all(status == "LOST" and reason.startswith("pose not determined by the views")
               for status, reason in zip(run["status"], run["reasons"])), run["reasons"]


def test_a_view_panned_off_the_bone_is_never_ok(patient, squat):
    from femtrack_core.validation.conditions import BY_NAME
    from femtrack_core.validation.report import status_summary
    run = _run(squat.sequence("L0-F"), patient.ct_model, BY_NAME["bone_out_of_view_b"])
    assert status_summary([run])["false_ok"] == 0
    assert run["status"][2:] == ["LOST", "LOST"], run["reasons"]


def test_the_mirrored_recording_is_the_right_leg_seen_by_a_proper_rig(patient, squat):
    right = squat.mirrored()
    assert right.patient.side == "right" and right.patient.ct_model.side == "right"
    for name, views in right.views.items():
        view, left_view = views[0], squat.views[name][0]
        # A right-handed detector (u x v along the beam), as the rig's own.
        assert np.dot(np.cross(view.detector_u, view.detector_v), view.detector_origin - view.source) > 0
        assert np.dot(np.cross(left_view.detector_u, left_view.detector_v), left_view.detector_origin
                      - left_view.source) > 0
        # The right femur's landmarks project where the left ones do, columns reversed.
        points = right.true_poses[0].apply(right.patient.ct_model.landmarks())
        left_points = squat.true_poses[0].apply(patient.ct_model.landmarks())
        expected = left_view.project(left_points)
        expected[:, 0] = view.image_size[0] - 1 - expected[:, 0]
        np.testing.assert_allclose(view.project(points), expected, atol=1e-6)
        np.testing.assert_array_equal(right.images[name][0], squat.images[name][0][:, ::-1])
    # The mirrored truth is a proper rigid pose of the mirrored shape onto the mirrored femur.
    posed = right.true_poses[0].apply(right.patient.ct_model.mean)
    vertices = np.asarray(right.patient.whole_femur.vertices)
    kept = np.asarray(patient.ct_model.metadata["crop"]["kept_vertex_ids"])
    np.testing.assert_allclose(posed, vertices[kept], atol=1e-6)
    assert right.patient.whole_femur.volume > 0


def test_the_displays_and_the_calibration_error_are_what_they_say(patient, squat):
    from femtrack_core.validation.conditions import (
        BY_NAME,
        CONTENT_16_BIT,
        HOT_PIXEL_VALUE,
        apply_condition,
    )
    sequence = squat.sequence("L0-F")
    names = patient.ct_model.landmark_names
    frame = sequence.frames[0]
    dark = apply_condition(sequence, BY_NAME["bone_dark"], names).frames[0].images[0]
    np.testing.assert_array_equal(dark.astype(int), 255 - frame.images[0].astype(int))
    wide = apply_condition(sequence, BY_NAME["16bit_hot_pixel"], names).frames[0].images[0]
    assert wide.dtype == np.uint16 and wide.max() == HOT_PIXEL_VALUE
    assert np.sort(wide.ravel())[-2] <= CONTENT_16_BIT[1] and wide.min() >= CONTENT_16_BIT[0]
    disc = apply_condition(sequence, BY_NAME["fov_disc"], names).frames[0].images[0]
    assert disc[0, 0] == 0 and disc[256, 256] == dark[256, 256]
    tilted = apply_condition(sequence, BY_NAME["calibration_error"], names)
    for given, true in zip(tilted.frames[0].views, frame.views):
        assert np.linalg.norm(given.source - true.source) == pytest.approx(2.0)
        angle = np.degrees(np.arccos(np.clip(np.dot(np.cross(given.detector_u, given.detector_v),
                                                      np.cross(true.detector_u, true.detector_v)), -1, 1)))
        assert angle <= 0.3 + 1e-9
    np.testing.assert_array_equal(tilted.clicks[0], sequence.clicks[0])  # clicked in the real images
    swapped = apply_condition(sequence, BY_NAME["swapped_clicks"], names)
    a, b = names.index("lateral_epicondyle"), names.index("medial_epicondyle")
    np.testing.assert_array_equal(swapped.clicks[1][[a, b]], sequence.clicks[1][[b, a]])
    misclicked = apply_condition(sequence, BY_NAME["misclick_10px"], names)
    moved = np.linalg.norm(misclicked.clicks[0] - sequence.clicks[0], axis=1)
    np.testing.assert_allclose(moved, np.where(np.array(names) == "medial_epicondyle", 10.0, 0.0), atol=1e-9)
    np.testing.assert_array_equal(misclicked.clicks[1], sequence.clicks[1])
    four = apply_condition(sequence, BY_NAME["four_landmarks"], names)
    for clicks, true in zip(four.clicks, sequence.clicks):
        kept = np.isin(names, BY_NAME["four_landmarks"].clicked_landmarks)
        assert kept.sum() == 4 and np.isnan(clicks[~kept]).all()
        np.testing.assert_array_equal(clicks[kept], true[kept])
    with pytest.raises(ValueError, match="clicked_landmarks: expected 4 or more"):
        dataclasses.replace(BY_NAME["four_landmarks"], clicked_landmarks=("lateral_epicondyle",))
    with pytest.raises(ValueError, match="sequence: expected a right knee"):
        apply_condition(sequence, BY_NAME["right_knee"], names)
    blanked = apply_condition(sequence, dataclasses.replace(BY_NAME["forced_losses"], blank_frames=(2,)), names)
    assert all(np.ptp(image) == 0 for image in blanked.frames[2].images)
    np.testing.assert_array_equal(blanked.frames[1].images[0], sequence.frames[1].images[0])
    with pytest.raises(ValueError, match="blank_frames: expected frame indices > 0"):
        dataclasses.replace(BY_NAME["forced_losses"], blank_frames=(0,))
    # A run without clicks leaves out the conditions about the clicks alone, not the rig's combination.
    assert BY_NAME["clicks_5px"].only_clicks and BY_NAME["start_offset_10mm"].only_clicks
    assert not BY_NAME["rig_combined"].only_clicks and not BY_NAME["nominal"].only_clicks


def test_runs_name_their_revision_and_configuration_and_a_report_is_of_one_revision(tmp_path):
    from femtrack_core.validation.report import status_summary, write_report
    from femtrack_ros.benchmarks.provenance import config_digest, revision
    from femtrack_ros.parameters import default_config
    assert revision()
    assert config_digest(default_config()) == config_digest(default_config())
    assert config_digest(default_config()) != config_digest(default_config(image_polarity="bright"))
    wrong = [0.5, 0.1, 0.1, 3.5, 0.0, 0.0]
    run = {"patient": PATIENT, "variant": "squat", "condition": "nominal", "setup": "L0-F", "shape": "CT",
           "mode": "default", "status": ["INITIALISING", "OK", "LOST", "BAD_INPUT"],
           "errors": [[0.1] * 6, wrong, wrong, None], "revision": "abc"}
    summary = status_summary([run])
    assert (summary["false_ok"], summary["published"], summary["true_ok_rate"]) == (1, 2, 0.25)
    assert summary["worst_false_ok"]["frame"] == 1
    with pytest.raises(ValueError, match="runs: expected runs of one code revision"):
        write_report([run, dict(run, revision="def")], tmp_path, "command", {})


def test_each_mode_gets_its_own_condition_table(tmp_path):
    from femtrack_core.validation.report import condition_rows, write_report
    good = {"patient": PATIENT, "variant": "squat", "condition": "bone_dark", "setup": "L0-F", "shape": "CT",
            "mode": "default", "status": ["INITIALISING", "OK"], "errors": [[0.1] * 6, [0.2] * 6],
            "cpu_s": [1.0, 0.1], "end_to_end_s": [1.0, 0.1], "reasons": ["", ""], "revision": "abc"}
    runs = [good, dict(good, condition="rig_combined"), dict(good, mode="paper"),
            dict(good, mode="paper", condition="rig_combined", errors=[[0.1] * 6, [3.5] + [0.2] * 5])]
    rows = condition_rows(runs)
    assert [(row["mode"], row["condition"]) for row in rows] == [
        ("default", "bone_dark"), ("default", "rig_combined"), ("paper", "bone_dark"), ("paper", "rig_combined")]
    assert [row["status"]["false_ok"] for row in rows] == [0, 0, 0, 1]
    text = write_report(runs, tmp_path, "command", {}).read_text()
    assert "## Conditions (good sequences): squat variant, default mode" in text
    assert "## Conditions (good sequences): squat variant, paper mode" in text


def test_a_run_without_clicks_is_reported_beside_the_same_sequence_with_clicks(tmp_path):
    import json

    from femtrack_core.validation.report import automatic_rows, write_report
    clicked = {"patient": PATIENT, "variant": "squat", "condition": "bone_dark", "setup": "L0-F", "shape": "CT",
               "mode": "default", "status": ["INITIALISING", "OK"], "errors": [[0.1] * 6, [0.2] * 6],
               "cpu_s": [7.0, 0.1], "end_to_end_s": [5.0, 0.1], "reasons": ["", ""], "revision": "abc"}
    near = dict(clicked, clicks=False, errors=[[1.6, 0.1, 0.1, 0.1, 2.0, 0.1], [0.2] * 6],
                end_to_end_s=[9.0, 0.1], cpu_s=[12.0, 0.1], initialisation=["global search: ...", ""])
    slow = dict(near, end_to_end_s=[12.0, 0.1])
    lost = dict(near, status=["LOST", "INITIALISING"], reasons=["automatic initialisation: no candidate", ""],
                errors=[[90.0] * 6, [0.2] * 6], initialisation=["", "global search: ..."])
    # LOST only because the SSM shape fitted without clicks is not verified: the search found the pose, and
    # found it again at frame 1 (a re-acquisition too, though not published).
    unverified = dict(near, status=["LOST", "LOST"], reasons=["not verified about the long axis: ...", ""],
                      initialisation=["global search: ...", "global search: ..."])
    # LOST only because the views do not determine the pose (L0-L10): found, as the run with clicks is LOST too.
    undetermined = dict(near, status=["LOST", "LOST"],
                        reasons=["pose not determined by the views (their beams 10 deg apart): ...", ""],
                        initialisation=["global search: ...", ""])
    rows = automatic_rows([near, slow, lost, unverified, undetermined], [clicked])
    assert [row["agrees"] for row in rows] == [True, False, False, True, True]
    assert rows[0]["difference"] == pytest.approx((1.5, 1.9))
    assert rows[2]["frame0"] == {"status": "LOST", "reason": "automatic initialisation: no candidate"}
    assert rows[2]["reacquired"] == 1 and rows[2]["status"]["false_ok"] == 0
    assert [row["reacquired"] for row in rows] == [0, 0, 1, 1, 0]
    readme = write_report([clicked, near], tmp_path, "command", {})
    text = readme.read_text()
    assert "## Automatic initialisation" in text and "Good sequences: 1 of 1 agree" in text
    # The run without clicks is not pooled with the others (1 finished sequence, 2 frames).
    assert "Finished sequences: 1; frames: 2." in text
    assert len(json.loads((tmp_path / "results.json").read_text())["runs"]) == 2


def test_the_pooled_errors_leave_out_frames_where_the_search_found_no_pose():
    from femtrack_core.validation.report import aggregate
    searched = {"patient": PATIENT, "variant": "squat", "condition": "nominal", "setup": "L0-L10", "shape": "SSM",
                "mode": "default", "status": ["LOST", "LOST", "LOST"], "errors": [[0.5] * 6, [60.0] * 6, [0.7] * 6],
                "reasons": ["pose not determined by the views", "automatic initialisation: no candidate pose is "
                            "supported by the images", "pose not determined by the views"], "revision": "abc",
                "surface": None, "elapsed_s": [0.1] * 3, "lost": [True] * 3, "initial_error": [0.5] * 6}
    errors = aggregate([searched])["squat/default"]["groups"]["SSM(L0-L10)"]["errors"]
    # Frames 0 and 2 only: the refused candidate of frame 1 is not a pose the tracker fitted.
    assert errors["n"] == 2 and errors["median_abs"]["rot_X"] == pytest.approx(0.6)  # frames 0 and 2: the refused candidate is not pooled


def test_the_speed_report_gives_each_mode_its_false_ok_count(tmp_path):
    from femtrack_ros.benchmarks.speed import STAGES, summarise, write_report
    run = {"patient": PATIENT, "setup": "L0-F", "shape": "CT", "mode": "default",
           "status": ["INITIALISING", "OK", "OK", "LOST"], "errors": [[0.1] * 6, [0.2] * 6, [3.5] + [0.1] * 5, None],
           "reasons": ["", "", "", "view a: ..."], "lost": [False, False, False, True],
           "end_to_end_s": [1.0, 0.03, 0.03, 0.03], "cpu_s": [1.5, 0.04, 0.04, 0.04],
           "stages": {stage: [0.0] * 4 for stage in STAGES}, "predicted_sd": [[0.1] * 6] * 4}
    summary = summarise([run])
    assert (summary["default"]["published"], summary["default"]["false_ok"]) == (3, 1)
    settings = {"revision": "abc", "machine": "x86_64", "cpus": 2, "python": "3", "load_before": "0",
                "load_after": "0", "cpu_probe_ms": (0.4, 0.4), "peak_rss_mib": 400.0, "preparation_peak_rss_mib": 300.0}
    text = write_report([run], summary, tmp_path, "command", settings).read_text()
    assert "| default | 3 | 30.0 |" in text and "| 1 | 3 | **1** |" in text and "code revision `abc`" in text
