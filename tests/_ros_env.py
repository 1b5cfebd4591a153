"""The DDS environment of a test's subprocesses: discovery on loopback, a domain of its own."""

import os
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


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
