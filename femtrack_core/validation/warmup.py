"""Compile the tracker's Numba kernels once, at setup, by tracking a small simulated scene.

``python -m femtrack_core.validation.warmup`` (run by ``tools/setup_venv.sh``).
The kernels are compiled on first use and cached next to their sources
(``__pycache__``, Numba's ``cache=True``); without this the first frame 0
of a checkout took 78 s instead of 5 s on 2 cores. The scene is a 256 x 256
silhouette-only sequence of the embedded SSM, tracked as the node does:
found by the automatic initialisation (global search, GA, shape fit),
tracked for a frame (band edges, Gauss--Newton, loss tests) and, in paper
mode, from its true pose (the GA on contour vertices).
"""

from __future__ import annotations

import time

import numpy as np

from femtrack_core.ssm import default_model
from femtrack_core.tracker import FemurTracker
from femtrack_core.tracker_config import TrackerConfig
from femtrack_core.validation.simulate import simulate_sequence


def compile_kernels() -> float:
    """Track the warm-up scene in both modes; the seconds it took.

    Raises
    ------
    RuntimeError
        If the default mode's poses fail the image tests (the installation tracks wrongly).
    """
    started = time.perf_counter()
    model = default_model()
    sequence = simulate_sequence(model, n_frames=2, image_size=(256, 256), pixel_spacing_mm=1.2, seed=3)
    frames = [(frame.views, tuple((image * 255).astype(np.uint8) for image in frame.images))
              for frame in sequence.frames]
    tracker = FemurTracker(model, TrackerConfig(auto_orientations=200))
    results = [tracker.track_images(views, images) for views, images in frames]
    # The SSM's shape fitted without clicks is not verified about the long axis, so its frames are LOST with their
    # image tests passed: those are what show that the installation tracks.
    if not all(result.passed_image_tests or not result.lost for result in results):
        raise RuntimeError(f"warm-up: the simulated scene was lost: {[r.lost_reason for r in results]}")
    paper = FemurTracker(model, TrackerConfig(mode="paper"), shape_weights=sequence.true_weights)
    paper.initialise_from_pose(sequence.frames[0].true_pose)
    paper.track_images(*frames[0])
    return time.perf_counter() - started


if __name__ == "__main__":
    print(f"compiled the tracker's kernels in {compile_kernels():.0f} s")
