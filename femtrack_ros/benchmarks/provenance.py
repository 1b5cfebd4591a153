"""Where a benchmark run comes from: the code revision, the tracker configuration and the machine's speed.

Every run the validation benchmark saves carries :func:`revision` and
:func:`config_digest`; its cache file is named by them, and the report is
built from the runs of one revision only (and prints it), so that a report
never mixes code versions. The timing benchmarks also print
:func:`cpu_probe_ms` before and after their run: this machine's speed varies
from day to day by more than most changes of the code do.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import time
from pathlib import Path

import numpy as np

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


def cpu_probe_ms(repeats: int = 50) -> float:
    """CPU time of a fixed workload, ms (median of ``repeats``): how fast a core of this machine is right now.

    The square roots of 10^6 float32 numbers. Measured on this 2-core
    machine: 0.41 ms on a fast day, 1.05 ms with a free core on a slower
    one, 3.8 ms while it was shared; a frame's CPU time followed it (paper
    mode 0.99 s per frame at 0.41 ms, 2.5 s at about 1 ms). A report prints
    it so that its times can be compared with another day's.
    """
    values = np.random.default_rng(0).random(1_000_000, dtype=np.float32)
    times = []
    for _ in range(repeats):
        started = time.process_time()
        np.sqrt(values)
        times.append(time.process_time() - started)
    return float(np.median(times) * 1e3)


def _git(repository: Path, *arguments: str) -> str:
    return subprocess.run(["git", "-C", str(repository), *arguments], check=True, capture_output=True,
                          text=True).stdout.strip()
