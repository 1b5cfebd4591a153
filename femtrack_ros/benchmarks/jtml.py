"""``python -m femtrack_ros.benchmarks.jtml`` (``make jtml``): the JTML implant through ``femtrack import`` + ``femtrack track``.

The real biplane example (``../shared/data/jtml-biplane-tka``) run as a user
runs it: the frames, calibrations (Camcal), the frame-0 clicks and the
implant's mesh with its landmarks imported into a bag by ``femtrack import``,
then tracked offline by ``femtrack track`` with the node's parameters
(``model_path`` the STL, ``model_landmarks``, ``silhouette:=outer``; nothing
else), once per mode. The command lines are the CLI's own entry points,
called in this process. The poses on ``/femtrack/state`` are then compared with
JTML's (:mod:`femtrack_core.datasets.jtml.comparison`) and the report written
(:mod:`femtrack_core.datasets.jtml.report`) to ``--output``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from femtrack_core.datasets.jtml import comparison, data, report
from femtrack_core.datasets.shared_data import jtml_dir
from femtrack_core.pose_export import write_pose_csv
from femtrack_core.ssm import ShapeModel, read_model_landmarks
from femtrack_core.transform import SimilarityTransform
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.benchmarks.driver import STATUS_NAMES
from femtrack_ros.conversions import MM_PER_M, msg_to_pose
from femtrack_ros.tools import import_command, track_command

MODES = ("default", "paper")
#: Default folders, under the current directory: the bags, and the report.
DEFAULT_WORK = Path("out") / "jtml"
DEFAULT_OUTPUT = DEFAULT_WORK / "report"
#: Provenance of the committed frame-0 clicks, stated in the report.
def clicks_provenance(path) -> str:
    """Where the frame-0 clicks come from: the clicks file's leading comment lines, joined."""
    lines = []
    for line in Path(path).read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(lines) or f"{path} says nothing about where its clicks come from."


def run_tracks(root, frames: int, modes, clicks, model_landmarks, work: Path) -> tuple[list, dict]:
    """Import the first ``frames`` frames and track them in each mode; ``(command lines, mode -> output bag)``."""
    work.mkdir(parents=True, exist_ok=True)
    sources = []
    for camera in (1, 2):
        folder = Path(root) / f"Cam{camera}" / "frames"
        if frames < data.n_frames(root):
            # The first `frames` frames: a folder of links, so that import takes exactly those.
            folder, original = work / f"cam{camera}_first_{frames}", folder
            folder.mkdir(exist_ok=True)
            for index in range(frames):
                link = folder / f"{index:03d}.png"
                if not link.exists():
                    link.symlink_to((original / f"{index:03d}.png").resolve())
        sources.append(folder)
    stl = Path(root) / "STLs" / "femur0.stl"
    bag = work / f"input_{frames}"
    model = [f"model_path:={stl}", f"model_landmarks:={model_landmarks}", "silhouette:=outer"]
    import_arguments = [str(sources[0]), str(sources[1]),
                        "--calibration-a", str(Path(root) / "Camcal" / "Camcal1.txt"),
                        "--calibration-b", str(Path(root) / "Camcal" / "Camcal2.txt"), "--format", "camcal",
                        "--model", str(stl), "--model-landmarks", str(model_landmarks), "--landmarks", str(clicks),
                        "-o", str(bag)]
    commands = ["femtrack import " + " ".join(import_arguments)]
    if bag.exists():
        shutil.rmtree(bag)  # imported again: the clicks or the model may have changed since
    if import_command.main(import_arguments) != 0:
        raise RuntimeError("femtrack import failed (see above)")
    outputs = {}
    for mode in modes:
        output = work / f"tracked_{mode}_{frames}"
        arguments = [str(bag), "-o", str(output)] + [item for value in model + [f"mode:={mode}"]
                                                     for item in ("-p", value)]
        commands.append("femtrack track " + " ".join(arguments))
        if output.exists():
            shutil.rmtree(output)
        if track_command.main(arguments) not in (0, 1):  # 1: no frame got a pose (reported, not an error here)
            raise RuntimeError(f"femtrack track ({mode} mode) failed (see above)")
        outputs[mode] = output
    return commands, outputs


