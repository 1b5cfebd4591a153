"""Track a simulated sequence with the embedded SSM and print the pose errors.

``python -m femtrack_core.demo [--mode default|paper] [--frames N] [--seed S]``

The sequence is generated deterministically from the embedded default SSM: a
"patient" femur drawn from the model (weights ~ N(0, sigma^2)), imaged as
silhouettes in the paper's L0--F rig while it flexes 8 deg per frame, with
landmark clicks at t = 0 carrying 2 px of Gaussian noise. The tracker knows
only the SSM, the calibrations, the clicks and the contours. Errors are
reported in the true femur's anatomical frame (Grood & Suntay axes, see
:mod:`femtrack_core.anatomy`): X medio-lateral, Y antero-posterior, Z long axis.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from femtrack_core.anatomy import model_anatomical_frame
from femtrack_core.simulate import pose_error, simulate_sequence
from femtrack_core.ssm import default_model
from femtrack_core.tracker import MODES, FemurTracker, TrackerConfig


def run(mode: str = "default", n_frames: int = 6, seed: int = 0, out=sys.stdout) -> np.ndarray:
    """Simulate, track and print; returns the (n_frames, 6) errors (deg, deg, deg, mm, mm, mm)."""
    model = default_model()
    sequence = simulate_sequence(model, n_frames=n_frames, seed=seed)
    frame = model_anatomical_frame(model, sequence.true_weights)
    tracker = FemurTracker(model, TrackerConfig(mode=mode, seed=seed))
    initial = tracker.initialise(sequence.frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    print(f"femtrack demo: {mode} mode, {n_frames} frames, default SSM ({model.n_vertices} vertices, "
          f"{model.n_modes} modes), L0-F rig, 2 px landmark noise", file=out)
    rotation, translation = pose_error(initial.pose, sequence.frames[0].true_pose, frame)
    print(f"landmark initialisation: |rotation| max {np.abs(rotation).max():.2f} deg, "
          f"|translation| max {np.abs(translation).max():.2f} mm", file=out)
    header = ("frame", "rX deg", "rY deg", "rZ deg", "tX mm", "tY mm", "tZ mm", "mean D mm", "time s")
    print(" ".join(f"{h:>9}" for h in header), file=out)
    errors = []
    for simulated in sequence.frames:
        started = time.perf_counter()
        result = tracker.track(simulated.views, simulated.contours)
        elapsed = time.perf_counter() - started
        rotation, translation = pose_error(result.pose, simulated.true_pose, frame)
        errors.append(np.concatenate([rotation, translation]))
        print(f"{result.frame_index:>9d} " + " ".join(f"{e:>9.3f}" for e in errors[-1])
              + f" {result.mean_distance:>9.3f} {elapsed:>9.2f}", file=out)
    errors = np.array(errors)
    median = np.median(np.abs(errors), axis=0)
    print(f"{'median|e|':>9} " + " ".join(f"{e:>9.3f}" for e in median), file=out)
    shape_error = model.instance(tracker.shape_weights) - sequence.true_vertices
    print(f"shape: RMS vertex distance to the true shape {np.sqrt(np.mean(np.sum(shape_error ** 2, 1))):.2f} mm "
          f"(mean shape: {np.sqrt(np.mean(np.sum((model.mean - sequence.true_vertices) ** 2, 1))):.2f} mm)",
          file=out)
    return errors


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack demo", description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="default")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    arguments = parser.parse_args(argv)
    if arguments.frames < 1:
        parser.error("--frames: expected an integer >= 1")
    run(arguments.mode, arguments.frames, arguments.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
