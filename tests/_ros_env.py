"""The DDS environment of a test's subprocesses: discovery on loopback, a domain of its own."""

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def loopback_environment(domain_id: str) -> dict:
    """``os.environ`` plus LOCALHOST discovery, ``domain_id`` and the repository on PYTHONPATH."""
    environment = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain_id)
    environment["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), environment.get("PYTHONPATH")]))
    return environment
