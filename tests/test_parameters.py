"""The node's parameters (issue 14.2): one validation for the node and ``femtrack track``, start-up errors
without tracebacks, run-time changes applied or refused with a reason, never reported and ignored."""

import subprocess
import sys
import textwrap
import time

import pytest
import rclpy
from rclpy.parameter import Parameter

from _ros_env import REPO, domain_for, loopback_environment, loopback_process_environment

from femtrack_ros import topics
from femtrack_ros.node import FemtrackNode
from femtrack_ros.parameters import (BY_NAME, SPECS, NodeConfig, ParameterError, config_from_overrides,
                                     default_config, params_file_values)
from femtrack_ros.tools import track_command

DOMAIN = domain_for("test_parameters")

# The bad start-up values, and what both commands must say about them.
BAD_VALUES = {
    "mode:=banana": "parameter 'mode': got 'banana', expected one of 'paper', 'default'",
    "model_path:=/nonexistent.npz": "parameter 'model_path': got '/nonexistent.npz', expected an existing shape "
                                    "model (.npz) or mesh (.stl, .ply, .obj) file, or '' for the embedded default",
    "image_polarity:=grey": "parameter 'image_polarity': got 'grey', expected one of 'auto', 'bright', 'dark'",
    "side:=middle": "parameter 'side': got 'middle', expected one of 'auto', 'left', 'right'",
    "band_px:=-5.0": "parameter 'band_px': got -5.0, expected a number in [1, 500] (px)",
    "band_px:=0.5": "parameter 'band_px': got 0.5, expected a number in [1, 500] (px)",
    "band_px:=1000.0": "parameter 'band_px': got 1000.0, expected a number in [1, 500] (px)",
    "sync_slop:=abc": "parameter 'sync_slop': got 'abc' (a string), expected a number in [0, 10] (s)",
    "max_pending_frames:=0": "parameter 'max_pending_frames': got 0, expected an integer in [1, 100000]",
    "queue_policy:=newest": "parameter 'queue_policy': got 'newest', expected one of 'latest', 'all'",
    "bnad_px:=3": "parameter 'bnad_px': not a parameter of femtrack_node; expected one of mode, model_path",
}


# ------------------------------------------------------------------ the table
def test_descriptors_say_what_the_validation_checks():
    for spec in SPECS:
        descriptor = spec.descriptor()
        assert descriptor.read_only == (not spec.live), spec.name
        assert descriptor.description.startswith(spec.description)
        if spec.low is not None:
            (limits,) = descriptor.integer_range if spec.type is int else descriptor.floating_point_range
            assert (limits.from_value, limits.to_value) == (spec.low, spec.high), spec.name
            spec.coerce(spec.type(spec.low)), spec.coerce(spec.type(spec.high))  # both ends are allowed
        if spec.choices:
            assert all(choice in descriptor.additional_constraints for choice in spec.choices)
        assert spec.coerce(spec.default) == spec.default  # every default is valid


def test_node_config_has_one_field_per_parameter_and_the_defaults():
    config = NodeConfig()
    assert config == default_config()
    assert [field for field in vars(config)] == [spec.name for spec in SPECS if spec.in_config]
    assert all(getattr(config, spec.name) == spec.default for spec in SPECS if spec.in_config)
    assert config.tracker_config().band_px == BY_NAME["band_px"].default
    with pytest.raises(ParameterError, match="parameter 'band_px': got -1.0"):
        config.replace(band_px=-1.0)


def test_integers_are_accepted_for_doubles(tmp_path):
    assert config_from_overrides(["band_px:=40"]).band_px == 40.0
    assert isinstance(config_from_overrides(["band_px:=40"]).band_px, float)
    params = tmp_path / "params.yaml"
    params.write_text("/**/femtrack_node:\n  ros__parameters:\n    band_px: 30\n")
    assert config_from_overrides(params_files=[params]).band_px == 30.0


def test_a_cross_check_names_both_parameters():
    with pytest.raises(ParameterError, match=r"parameter 'edge_high_threshold': got 0.01, expected a number >= "
                                             r"edge_low_threshold \(0.02\)"):
        default_config(edge_high_threshold=0.01)


