"""The DRR benchmark (issues 3, 12, 13): protocol sequences through the product path, errors and report.

``python -m femtrack_ros.benchmarks.validation [--patients S05 S13 S21] [--frames 11]
[--squat-frames 20] [--modes paper default] [--variants squat static flexion]
[--conditions nominal bone_dark ...] [--condition-modes default paper] [--no-clicks] [--image-size 1024] [--resume]
[--report-only] [--output DIR] [--work DIR]`` (``make benchmark`` runs it all and writes the report to
``docs/benchmark``).

Runs patients (subjects held out of the SSM) x {CT shape, SSM shape} x
{L0--L10, L0--F} x variants (:mod:`femtrack_core.validation.protocol`: the
squat, a femur moving relative to the rig, is the headline; the static one
is the published protocol, whose femur does not move) x modes; on the squat
variant (``--condition-variant``) also every condition of
:mod:`femtrack_core.validation.conditions` (images, the other knee,
calibration and click errors, shapes that are not the phantom's mesh, the negative set), in the node's default mode
(or ``--condition-modes``). Each sequence is fed through the node's
processing path with the node's default parameters plus the condition's
(:func:`femtrack_ros.benchmarks.driver.run_sequence`), and the report
(:mod:`femtrack_core.validation.report`) goes to ``--output``.
``--no-clicks`` runs the same sequences without their frame-0 clicks (the
node's default ``initialisation: auto`` then finds the femur in the images;
the conditions about the clicks are left out): the report sets each such run
beside the same sequence's run with clicks (issue 16).

Provenance: every run records the code revision and a hash of the node's
configuration (:mod:`femtrack_ros.benchmarks.provenance`) and is saved as it
ends under ``--work/runs/<revision>/`` with a name carrying the configuration
hash and the image settings' digest; ``--resume`` skips what finished there and
``--report-only`` rebuilds the report. The report is of every run of the
current revision in ``--work`` (several commands may add to it; it lists
them); runs of another revision are never read, so a report is of one
revision, which it prints. The rendered
projections are cached under ``--work/images`` (keyed by the image settings and
the renderer's source). Everything is seeded: the same command gives the same
numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.ssm import load_model
from femtrack_core.tracker import MODES
from femtrack_core.validation.conditions import BY_NAME as CONDITIONS, apply_condition, needs_mirror
from femtrack_core.validation.protocol import (DEFAULT_PATIENTS, SETUPS, VARIANTS, ProtocolConfig, benchmark_ssm,
                                               load_patient, record)
from femtrack_core.validation.report import SHAPES, write_report
from femtrack_core.validation.shapes import ct_shape_from_voxels, deformed_patient, mesh_model_anatomical_frame
from femtrack_ros.benchmarks.driver import run_sequence
from femtrack_ros.benchmarks.provenance import config_digest, revision
from femtrack_ros.parameters import default_config

#: The variant the conditions are measured on (the headline).
CONDITION_VARIANT = "squat"

#: Default folders, under the current directory.
DEFAULT_OUTPUT = Path("out") / "benchmark" / "report"
DEFAULT_WORK = Path("out") / "benchmark"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.validation", description=__doc__.split("\n")[0])
    parser.add_argument("--patients", nargs="+", default=list(DEFAULT_PATIENTS), metavar="SUBJECT")
    parser.add_argument("--frames", type=int, default=11, help="time steps of the static and flexion variants "
                        "(paper: 11)")
    parser.add_argument("--squat-frames", type=int, default=20, help="time steps of the squat variant")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES,
                        help="modes of the nominal sequences")
    parser.add_argument("--condition-modes", nargs="+", default=["default"], choices=MODES,
                        help="modes of the conditions' sequences (default: the default mode)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS),
                        help="conditions measured on --condition-variant (default: all)")
    parser.add_argument("--condition-variant", default=CONDITION_VARIANT, choices=VARIANTS,
                        help=f"the variant the conditions are measured on (default {CONDITION_VARIANT})")
    parser.add_argument("--no-clicks", action="store_true",
                        help="do not send the frame-0 clicks: the node's default initialisation (auto) finds the "
                        "femur itself (conditions about the clicks are skipped)")
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    parser.add_argument("--image-size", type=int, default=1024, help="detector side, px")
    parser.add_argument("--voxel-mm", type=float, nargs=3, default=(0.35, 0.35, 0.5))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="report folder")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="SSM, image cache and finished runs")
    parser.add_argument("--resume", action="store_true", help="skip sequences already finished in --work")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the report from finished runs")
    arguments = parser.parse_args(argv)
    if lower_limb_dir() is None:
        parser.error("the llp26 data (../shared/data/llp26-lower-limb) was not found")
    from tqdm import tqdm

    code = revision()
    base = ProtocolConfig(n_frames=arguments.frames, image_size=arguments.image_size,
                          voxel_mm=tuple(arguments.voxel_mm), seed=arguments.seed)
    configs = {variant: dataclasses.replace(base, n_frames=arguments.squat_frames) if variant == "squat" else base
               for variant in arguments.variants}
    settings = {"revision": code, "patients": sorted(arguments.patients), "frames": arguments.frames,
                "squat_frames": arguments.squat_frames, "image_size": arguments.image_size,
                "voxel_mm": list(arguments.voxel_mm), "seed": arguments.seed, "python": platform.python_version()}
    runs_dir = arguments.work / "runs" / code
    runs_dir.mkdir(parents=True, exist_ok=True)
    ssm = benchmark_ssm(arguments.patients, arguments.work)
    jobs = []
    for patient in arguments.patients:
        for variant in arguments.variants:
            conditions = arguments.conditions if variant == arguments.condition_variant else ["nominal"]
            if arguments.no_clicks:
                conditions = [name for name in conditions if not CONDITIONS[name].only_clicks]
            for condition in conditions:
                modes = arguments.modes if condition == "nominal" else arguments.condition_modes
                jobs += [(patient, variant, condition, setup, shape, mode) for setup in arguments.setups
                         for shape in arguments.shapes if shape in CONDITIONS[condition].shapes for mode in modes]

    def node_config(job):
        condition, mode = CONDITIONS[job[2]], job[5]
        return default_config(mode=mode, seed=arguments.seed, **condition.parameters)

    def run_path(job):
        clicks = "_noclicks" if arguments.no_clicks else ""
        return runs_dir / ("_".join(job) + f"{clicks}_{config_digest(node_config(job))}_{configs[job[1]].digest()}.json")

    command = "python -m femtrack_ros.benchmarks.validation " + " ".join(argv if argv is not None else sys.argv[1:])
    if not arguments.report_only:
        todo = [job for job in jobs if not (arguments.resume and run_path(job).is_file())]
        bar = tqdm(total=sum(configs[job[1]].n_frames for job in todo), unit="frame", desc="benchmark")
        recordings, voxel_models = {}, {}
        for job in todo:
            patient_id, variant, condition_name, setup, shape, mode = job
            condition = CONDITIONS[condition_name]
            deformation = condition.deformation_rms_mm
            key = (patient_id, variant, deformation, needs_mirror(condition))
            if key not in recordings:
                if (patient_id, variant) not in {k[:2] for k in recordings}:
                    recordings.clear()  # one patient variant's images in memory at a time
                bar.set_postfix_str(f"{patient_id} {variant}: images")
                left = recordings.get(key[:3] + (False,))
                if left is None:
                    patient, images = load_patient(patient_id, ssm), arguments.work / "images"
                    if deformation:
                        # A femur of its own: its images are cached apart (the renderer's key is the subject's).
                        patient = deformed_patient(patient, deformation, seed=arguments.seed)
                        images = images / f"deformed_{deformation:g}mm_seed{arguments.seed}"
                    left = recordings[key[:3] + (False,)] = record(patient, variant, configs[variant],
                                                                     cache_dir=images)
                recordings[key] = left.mirrored() if key[3] else left
            bar.set_postfix_str(" ".join(job))
            started = time.perf_counter()
            recording = recordings[key]
            sequence = apply_condition(recording.sequence(setup), condition, recording.patient.ct_model.landmark_names,
                                       click_noise_px=configs[variant].click_noise_px, seed=arguments.seed)
            # The left knee's model in every case: a right knee is the tracker's to detect (side auto) or not.
            left_patient = recordings[key[:3] + (False,)].patient
            anatomical_frame = None
            if shape == "SSM":
                model = ssm
            elif condition.ct_shape == "voxels":
                # The files a lab would give the node (-p model_path / model_landmarks), loaded as it loads them;
                # segmented once per patient (both set-ups track the same shape).
                if patient_id not in voxel_models:
                    voxel_models[patient_id] = load_model(*ct_shape_from_voxels(
                        left_patient, arguments.voxel_mm, arguments.work / "ct_from_voxels"))
                model = voxel_models[patient_id]
                anatomical_frame = mesh_model_anatomical_frame(model, left_patient)
            else:
                model = left_patient.ct_model
            config = node_config(job)
            run = run_sequence(sequence, model, config, clicks=not arguments.no_clicks,
                               anatomical_frame=anatomical_frame, progress=lambda: bar.update(1))
            run.update(patient=patient_id, variant=variant, condition=condition_name,
                       clicks=not arguments.no_clicks,
                       negative=condition.negative, setup=setup, shape=shape, mode=mode, revision=code,
                       config_digest=config_digest(config), protocol_digest=configs[variant].digest(),
                       parameters=condition.parameters, command=command, image_size=arguments.image_size,
                       n_frames=configs[variant].n_frames)
            run["wall_s"] = time.perf_counter() - started
            run_path(job).write_text(json.dumps(run) + "\n")
        bar.close()
    # The report is of every run of this revision in --work (several commands may have added to it).
    runs = [json.loads(path.read_text()) for path in sorted(runs_dir.glob("*.json"))]
    if not runs:
        parser.error(f"no finished runs of revision {code} to report")
    readme = write_report(runs, arguments.output, command, settings,
                          descriptions={name: condition.description for name, condition in CONDITIONS.items()})
    print(f"wrote {readme} ({len(runs)} sequences of revision {code}; {len(jobs)} asked by this command)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
