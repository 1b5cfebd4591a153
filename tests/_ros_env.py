"""The DDS environment of a test's subprocesses: discovery on loopback, a domain of its own."""

import os
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Test modules that start DDS participants, each with its own domain (see :func:`domain_for`).
_DOMAIN_OFFSETS = ("test_bag", "test_topic_commands", "test_node", "test_bad_input", "test_soak", "test_lifecycle",
                   "test_names", "test_replay", "test_parameters", "test_queue_policy")


def domain_for(module: str) -> str:
    """The DDS domain of a test module for this run.

    ``FEMTRACK_TEST_DOMAINS=50-59`` keeps every module's domain in that range
    (several test runs on one machine then stay apart); otherwise each module
    gets one of 1-100 from the process id, different for every module.
    """
    offset = _DOMAIN_OFFSETS.index(module)
    allowed = os.environ.get("FEMTRACK_TEST_DOMAINS")
    if allowed:
        low, _, high = allowed.partition("-")
        low, high = int(low), int(high or low)
        return str(low + offset % (high - low + 1))
    return str(1 + (os.getpid() + 17 * offset) % 100)


def loopback_environment(domain_id: str) -> dict:
    """``os.environ`` plus LOCALHOST discovery, ``domain_id`` and the repository on PYTHONPATH."""
    environment = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain_id)
    environment["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), environment.get("PYTHONPATH")]))
    return environment


@contextmanager
def loopback_process_environment(domain_id: str):
    """Set LOCALHOST discovery and ``domain_id`` in this process (for in-process nodes); restore on exit."""
    keys = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")
    saved = {key: os.environ.get(key) for key in keys}
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain_id)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