def test_params_file_sections_match_the_node_as_rclpy_matches_them(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text(textwrap.dedent("""\
        /**:
          ros__parameters: {band_px: 30, seed: 1}
        femtrack_node:                # the root namespace only: not /femtrack/femtrack_node
          ros__parameters: {seed: 2}
        /femtrack/femtrack_node:
          ros__parameters: {seed: 3}
        /*/femtrack_node:
          ros__parameters: {edge_sigma_px: 3}
        other_node:
          ros__parameters: {band_px: 99}
        """))
    assert params_file_values(params) == {"band_px": 30, "seed": 3, "edge_sigma_px": 3}
    assert params_file_values(params, "/knee1") == {"band_px": 30, "seed": 1, "edge_sigma_px": 3}
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(args=["--ros-args", "--params-file", str(params)], context=context)
        try:
            node = FemtrackNode(context=context)
            values = {name: node.get_parameter(name).value for name in ("band_px", "seed", "edge_sigma_px")}
            node.destroy_node()
        finally:
            rclpy.shutdown(context=context)
    assert values == {"band_px": 30.0, "seed": 3, "edge_sigma_px": 3.0}


# ------------------------------------------------------- start-up (the CLIs)
@pytest.fixture(scope="module")
def node_start_ups():
    """``femtrack node --ros-args -p VALUE`` for every bad value, run concurrently: value -> CompletedProcess."""
    processes = {value: subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "node", "--ros-args", "-p", value],
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                         env=loopback_environment(DOMAIN))
                 for value in BAD_VALUES}
    results = {}
    try:
        for value, process in processes.items():
            stdout, stderr = process.communicate(timeout=120)
            results[value] = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
    return results


@pytest.mark.parametrize("value", BAD_VALUES)
def test_a_bad_start_up_value_is_one_error_line_and_exit_1(node_start_ups, value):
    # Before: a Python traceback (rclpy's InvalidParameterValueException and others).
    result = node_start_ups[value]
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert "Traceback" not in output
    lines = output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("[ERROR]") and BAD_VALUES[value] in lines[0], output


@pytest.mark.parametrize("value", BAD_VALUES)
def test_femtrack_track_refuses_the_same_values_with_the_same_words(value, tmp_path, capsys):
    # Before: `femtrack track -p band_px:=0.5` (or 1000.0, max_pending_frames:=0) was accepted.
    assert track_command.main([str(tmp_path / "no_input"), "-o", str(tmp_path / "out"), "-p", value]) == 1
    assert BAD_VALUES[value] in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_femtrack_track_takes_a_params_file(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("/**/femtrack_node:\n  ros__parameters:\n    band_px: 0.5\n")
    assert track_command.main([str(tmp_path / "no_input"), "-o", str(tmp_path / "out"),
                               "--params-file", str(params)]) == 1
    assert BAD_VALUES["band_px:=0.5"] in capsys.readouterr().err


# --------------------------------------------------------------- run time
@pytest.fixture
def configured_node():
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(context=context)
        node = FemtrackNode(context=context, parameter_overrides=[Parameter("autostart", value=False)])
        node.trigger_configure()
        try:
            yield node
        finally:
            node.destroy_node()
            rclpy.shutdown(context=context)


def wait_until(condition, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_read_only_parameters_are_refused_with_a_reason(configured_node):
    # Before: set_parameters answered successful=True for mode, world_frame and publish_overlays
    # and changed nothing (the next configure then failed on the stored value).
    for name, value in (("mode", "paper"), ("world_frame", "map"), ("image_qos", "reliable"), ("seed", 5),
                        ("queue_policy", "all")):
        (result,) = configured_node.set_parameters([Parameter(name, value=value)])
        assert not result.successful and "read-only" in result.reason, (name, result.reason)
        assert configured_node.get_parameter(name).value == BY_NAME[name].default
        assert configured_node.describe_parameter(name).read_only


def test_live_parameters_are_applied_from_the_next_frame(configured_node):
    results = configured_node.set_parameters([Parameter("band_px", value=30), Parameter("min_support", value=0.2),
                                              Parameter("publish_overlays", value=True),
                                              Parameter("max_pending_frames", value=7)])
    assert all(result.successful for result in results), [r.reason for r in results]
    assert configured_node.get_parameter("band_px").value == 30.0  # an integer for a double
    tracker = configured_node._processor.tracker
    assert wait_until(lambda: tracker.config.band_px == 30.0 and tracker.config.min_support == 0.2)
    assert configured_node._processor._publish_overlays and configured_node._settings.max_pending_frames == 7


@pytest.mark.parametrize("changes, words", [
    ({"band_px": 0.5}, "out of range"),
    ({"edge_low_threshold": 0.5}, "parameter 'edge_high_threshold': got 0.05, expected a number >= "
                                  "edge_low_threshold (0.5)"),
    ({"band_px": "wide"}, "Wrong parameter type"),
])
def test_bad_run_time_values_are_refused_and_change_nothing(configured_node, changes, words):
    result = configured_node.set_parameters_atomically([Parameter(k, value=v) for k, v in changes.items()])
    assert not result.successful and words in result.reason, result.reason
    for name in changes:
        assert configured_node.get_parameter(name).value == BY_NAME[name].default
    time.sleep(0.1)
    assert configured_node._processor.tracker.config.band_px == BY_NAME["band_px"].default


def test_the_node_lives_in_its_default_namespace(configured_node):
    assert configured_node.get_fully_qualified_name() == f"{topics.DEFAULT_NAMESPACE}/{topics.NODE_NAME}"
