"""Speed benchmark (issue 5): per-stage timings, frames/s and accuracy of both modes.

``python -m femtrack_ros.benchmarks.speed [--patients S05 S13 S21] [--setups L0-L10 L0-F]
[--shapes CT SSM] [--modes default paper]`` (``make benchmark-speed``).

Each sequence of the validation protocol (:mod:`femtrack_core.validation.protocol`,
flexion variant: a static rig and a moving knee, as a live session sees it;
1024 x 1024 DRRs) is fed frame by frame through the node's own path without
DDS (:func:`femtrack_ros.benchmarks.driver.run_sequence`, the node's default
parameters but ``mode``). Stages:

* ``contours``: edge extraction in both images;
* ``matching``: model silhouettes and their matching to the contours (every
  cost or residual evaluation);
* ``optimiser``: the rest of the tracker (GA operators, Gauss--Newton
  solves, shape fit);
* ``messages``: image conversion in and output messages built;
* ``publish``: serialisation of the outputs.

Frame 0 (landmarks, global search, shape fit) is an initialisation reported
on its own; the frame rates are over frames 1..T-1. Accuracy is the pose
error in the true anatomical frame (as the validation benchmark), both
modes on the same frames. Peak memory is the maximum resident set of the process
that tracks: the SSM and the DRRs are built (or loaded) first in this process,
then a fresh one (spawned, not forked) loads the cached images and tracks, so
that rendering's memory (~3.7 GB for a cold cache) is not counted as the
tracker's. Writes ``SPEED.md`` and ``speed.json`` to ``--output``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.tracker import MODES
from femtrack_core.validation.evaluation import AXES, UNITS, precision
from femtrack_core.validation.protocol import DEFAULT_PATIENTS, SETUPS, ProtocolConfig, benchmark_ssm, load_patient, record
from femtrack_core.validation.report import SHAPES, status_summary, tracked_frames
from femtrack_ros.benchmarks.provenance import cpu_probe_ms, revision
from femtrack_ros.benchmarks.driver import STAGES, run_sequence
from femtrack_ros.parameters import default_config

#: Default folders, under the current directory.
DEFAULT_OUTPUT = Path("out") / "benchmark" / "report"
DEFAULT_WORK = Path("out") / "benchmark"
#: The issue's targets: default median and p95 end-to-end ms per frame; paper frames/s.
TARGETS = {"default_median_ms": 33.0, "default_p95_ms": 50.0, "paper_fps": 1.0, "memory_mib": 1024.0}


def summarise(runs: list) -> dict:
    """Frame-rate, stage and accuracy statistics per mode (frames 1..T-1 for timings)."""
    summary = {}
    for mode in sorted({run["mode"] for run in runs}):
        mine = [run for run in runs if run["mode"] == mode]
        totals = np.concatenate([run["end_to_end_s"][1:] for run in mine])
        cpu = np.concatenate([run["cpu_s"][1:] for run in mine])
        first = np.array([run["end_to_end_s"][0] for run in mine])
        stages = {stage: float(np.median(np.concatenate([run["stages"][stage][1:] for run in mine])))
                  for stage in STAGES}
        errors = {}
        for shape in SHAPES:
            for setup in SETUPS:
                cell = [run for run in mine if run["shape"] == shape and run["setup"] == setup]
                tracked = np.concatenate([tracked_frames(run)[0] for run in cell]) if cell else np.empty((0, 6))
                if len(tracked):
                    errors[f"{shape}({setup})"] = np.median(np.abs(tracked), axis=0).tolist()
        # Every accuracy figure with its false-OK count: published poses off by more than 3 deg or 3 mm.
        status = status_summary(mine)
        summary[mode] = {
            "frames": int(totals.size), "median_ms": 1e3 * float(np.median(totals)),
            "p95_ms": 1e3 * float(np.percentile(totals, 95)), "fps_median": float(1.0 / np.median(totals)),
            "fps_mean": float(totals.size / totals.sum()), "frame0_median_s": float(np.median(first)),
            "cpu_median_ms": 1e3 * float(np.median(cpu)),
            "stages_median_ms": {stage: 1e3 * value for stage, value in stages.items()},
            "lost_frames": int(sum(sum(run["lost"]) for run in mine)), "median_abs_error": errors,
            "published": status["published"], "false_ok": status["false_ok"]}
    return summary


def write_report(runs: list, summary: dict, output_dir: Path, command: str, settings: dict) -> Path:
    """``SPEED.md`` and ``speed.json`` in ``output_dir``."""
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "speed.json").write_text(json.dumps({"settings": settings, "summary": summary, "runs": runs})
                                           + "\n")
    lines = ["# Speed benchmark (issue 5)", "", f"Command: `{command}` (code revision `{settings['revision']}`)", "",
             f"Machine: {settings['machine']}; {settings['cpus']} CPUs; Python {settings['python']}; "
             f"load average before the run {settings['load_before']}, after {settings['load_after']}; "
             f"CPU probe (`provenance.cpu_probe_ms`: 10^6 float32 square roots, median CPU ms; 0.41 on a fast day, "
             f"~1 on a slow one) before {settings['cpu_probe_ms'][0]:.2f}, after {settings['cpu_probe_ms'][1]:.2f}.",
             "",
             "End-to-end time per biplane frame (two 1024 x 1024 images in -> pose and outputs serialised), "
             "frames 1..T-1 of every sequence; frame 0 (landmarks, global search, shape fit) separately.", "",
             "| mode | frames | median ms | p95 ms | frames/s (median) | CPU ms per frame (median) | "
             "frame 0 median s | lost frames | published (all frames) | false OK |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for mode, row in summary.items():
        lines.append(f"| {mode} | {row['frames']} | {row['median_ms']:.1f} | {row['p95_ms']:.1f} | "
                     f"{row['fps_median']:.2f} | {row['cpu_median_ms']:.1f} | {row['frame0_median_s']:.2f} | "
                     f"{row['lost_frames']} | {row['published']} | **{row['false_ok']}** |")
    lines += ["", "CPU ms per frame: CPU time of the process over the frame, all its threads (the tracker uses two); "
                  "unlike the wall-clock times it does not grow with what else the machine runs (see the load "
                  "average above)."]
    if {"default", "paper"} <= summary.keys():
        lines += ["", f"Speed ratio paper / default (median frame): "
                      f"{summary['paper']['median_ms'] / summary['default']['median_ms']:.0f}x."]
    lines += ["", "Median time per stage (ms):", "", "| mode | " + " | ".join(STAGES) + " |",
              "|---|" + "---|" * len(STAGES)]
    for mode, row in summary.items():
        lines.append(f"| {mode} | " + " | ".join(f"{row['stages_median_ms'][s]:.1f}" for s in STAGES) + " |")
    lines += ["", f"Peak resident memory of the process that tracks: {settings['peak_rss_mib']:.0f} MiB "
                  f"(target < {TARGETS['memory_mib']:.0f} MiB); the SSM and the DRRs were built or loaded "
                  f"before, in another process (its peak: {settings['preparation_peak_rss_mib']:.0f} MiB).", "",
              "Accuracy on the same frames: median |error| per axis in the true anatomical frame "
              "(" + ", ".join(f"{a} {u}" for a, u in zip(AXES, UNITS)) + "; without the frames where the "
              "search for the femur found no pose, as the validation report):", "",
              "| set-up | " + " | ".join(f"{mode} {a}" for mode in summary for a in AXES) + " |",
              "|---|" + "---|" * (len(AXES) * len(summary))]
    cells = sorted({cell for row in summary.values() for cell in row["median_abs_error"]})
    for cell in cells:
        values = [f"{v:.2f}" for row in summary.values() for v in row["median_abs_error"].get(cell, [np.nan] * 6)]
        lines.append(f"| {cell} | " + " | ".join(values) + " |")
    default = summary.get("default")
    if default is not None:
        met = [f"median {default['median_ms']:.1f} ms <= {TARGETS['default_median_ms']:.0f}: "
               f"{'met' if default['median_ms'] <= TARGETS['default_median_ms'] else 'MISSED'}",
               f"p95 {default['p95_ms']:.1f} ms <= {TARGETS['default_p95_ms']:.0f}: "
               f"{'met' if default['p95_ms'] <= TARGETS['default_p95_ms'] else 'MISSED'}"]
        if "paper" in summary:
            fps = summary["paper"]["fps_median"]
            met.append(f"paper {fps:.2f} frames/s >= {TARGETS['paper_fps']:.0f}: "
                       f"{'met' if fps >= TARGETS['paper_fps'] else 'MISSED'}")
        lines += ["", "Targets: " + "; ".join(met) + "."]
    default_runs = [run for run in runs if run["mode"] == "default"]
    if default_runs:
        # Frames 1..T-1 with a fitted pose (as the accuracy table).
        frames = [(run, [i for i in tracked_frames(run)[1] if i > 0]) for run in default_runs]
        predicted = np.array([run["predicted_sd"][i] for run, indices in frames for i in indices]).reshape(-1, 6)
        errors = np.array([run["errors"][i] for run, indices in frames for i in indices]).reshape(-1, 6)
        ids = np.concatenate([[k] * len(indices) for k, (_, indices) in enumerate(frames)])
        # To the covariance's order (translation, then rotation).
        errors = np.concatenate([errors[:, 3:], errors[:, :3]], axis=1)
        spread = precision(errors, ids)
        rms = np.sqrt(np.mean(errors ** 2, axis=0))
        lines += ["", "Per-frame uncertainty (default mode; translation X, Y, Z mm, then rotation X, Y, Z deg, "
                      "world axes; published on `/femtrack/pose_with_covariance`):", "",
                  "| | tX | tY | tZ | rX | rY | rZ |", "|---|---|---|---|---|---|---|",
                  "| median predicted SD | " + " | ".join(f"{v:.3f}" for v in np.median(predicted, axis=0)) + " |",
                  "| actual frame-to-frame SD (precision: errors minus their sequence's mean) | "
                  + " | ".join(f"{v:.3f}" for v in spread) + " |",
                  "| actual RMS error (with the bias) | " + " | ".join(f"{v:.3f}" for v in rms) + " |", "",
                  "The covariance is the local optimiser's (Gauss--Newton Hessian scaled by the residuals, "
                  "contour noise only); the errors are in the anatomical frame, the SDs about the world axes "
                  "(the axes differ, the magnitudes compare). Systematic errors (edge localisation, the SSM's "
                  "shape) are not in it."]
    readme = output_dir / "SPEED.md"
    readme.write_text("\n".join(lines) + "\n")
    return readme


def peak_rss_mib() -> float:
    """Maximum resident set of this process so far, MiB.

    Linux's ``VmHWM`` (the high-water mark of this process image), not
    ``getrusage``'s ``ru_maxrss``: that one survives ``fork`` and ``exec``, so
    a spawned child reports its parent's peak when the parent was the larger
    (a cold cache: the DRRs rendered in the parent showed up as the tracking
    process's 1.4 GB).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def track_all(patients, setups, shapes, modes, frames: int, overlays: bool, work: Path) -> tuple[list, float]:
    """Every sequence through the node's path in each mode, from the cached DRRs; the runs and this process's peak MiB.

    Runs in a process of its own (see the module notes); the images must be in
    ``work``'s cache already.
    """
    config = ProtocolConfig(n_frames=frames)
    ssm = benchmark_ssm(patients, work)
    runs = []
    for patient_id in patients:
        patient = load_patient(patient_id, ssm)
        recording = record(patient, "flexion", config, cache_dir=work / "images")
        for setup in setups:
            sequence = recording.sequence(setup)
            for shape in shapes:
                model = patient.ct_model if shape == "CT" else ssm
                for mode in modes:
                    run = run_sequence(sequence, model, default_config(mode=mode, publish_overlays=overlays))
                    run.update(patient=patient_id, setup=setup, shape=shape, mode=mode)
                    runs.append(run)
                    times = np.array(run["end_to_end_s"][1:]) * 1e3
                    print(f"{patient_id} {setup} {shape} {mode}: frame 0 {run['end_to_end_s'][0]:.2f} s, "
                          f"then median {np.median(times):.1f} ms, max {times.max():.1f} ms", flush=True)
    return runs, peak_rss_mib()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.speed",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--patients", nargs="+", default=list(DEFAULT_PATIENTS), metavar="SUBJECT")
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    parser.add_argument("--modes", nargs="+", default=["default", "paper"], choices=MODES)
    parser.add_argument("--frames", type=int, default=11, help="time steps per sequence")
    parser.add_argument("--overlays", action="store_true", help="build overlay images too (publish_overlays)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="report folder")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="SSM and image cache")
    arguments = parser.parse_args(argv)
    if lower_limb_dir() is None:
        parser.error("the llp26 data (../shared/data/llp26-lower-limb) was not found")
    load_before, probe_before = " ".join(f"{v:.2f}" for v in os.getloadavg()), cpu_probe_ms()
    # Preparation here: the SSM and the DRRs into the cache (rendered on first use).
    ssm = benchmark_ssm(arguments.patients, arguments.work)
    for patient_id in arguments.patients:
        record(load_patient(patient_id, ssm), "flexion", ProtocolConfig(n_frames=arguments.frames),
               cache_dir=arguments.work / "images")
    # Measurement in a fresh process that only tracks.
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs, tracking_peak = pool.submit(track_all, arguments.patients, arguments.setups, arguments.shapes,
                                          arguments.modes, arguments.frames, arguments.overlays,
                                          arguments.work).result()
    summary = summarise(runs)
    settings = {"revision": revision(), "patients": arguments.patients, "frames": arguments.frames,
                "overlays": arguments.overlays,
                "machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
                "load_before": load_before, "load_after": " ".join(f"{v:.2f}" for v in os.getloadavg()),
                "cpu_probe_ms": (probe_before, cpu_probe_ms()),
                "peak_rss_mib": tracking_peak, "preparation_peak_rss_mib": peak_rss_mib()}
    command = "python -m femtrack_ros.benchmarks.speed " + " ".join(argv if argv is not None else sys.argv[1:])
    readme = write_report(runs, summary, arguments.output, command.strip(), settings)
    print(readme.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
