"""Where a benchmark run comes from: the code revision and the tracker configuration.

Every run the validation benchmark saves carries :func:`revision` and
:func:`config_digest`; its cache file is named by them, and the report is
built from the runs of one revision only (and prints it), so that a report
never mixes code versions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
from pathlib import Path

#: The repository the package is run from (``femtrack_ros/benchmarks/`` is two levels below it).
REPOSITORY = Path(__file__).resolve().parents[2]


def revision(repository: Path = REPOSITORY) -> str:
    """``git describe --always --dirty`` of the checkout; a dirty tree gets a hash of its diff too.

    ``"...-dirty"`` alone would name every uncommitted state alike, so runs
    of two different edits would share a cache: the suffix
    ``+<sha256 of git diff HEAD, 8 hex>`` keeps them apart.

    Raises
    ------
    RuntimeError
        If ``repository`` is not a git checkout (a run must name its code).
    """
    try:
        described = _git(repository, "describe", "--always", "--dirty")
        if described.endswith("-dirty"):
            # Untracked files count too: a new module changes what runs.
            diff = _git(repository, "diff", "HEAD") + _git(repository, "status", "--porcelain", "--untracked-files=all")
            described += "+" + hashlib.sha256(diff.encode()).hexdigest()[:8]
    except (OSError, subprocess.CalledProcessError) as error:
        raise RuntimeError(f"repository: expected a git checkout to name the code revision, got {repository} "
                           f"({error})") from None
    return described


def config_digest(config) -> str:
    """Short hash of every field of a configuration dataclass (e.g. the node's :class:`NodeConfig`)."""
    if not dataclasses.is_dataclass(config):
        raise ValueError(f"config: expected a dataclass instance, got {type(config).__name__}")
    text = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _git(repository: Path, *arguments: str) -> str:
    return subprocess.run(["git", "-C", str(repository), *arguments], check=True, capture_output=True,
                          text=True).stdout.strip()
