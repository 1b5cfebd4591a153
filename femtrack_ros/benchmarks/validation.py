"""The paper's DRR benchmark (issue 3): protocol sequences through the product path, errors and report.

``python -m femtrack_ros.benchmarks.validation [--patients S05 S13 S21] [--frames 11]
[--modes paper default] [--variants static flexion] [--resume] [--output DIR] [--work DIR]``
(``make benchmark`` runs it all and writes the report to ``docs/benchmark``).

Runs 3 patients (subjects held out of the SSM) x {CT shape, SSM shape} x
{L0--L10, L0--F} x {paper, default mode} x {static (as published), flexion
variant}: sequences of :mod:`femtrack_core.validation.protocol`, each fed
through the node's processing path with the node's default parameters
(:func:`femtrack_ros.benchmarks.driver.run_sequence`), and writes the report
(:mod:`femtrack_core.validation.report`) to ``--output``. The benchmark SSM is
built without the patients into ``--work``; each tracked sequence is saved
there as it ends (``runs/``) so that ``--resume`` continues an interrupted
run and ``--report-only`` rebuilds the report from what finished.
Everything is seeded: the same command gives the same numbers.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.tracker import MODES
from femtrack_core.validation.protocol import (DEFAULT_PATIENTS, SETUPS, VARIANTS, ProtocolConfig, benchmark_ssm,
                                               load_patient, record)
from femtrack_core.validation.report import SHAPES, write_report
from femtrack_ros.benchmarks.driver import run_sequence
from femtrack_ros.parameters import default_config

#: Default folders, under the current directory.
DEFAULT_OUTPUT = Path("out") / "benchmark" / "report"
DEFAULT_WORK = Path("out") / "benchmark"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.validation", description=__doc__.split("\n")[0])
    parser.add_argument("--patients", nargs="+", default=list(DEFAULT_PATIENTS), metavar="SUBJECT")
    parser.add_argument("--frames", type=int, default=11, help="time steps per sequence (paper: 11)")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    parser.add_argument("--image-size", type=int, default=1024, help="detector side, px")
    parser.add_argument("--voxel-mm", type=float, nargs=3, default=(0.35, 0.35, 0.5))
    parser.add_argument("--photons", type=float, default=None, help="Poisson noise: photons per pixel (default none)")
    parser.add_argument("--blur-px", type=float, default=0.0, help="detector blur sigma, px")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="report folder")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="SSM, image cache and finished runs")
    parser.add_argument("--resume", action="store_true", help="skip sequences already finished in --work")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the report from finished runs")
    arguments = parser.parse_args(argv)
    if lower_limb_dir() is None:
        parser.error("the llp26 data (../shared/data/llp26-lower-limb) was not found")
    from tqdm import tqdm

    config = ProtocolConfig(n_frames=arguments.frames, image_size=arguments.image_size,
                            field_mm=ProtocolConfig().field_mm, voxel_mm=tuple(arguments.voxel_mm),
                            photons_per_pixel=arguments.photons, blur_sigma_px=arguments.blur_px,
                            seed=arguments.seed)
    settings = {"patients": sorted(arguments.patients), "frames": arguments.frames,
                "image_size": arguments.image_size, "voxel_mm": list(arguments.voxel_mm),
                "photons_per_pixel": arguments.photons, "blur_sigma_px": arguments.blur_px,
                "seed": arguments.seed, "python": platform.python_version()}
    runs_dir = arguments.work / "runs" / config.digest()
    runs_dir.mkdir(parents=True, exist_ok=True)
    ssm = benchmark_ssm(arguments.patients, arguments.work)
    jobs = [(patient, variant, setup, shape, mode) for patient in arguments.patients for variant in arguments.variants
            for setup in arguments.setups for shape in arguments.shapes for mode in arguments.modes]
    command = "python -m femtrack_ros.benchmarks.validation " + " ".join(argv if argv is not None else sys.argv[1:])
    if not arguments.report_only:
        todo = [job for job in jobs if not (arguments.resume and (runs_dir / ("_".join(job) + ".json")).is_file())]
        bar = tqdm(total=len(todo) * arguments.frames, unit="frame", desc="benchmark")
        recordings = {}
        for job in todo:
            patient_id, variant, setup, shape, mode = job
            if (patient_id, variant) not in recordings:
                recordings.clear()  # one patient variant's images in memory at a time
                bar.set_postfix_str(f"{patient_id} {variant}: images")
                recordings[(patient_id, variant)] = record(load_patient(patient_id, ssm), variant, config,
                                                           cache_dir=arguments.work / "images")
            bar.set_postfix_str(" ".join(job))
            started = time.perf_counter()
            sequence = recordings[(patient_id, variant)].sequence(setup)
            model = sequence.patient.ct_model if shape == "CT" else ssm
            run = run_sequence(sequence, model, default_config(mode=mode, seed=arguments.seed),
                               progress=lambda: bar.update(1))
            run.update(patient=patient_id, variant=variant, setup=setup, shape=shape, mode=mode)
            run["wall_s"] = time.perf_counter() - started
            (runs_dir / ("_".join(job) + ".json")).write_text(json.dumps(run) + "\n")
        bar.close()
    runs = [json.loads(path.read_text()) for job in jobs if (path := runs_dir / ("_".join(job) + ".json")).is_file()]
    if not runs:
        parser.error("no finished runs to report")
    readme = write_report(runs, arguments.output, command, settings)
    print(f"wrote {readme} ({len(runs)} of {len(jobs)} sequences)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
