"""``python -m femtrack_core.datasets.jtml`` (``make jtml``): track the JTML implant, compare, report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from femtrack_core.datasets.shared_data import jtml_dir
from femtrack_core.transform import SimilarityTransform
from femtrack_core.datasets.jtml.comparison import angles_deg, convention_fits, evaluate, jts_turns, position_differences, turn_from_first
from femtrack_core.datasets.jtml.data import consistency, image, jts_to_world, load, n_frames
from femtrack_core.datasets.jtml.implant import IMPLANT_LANDMARK_NAMES, load_implant
from femtrack_core.datasets.jtml.preprocessing import fov_mask
from femtrack_core.datasets.jtml.report import about_centroid, fold_fraction, modes_agreement, outline_error_px, save_png, overlay_panels, report
from femtrack_core.datasets.jtml.settings import DEFAULT_OUTPUT_DIR, MODES, POLARITIES, Settings
from femtrack_core.datasets.jtml.tracking import establish_frame0, landmark_pixels, track_sequence


def main(argv=None) -> int:
    from femtrack_core.pose_export import read_landmarks, write_landmarks, write_pose_csv

    defaults = Settings()
    parser = argparse.ArgumentParser(prog="python -m femtrack_core.datasets.jtml", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None, help="track the first N frames (default: all)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--overlay-frames", type=int, nargs="+", default=[0, 20, 39])
    parser.add_argument("--landmarks", default=None,
                        help="frame-0 landmarks (name, view, u, v); default: landmarks_frame000.yaml in --output")
    parser.add_argument("--write-landmarks", action="store_true",
                        help="(re)write --landmarks from the pose established at frame 0, then use it "
                             "(done anyway if the file is absent)")
    parser.add_argument("-o", "--output", default=str(DEFAULT_OUTPUT_DIR))
    parser.add_argument("--polarity", choices=POLARITIES, default=defaults.polarity,
                        help="implant brightness: 'dark' inverts the images (max - image) before tracking")
    parser.add_argument("--mesh-faces", type=int, default=defaults.mesh_faces,
                        help="triangles of the decimated implant mesh")
    parser.add_argument("--fov-threshold", type=float, default=defaults.fov_threshold,
                        help="grey level above which a pixel is in the exposed field of view")
    parser.add_argument("--fov-margin-px", type=float, default=defaults.fov_margin_px,
                        help="the fitted field-of-view circle is shrunk by this, px")
    parser.add_argument("--level-fraction", type=float, default=defaults.level_fraction,
                        help="implant region threshold: implant grey + this fraction of the step to the surroundings")
    parser.add_argument("--level-margin-px", type=float, default=defaults.level_margin_px,
                        help="implant and surroundings grey levels are taken this far from the predicted outline, px")
    parser.add_argument("--level-ring-px", type=float, default=defaults.level_ring_px,
                        help="width of the surroundings' ring, px")
    parser.add_argument("--search-radius-px", type=float, default=defaults.search_radius_px,
                        help="frame-0 search: disc around the seed position's projection, px")
    parser.add_argument("--outline-width-px", type=float, default=defaults.outline_width_px,
                        help="edges are kept within this distance of the implant region's outline, px")
    parser.add_argument("--min-support", type=float, default=defaults.min_support,
                        help="the tracker's min_support (most of the implant's contour generators are hidden folds)")
    parser.add_argument("--search-rotations", type=int, default=defaults.search_rotations,
                        help="orientations of the frame-0 global search")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the search and of the GA")
    arguments = parser.parse_args(argv)
    root = jtml_dir()
    if root is None:
        print("jtml: ../shared/data/jtml-biplane-tka is absent", file=sys.stderr)
        return 1
    started = time.perf_counter()
    settings = Settings(**{name: getattr(arguments, name) for name in Settings.__dataclass_fields__})
    output = Path(arguments.output)
    output.mkdir(parents=True, exist_ok=True)
    views, poses, vertices, faces = load(root)
    distances, angles = consistency(views, poses)
    print(f"Cam1 vs Cam2 reference poses in the world, {len(distances)} rows: position difference max "
          f"{distances.max():.4f} mm, rotation difference {angles.min():.1f} .. {angles.max():.1f} deg")
    implant = load_implant(vertices, faces, settings.mesh_faces)
    frames = list(range(min(arguments.frames or n_frames(root), n_frames(root))))
    jtml_poses = {camera: [jts_to_world(poses[camera - 1, frame], views[camera - 1]) for frame in frames]
                  for camera in (1, 2)}

    print("frame 0: global search of the orientation, then the default-mode tracker ...")
    search, established = establish_frame0(implant, views, root, jtml_poses[1][0].translation, settings)
    print(f"  search IoU {search.iou:.3f} ({search.elapsed:.0f} s); established pose "
          f"{np.degrees((search.pose.rotation.inv() * established.rotation).magnitude()):.2f} deg from it")
    landmarks_path = Path(arguments.landmarks) if arguments.landmarks else output / "landmarks_frame000.yaml"
    if arguments.write_landmarks or not landmarks_path.exists():
        write_landmarks(landmarks_path, IMPLANT_LANDMARK_NAMES, *landmark_pixels(implant, established, views))
        print(f"  wrote {landmarks_path}")
    landmarks = read_landmarks(landmarks_path, IMPLANT_LANDMARK_NAMES)

    tracks = {}
    for mode in arguments.modes:
        print(f"tracking {len(frames)} frames, {mode} mode ...")
        tracks[mode] = track_sequence(implant, views, root, frames, mode, landmarks, settings, progress=print)
    reference = tracks["default"] if "default" in tracks else next(iter(tracks.values()))
    pose_sets = {f"ours, {mode} mode": track.stl_poses for mode, track in tracks.items()}
    pose_sets["JTML Cam1 file (JTML's reading)"] = jtml_poses[1]
    pose_sets["JTML Cam2 file (JTML's reading)"] = jtml_poses[2]
    pose_sets[f"JTML position, our {reference.mode}-mode rotation"] = [
        SimilarityTransform(ours.rotation, theirs.translation, 1.0)
        for ours, theirs in zip(reference.stl_poses, jtml_poses[1])]
    print("residuals against the image contours ...")
    residuals = evaluate(implant, views, root, frames, pose_sets, f"ours, {reference.mode} mode", settings)

    sensitivity_angles = (1.0, 2.0, 5.0)
    rotated = {f"{angle:g} deg about {axis}": [reference.stl_poses[0] * about_centroid(implant, axis, angle)]
               for angle in sensitivity_angles for axis in "xyz"}
    sensitivity = evaluate(implant, views, root, frames[:1], {"ours": reference.stl_poses[:1], **rotated}, "ours",
                           settings)
    our_rotations = np.array([pose.rotation.as_matrix() for pose in reference.stl_poses])
    our_positions = np.array([pose.translation for pose in reference.stl_poses])
    turn_indices = sorted({min(f, len(frames) - 1) for f in (10, 20, 30)} | {len(frames) - 1})
    turns = {"ours": turn_from_first(our_rotations)[turn_indices]}
    for camera in (1, 2):
        readings = jts_turns(poses[camera - 1, frames])[:, turn_indices]
        turns[f"cam{camera}"] = (readings.min(axis=0), readings.max(axis=0))
    row_offsets = []
    for offset in (-2, -1, 0, 1, 2):
        pairs = [(index, index + offset) for index in range(len(frames)) if 0 <= index + offset < poses.shape[1]]
        row_offsets.append((offset, float(np.mean([np.linalg.norm(
            our_positions[i] - jts_to_world(poses[0, j], views[0]).translation) for i, j in pairs]))))
    positions = {mode: position_differences(track.stl_poses, jtml_poses[1], views) for mode, track in tracks.items()}
    pictures = [image(root, camera, 0) for camera in (1, 2)]
    results = {
        "settings": settings, "frames": frames, "tracks": tracks, "reference_mode": reference.mode,
        "n_rows": poses.shape[1],
        "stl_faces": len(faces), "model_faces": implant.model.faces, "model_vertices": len(implant.model.mean),
        "outline_error_px": outline_error_px(vertices, faces, implant, established, views),
        "fov": [fov_mask(p, threshold=settings.fov_threshold, margin_px=settings.fov_margin_px)[1] for p in pictures],
        "fold_fraction": fold_fraction(implant, established, views),
        "search": search,
        "search_to_established_deg": float(np.degrees((search.pose.rotation.inv() * established.rotation).magnitude())),
        "search_to_established_mm": float(np.linalg.norm(search.pose.translation - established.translation)),
        "landmark_init_deg": float(np.degrees((reference.initial_pose.rotation.inv()
                                               * established.rotation).magnitude())),
        "landmark_init_mm": float(np.linalg.norm(reference.initial_pose.translation - established.translation)),
        "file_distance_max": float(distances.max()), "file_angles": (float(angles.min()), float(angles.max())),
        "row_offsets": row_offsets,
        "turn_frames": [frames[i] for i in turn_indices], "turns": turns,
        "fits": [convention_fits(our_rotations, poses[camera, frames], views[camera]) for camera in (0, 1)],
        "positions": positions,
        "position_3d": {mode: (float(np.linalg.norm(d["world"], axis=1).mean()),
                               float(np.linalg.norm(d["world"], axis=1).max())) for mode, d in positions.items()},
        "jtml_angles": {camera: (float(a.min()), float(a.max())) for camera in (1, 2) for a in [angles_deg(
            our_rotations, np.array([p.rotation.as_matrix() for p in jtml_poses[camera]]))]},
        "residuals": residuals,
        "modes_agree": modes_agreement(tracks),
        "sensitivity": (float(sensitivity["ours"].mean_mm[0]), [
            (angle, float(np.mean([sensitivity[f"{angle:g} deg about {axis}"].mean_mm[0] for axis in "xyz"])))
            for angle in sensitivity_angles]),
    }
    colours = {"default": (255, 0, 0), "paper": (0, 128, 255)}
    overlay_frames = {frame for frame in arguments.overlay_frames if frame in frames}
    if "paper" in tracks:
        overlay_frames.add(frames[int(np.argmax(residuals["ours, paper mode"].mean_mm))])
    results["overlay_frames"] = sorted(overlay_frames)
    for frame in results["overlay_frames"]:
        index = frames.index(frame)
        rgb = overlay_panels(root, frame, views, implant.stl_vertices, implant.model.faces,
                             [(track.stl_poses[index], colours[mode]) for mode, track in tracks.items()],
                             reference.stl_poses[index])
        print(f"  wrote {save_png(output / f'overlay_frame{frame:03d}.png', rgb)}")
    rgb = overlay_panels(root, 0, views, implant.stl_vertices, implant.model.faces,
                         [(jtml_poses[1][0], (255, 0, 0)), (jtml_poses[2][0], (0, 128, 255)),
                          (reference.stl_poses[0], (0, 200, 0))], reference.stl_poses[0])
    print(f"  wrote {save_png(output / 'jtml_reference_frame000.png', rgb)}")
    for mode, track in tracks.items():
        print(f"  wrote {write_pose_csv(output / f'poses_{mode}.csv', np.array(frames, dtype=float), track.stl_poses)}")
    results["elapsed"] = time.perf_counter() - started
    (output / "README.md").write_text(report(results))
    print(f"  wrote {output / 'README.md'} ({results['elapsed']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