def read_states(bag) -> dict:
    """The states of a tracked bag: per frame status name, message, STL-frame pose (mm), cost (mm), latency (s)."""
    reader = BagReader(bag)
    track = {"statuses": [], "messages": [], "poses": [], "cost_mm": [], "seconds": [], "scales": []}
    for message in reader.messages([topics.resolve(topics.STATE)]):
        state = reader.deserialize(message)
        track["statuses"].append(STATUS_NAMES.get(state.status, str(state.status)))
        track["messages"].append(state.message)
        track["poses"].append(msg_to_pose(state.pose, state.scale if state.scale > 0 else 1.0))
        track["cost_mm"].append(state.cost * MM_PER_M if state.cost >= 0 else -1.0)
        track["seconds"].append(float(state.latency))
        track["scales"].append(float(state.scale))
    return track


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.jtml", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None, help="track the first N frames (default: all)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--landmarks", required=True, help="frame-0 clicks (name, view, u, v)")
    parser.add_argument("--model-landmarks", required=True, help="the STL's landmarks (YAML name: [x, y, z] mm)")
    parser.add_argument("-o", "--output", type=Path, default=DEFAULT_OUTPUT, help="report folder")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="folder of the input and tracked bags")
    parser.add_argument("--overlay-frames", type=int, nargs="+", default=[0, 20, 39])
    arguments = parser.parse_args(argv)
    root = jtml_dir()
    if root is None:
        print("jtml: ../shared/data/jtml-biplane-tka is absent", file=sys.stderr)
        return 1
    started = time.perf_counter()
    n_frames = min(arguments.frames or data.n_frames(root), data.n_frames(root))
    frames = list(range(n_frames))
    try:
        commands, bags = run_tracks(root, n_frames, arguments.modes, arguments.landmarks, arguments.model_landmarks,
                                    arguments.work)
    except RuntimeError as error:
        print(f"jtml: {error}", file=sys.stderr)
        return 1
    tracks = {mode: read_states(bag) for mode, bag in bags.items()}
    for mode, track in tracks.items():
        if len(track["poses"]) != n_frames:
            print(f"jtml: {mode} mode: {len(track['poses'])} states for {n_frames} frames", file=sys.stderr)
            return 1
    views, jts, _, _ = data.load(root)
    model = ShapeModel.from_mesh(root / "STLs" / "femur0.stl", read_model_landmarks(arguments.model_landmarks))
    jtml_poses = {camera: [data.jts_to_world(jts[camera - 1, frame], views[camera - 1]) for frame in frames]
                  for camera in (1, 2)}
    reference = "default" if "default" in tracks else next(iter(tracks))
    ours = tracks[reference]["poses"]
    pose_sets = {f"ours, {mode} mode": track["poses"] for mode, track in tracks.items()}
    pose_sets["JTML Cam1 file (JTML's reading)"] = jtml_poses[1]
    pose_sets["JTML Cam2 file (JTML's reading)"] = jtml_poses[2]
    pose_sets[f"JTML position, our {reference}-mode rotation"] = [
        SimilarityTransform(a.rotation, b.translation, 1.0) for a, b in zip(ours, jtml_poses[1])]
    print("fit of each pose set to the images ...", flush=True)
    pictures = [tuple(data.image(root, camera, frame) for camera in (1, 2)) for frame in frames]
    fits = comparison.outline_fits(views, pictures, pose_sets, model)
    distances, angles = data.consistency(views, jts)
    our_rotations = np.array([pose.rotation.as_matrix() for pose in ours])
    our_positions = np.array([pose.translation for pose in ours])
    turn_indices = sorted({min(f, n_frames - 1) for f in (10, 20, 30)} | {n_frames - 1})
    turns = {"ours": comparison.turn_from_first(our_rotations)[turn_indices]}
    for camera in (1, 2):
        readings = comparison.jts_turns(jts[camera - 1, frames])[:, turn_indices]
        turns[f"cam{camera}"] = (readings.min(axis=0), readings.max(axis=0))
    row_offsets = []
    for offset in (-2, -1, 0, 1, 2):
        pairs = [(i, i + offset) for i in range(n_frames) if 0 <= i + offset < jts.shape[1]]
        row_offsets.append((offset, float(np.mean([np.linalg.norm(
            our_positions[i] - data.jts_to_world(jts[0, j], views[0]).translation) for i, j in pairs]))))
    positions = {mode: comparison.position_differences(track["poses"], jtml_poses[1], views)
                 for mode, track in tracks.items()}
    initial = {mode: track["messages"][0] for mode, track in tracks.items()}
    results = {
        "commands": commands, "frames": frames, "n_rows": jts.shape[1], "tracks": tracks,
        "initial_message": initial, "clicks_file": str(arguments.landmarks),
        "clicks_provenance": clicks_provenance(arguments.landmarks), "fits": fits,
        "positions": positions,
        "position_3d": {mode: (float(np.linalg.norm(d["world"], axis=1).mean()),
                               float(np.linalg.norm(d["world"], axis=1).max())) for mode, d in positions.items()},
        "file_distance_max": float(distances.max()), "file_angles": (float(angles.min()), float(angles.max())),
        "row_offsets": row_offsets, "turn_frames": [frames[i] for i in turn_indices], "turns": turns,
        "convention_fits": [comparison.convention_fits(our_rotations, jts[camera, frames], views[camera])
                            for camera in (0, 1)],
        "jtml_angles": {camera: (float(a.min()), float(a.max())) for camera in (1, 2) for a in [comparison.angles_deg(
            our_rotations, np.array([p.rotation.as_matrix() for p in jtml_poses[camera]]))]},
        "reference_mode": reference,
    }
    output = arguments.output
    output.mkdir(parents=True, exist_ok=True)
    stl_vertices = model.source_frame.apply(model.mean)
    colours = {"default": (255, 0, 0), "paper": (0, 128, 255)}
    results["overlay_frames"] = sorted({f for f in arguments.overlay_frames if f in frames})
    for frame in results["overlay_frames"]:
        rgb = report.overlay_panels(pictures[frame], views, stl_vertices, model.faces,
                                    [(track["poses"][frame], colours[mode]) for mode, track in tracks.items()],
                                    ours[frame])
        print(f"  wrote {report.save_png(output / f'overlay_frame{frame:03d}.png', rgb)}")
    rgb = report.overlay_panels(pictures[0], views, stl_vertices, model.faces,
                                [(jtml_poses[1][0], (255, 0, 0)), (jtml_poses[2][0], (0, 128, 255)),
                                 (ours[0], (0, 200, 0))], ours[0])
    print(f"  wrote {report.save_png(output / 'jtml_reference_frame000.png', rgb)}")
    for mode, track in tracks.items():
        print(f"  wrote {write_pose_csv(output / f'poses_{mode}.csv', np.array(frames, dtype=float), track['poses'])}")
    results["elapsed"] = time.perf_counter() - started
    (output / "README.md").write_text(report.report(results))
    print(f"  wrote {output / 'README.md'} ({results['elapsed']:.0f} s)")
    for mode, track in tracks.items():
        statuses = np.array(track["statuses"])
        cost = np.array(track["cost_mm"])
        print(f"{mode}: {np.sum(statuses == 'OK')} OK, {np.sum(statuses == 'INITIALISING')} INITIALISING, "
              f"{np.sum(statuses == 'LOST')} LOST of {n_frames}; mean point-to-ray "
              f"{cost[cost >= 0].mean() if np.any(cost >= 0) else float('nan'):.3f} mm; position vs JTML "
              f"{results['position_3d'][mode][0]:.2f} mm mean")
    return 0


if __name__ == "__main__":
    sys.exit(main())
