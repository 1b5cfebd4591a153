"""Lifecycle requests from another process (issue 14.1): no request can kill the node.

rclpy 7.1.6 (rclpy issue #1209) raised inside the change_state service when a
transition was sent by id that the current state does not have, and the node
process died; by label it answered success=False. The node (its own process
here) now answers success=False both ways, logs why, and keeps serving.
"""

import subprocess
import sys
import time

import pytest
import rclpy
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor

from _ros_env import REPO, domain_for, loopback_environment, loopback_process_environment

from femtrack_ros import topics
from femtrack_ros.shutdown import is_shutdown_race

DOMAIN = domain_for("test_lifecycle")
NODE = f"{topics.DEFAULT_NAMESPACE}/{topics.NODE_NAME}"


@pytest.fixture(scope="module")
def node_process(tmp_path_factory):
    log = tmp_path_factory.mktemp("lifecycle") / "node.log"
    with open(log, "w") as stream:
        process = subprocess.Popen([sys.executable, "-m", "femtrack_ros.node"], stdout=stream,
                                   stderr=subprocess.STDOUT, cwd=REPO, env=loopback_environment(DOMAIN))
    yield process, log
    if process.poll() is None:
        process.terminate()
        process.wait(timeout=30)


@pytest.fixture(scope="module")
def client(node_process):
    """A node of this process calling the femtrack node's services."""
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(context=context)
    node = rclpy.create_node("test_lifecycle_manager", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    services = {"change_state": node.create_client(ChangeState, f"{NODE}/change_state"),
                "get_state": node.create_client(GetState, f"{NODE}/get_state"),
                "set_parameters": node.create_client(SetParameters, f"{NODE}/set_parameters")}
    for service in services.values():
        assert service.wait_for_service(timeout_sec=120), service.srv_name

    def call(name, request):
        future = services[name].call_async(request)
        executor.spin_until_future_complete(future, timeout_sec=30)
        assert future.done(), f"no answer from {name} (the node died?)"
        return future.result()

    # autostart: wait until the node is active before testing transitions from there.
    deadline = time.monotonic() + 120
    while call("get_state", GetState.Request()).current_state.id != State.PRIMARY_STATE_ACTIVE:
        assert time.monotonic() < deadline, "the node did not become active"
        time.sleep(0.2)
    yield call
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)


def change(call, **transition) -> bool:
    return call("change_state", ChangeState.Request(transition=Transition(**transition))).success


def state(call) -> str:
    return call("get_state", GetState.Request()).current_state.label


def test_invalid_transitions_by_id_and_label_are_refused_and_the_node_lives(client, node_process):
    process, log = node_process
    assert state(client) == "active"
    assert not change(client, id=Transition.TRANSITION_CONFIGURE)  # killed the node before
    assert not change(client, label="configure")
    assert not change(client, id=99)  # no such transition at all
    assert process.poll() is None and state(client) == "active"
    # Valid transitions still work, by id and by label.
    assert change(client, id=Transition.TRANSITION_DEACTIVATE) and state(client) == "inactive"
    assert not change(client, id=Transition.TRANSITION_DEACTIVATE)  # not from inactive
    assert change(client, label="cleanup") and state(client) == "unconfigured"
    assert not change(client, id=Transition.TRANSITION_ACTIVATE)  # the second case: activate when unconfigured
    assert not change(client, label="activate")
    assert process.poll() is None and state(client) == "unconfigured"
    assert change(client, id=Transition.TRANSITION_CONFIGURE) and change(client, label="activate")
    assert state(client) == "active"
    text = log.read_text()
    assert "Traceback" not in text
    assert "change_state: refused transition 1: not available in state 'active' (available: deactivate (4)" in text
    assert "refused transition 3: not available in state 'unconfigured'" in text


def test_parameters_set_from_another_process_are_applied_or_refused(client):
    def set_parameter(name, **value):
        request = SetParameters.Request(parameters=[Parameter(name=name, value=ParameterValue(**value))])
        (result,) = client("set_parameters", request).results
        return result

    result = set_parameter("mode", type=ParameterType.PARAMETER_STRING, string_value="paper")
    assert not result.successful and "read-only" in result.reason
    result = set_parameter("band_px", type=ParameterType.PARAMETER_INTEGER, integer_value=30)
    assert result.successful, result.reason
    result = set_parameter("band_px", type=ParameterType.PARAMETER_DOUBLE, double_value=0.5)
    assert not result.successful and "band_px" in result.reason


def test_the_wait_set_error_of_a_signal_shutdown_is_told_from_other_errors():
    """rclpy's race of a signal's shutdown with the executor's wait set is a shutdown; other errors are not."""
    with loopback_process_environment(DOMAIN):
        context = rclpy.Context()
        rclpy.init(context=context)
    race = RuntimeError("failed to initialize wait set: the given context is not valid, either rcl_init() was not "
                        "called or rcl_shutdown() was called., at ./src/rcl/wait.c:130")
    try:
        assert not is_shutdown_race(race, context)  # the context is still up: a real error
    finally:
        rclpy.shutdown(context=context)
    assert is_shutdown_race(race, context)
    assert not is_shutdown_race(RuntimeError("failed to create subscription"), context)
    assert not is_shutdown_race(ValueError("the given context is not valid"), context)
