"""Paper mode's poses are the same, bit for bit, on any machine for a seed (issue 13).

``python -m femtrack_ros.benchmarks.reproducibility [--source drr|scene] [--frames N]``

A machine differs from another by the code its numerical libraries pick for
its CPU and by its thread counts. This runs the same paper-mode track once
per *emulated machine*, each in a subprocess whose environment makes the
libraries pick other code, and compares the poses bit for bit with the first
run's:

* OpenBLAS kernels: ``OPENBLAS_CORETYPE`` (Prescott: SSE3, no FMA;
  Sandybridge: AVX; Haswell and Zen: AVX2 + FMA; SkylakeX: AVX-512);
* NumPy's SIMD loops: ``NPY_DISABLE_CPU_FEATURES`` (AVX2 or baseline only);
* glibc's libm variants: ``GLIBC_TUNABLES`` (no FMA, no AVX2);
* Numba's code generation: ``NUMBA_CPU_NAME`` (its own on-disk cache);
* threads: ``NUMBA_NUM_THREADS``, ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``.

Sources: ``scene``, the silhouette scene of the tests (an SSM instance's
rendered masks, landmark clicks with noise; :class:`FemurTracker` from the
images: landmark initialisation, GA, shape fit, GA, then a GA per frame);
``drr``, patient S05's flexion L0--F DRRs with the SSM through the node's
path (:func:`~femtrack_ros.benchmarks.driver.run_sequence`), the
``make benchmark-speed`` cache. The same package versions
(``requirements.lock``) are assumed: another NumPy or Numba may round
otherwise.

Exit status 1 if anything a variant computed differs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from femtrack_core.cost import ContourObservation, silhouette_cost
from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.pose_search import posed_population
from femtrack_core.ssm import default_model
from femtrack_core.tracker import PAPER_HALF_RANGE, FemurTracker, TrackerConfig
from femtrack_core.validation.protocol import ProtocolConfig, benchmark_ssm, load_patient, record
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_ros.benchmarks.driver import run_sequence
from femtrack_ros.parameters import default_config

#: name -> environment of an emulated machine (added to this one's).
VARIANTS = {
    "this machine": {},
    "OpenBLAS Prescott (SSE3, no FMA), 1 thread each (Numba, OpenMP, OpenBLAS)": {
        "OPENBLAS_CORETYPE": "Prescott", "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1"},
    "OpenBLAS Zen, NumPy without AVX-512": {"OPENBLAS_CORETYPE": "Zen",
                                            "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"},
    "glibc libm without FMA/AVX2, NumPy baseline only, OpenBLAS Sandybridge": {
        "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX512F",
        "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR", "OPENBLAS_CORETYPE": "Sandybridge"},
    "Numba for haswell (AVX2), OpenBLAS Haswell, NumPy without AVX-512": {
        "NUMBA_CPU_NAME": "haswell", "OPENBLAS_CORETYPE": "Haswell",
        "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"},
    "Numba generic x86-64 (SSE2), 1 thread": {"NUMBA_CPU_NAME": "generic", "NUMBA_NUM_THREADS": "1"},
}

#: The variants that need no compilation of their own (fast enough for the tests).
COMPILED_ALIKE = [name for name, env in VARIANTS.items() if "NUMBA_CPU_NAME" not in env]


def scene_track(frames: int) -> dict:
    """Paper mode on the silhouette scene: per frame the pose (flattened (3, 4) ``[s R | t]``, mm) and F (mm),
    the shape fitted at t = 0, and the GA's objective (F, mm) of a fixed population around the truth.

    The objective is compared too because the GA ranks its individuals:
    a last-bit difference in F shows in the poses only once it swaps two of
    them, which a short track need not show.
    """
    model = default_model()
    sequence = simulate_sequence(model, n_frames=frames, seed=7)
    tracker = FemurTracker(model, TrackerConfig(mode="paper", seed=3))
    tracker.initialise(sequence.frames[0].views, sequence.landmarks_a, sequence.landmarks_b)
    results = [tracker.track_images(frame.views, frame.images) for frame in sequence.frames]
    frame = sequence.frames[0]
    deltas = np.random.default_rng(5).uniform(-1.0, 1.0, (40, 7)) * np.asarray(PAPER_HALF_RANGE)
    posed, _ = posed_population(sequence.true_vertices, frame.true_pose, deltas)
    observations = [ContourObservation(view, contour) for view, contour in zip(frame.views, frame.contours)]
    return {"poses": [result.pose.as_matrix()[:3].ravel().tolist() for result in results],
            "costs": [result.cost for result in results], "shape": results[0].shape_weights.tolist(),
            "objective": silhouette_cost(posed, tracker.topology, observations).tolist()}


def drr_track(frames: int, work: Path) -> dict:
    """Paper mode on S05's flexion L0--F DRRs (SSM) through the node's path: poses and mean distances (mm)."""
    ssm = benchmark_ssm(["S05"], work)
    recording = record(load_patient("S05", ssm), "flexion", ProtocolConfig(n_frames=11), cache_dir=work / "images")
    sequence = recording.sequence("L0-F")
    run = run_sequence(dataclasses.replace(sequence, frames=sequence.frames[:frames]), ssm,
                       default_config(mode="paper"))
    return {"poses": run["pose"], "mean_distances": run["mean_distance_mm"]}


def run_variants(names, source: str, frames: int, work: Path, *, cache_root: Path, log=print) -> dict:
    """The track of each variant (a subprocess each); name -> {"track", "seconds"}.

    ``cache_root`` holds the Numba caches of the variants that compile for
    another CPU (one folder each; reused by later runs).
    """
    results = {}
    for name in names:
        env = {**os.environ, **VARIANTS[name]}
        if "NUMBA_CPU_NAME" in VARIANTS[name]:
            env["NUMBA_CACHE_DIR"] = str(cache_root / f"numba-{VARIANTS[name]['NUMBA_CPU_NAME']}")
        started = time.perf_counter()
        command = [sys.executable, "-m", "femtrack_ros.benchmarks.reproducibility", "--child", "--source", source,
                   "--frames", str(frames), "--work", str(work)]
        completed = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
        if completed.returncode != 0:
            raise RuntimeError(f"variant {name!r} failed:\n{completed.stderr[-2000:]}")
        results[name] = {"track": json.loads(completed.stdout.strip().splitlines()[-1]),
                         "seconds": time.perf_counter() - started}
        log(f"{name}: {results[name]['seconds']:.0f} s")
    return results


def compare(results: dict) -> list:
    """One line per variant: bitwise identical to the first, or what differs and by how much."""
    names = list(results)
    reference = results[names[0]]["track"]
    lines = []
    for name in names:
        track = results[name]["track"]
        differing = [f"{key} (max |difference| {np.max(np.abs(np.subtract(track[key], reference[key]))):.3g})"
                     for key in reference if np.asarray(track[key]).tobytes() != np.asarray(reference[key]).tobytes()]
        lines.append(f"{name}: " + ("bitwise identical" if not differing else "DIFFERENT: " + ", ".join(differing)))
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.reproducibility",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--source", choices=("drr", "scene"), default="drr")
    parser.add_argument("--frames", type=int, default=4, help="frames of the track (frame 0 included)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), metavar="NAME")
    parser.add_argument("--work", type=Path, default=Path("out") / "benchmark",
                        help="SSM and image cache (drr); the variants' Numba caches go to WORK/reproducibility")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    arguments = parser.parse_args(argv)
    if arguments.child:
        track = (scene_track(arguments.frames) if arguments.source == "scene"
                 else drr_track(arguments.frames, arguments.work))
        print(json.dumps(track))
        return 0
    if arguments.source == "drr" and lower_limb_dir() is None:
        parser.error("the llp26 data (../shared/data/llp26-lower-limb) was not found; try --source scene")
    names = [name for name in VARIANTS if name in arguments.variants]
    cache_root = arguments.work / "reproducibility"
    cache_root.mkdir(parents=True, exist_ok=True)
    results = run_variants(names, arguments.source, arguments.frames, arguments.work, cache_root=cache_root)
    lines = compare(results)
    print(f"paper mode, {arguments.source}, {arguments.frames} frames, {len(names)} emulated machines:")
    print("\n".join(lines))
    return 0 if all(line.endswith("bitwise identical") for line in lines) else 1


if __name__ == "__main__":
    sys.exit(main())
