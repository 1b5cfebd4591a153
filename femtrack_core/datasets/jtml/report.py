"""The JTML example's report (``docs/jtml/README.md``) and its overlay pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core.transform import SimilarityTransform
from femtrack_core.datasets.jtml.data import JT_EULER_SEQUENCE, image
from femtrack_core.datasets.jtml.implant import IMPLANT_LANDMARK_NAMES, Implant
from femtrack_core.datasets.jtml.settings import MODES


def overlay(picture, outlines) -> np.ndarray:
    """An RGB (H, W, 3) uint8 copy of a grey image with outlines (list of ((K, 2) px, (r, g, b))) drawn."""
    rgb = np.repeat(np.asarray(picture, dtype=np.uint8)[..., None], 3, axis=2)
    for pixels, colour in outlines:
        points = np.round(pixels).astype(int)
        inside = (points[:, 0] >= 0) & (points[:, 0] < rgb.shape[1]) \
            & (points[:, 1] >= 0) & (points[:, 1] < rgb.shape[0])
        rgb[points[inside, 1], points[inside, 0]] = colour
    return rgb


def overlay_panels(root, frame: int, views, stl_vertices, faces, poses_and_colours, centre_pose,
                   *, size_px: int = 400) -> np.ndarray:
    """Both views of a frame side by side, each cropped to ``size_px`` around the implant, outlines drawn.

    Parameters
    ----------
    root : path
    frame : int
    views : (XRayView, XRayView)
    stl_vertices : (V, 3) float, mm
    faces : (F, 3) int
    poses_and_colours : list of (SimilarityTransform, (r, g, b))
        STL-frame poses whose projected outlines are drawn.
    centre_pose : SimilarityTransform
        The crops are centred on the projection of its origin.
    size_px : int

    Returns
    -------
    rgb : (size_px, 2 size_px, 3) uint8
    """
    from femtrack_core.contours import mask_outline, render_mask

    panels = []
    for camera, view in enumerate(views, start=1):
        outlines = [(mask_outline(render_mask(pose.apply(stl_vertices), faces, view, supersample=2)), colour)
                    for pose, colour in poses_and_colours]
        rgb = overlay(image(root, camera, frame), outlines)
        u, v = np.round(view.project(centre_pose.translation[None])[0]).astype(int)
        top = int(np.clip(v - size_px // 2, 0, rgb.shape[0] - size_px))
        left = int(np.clip(u - size_px // 2, 0, rgb.shape[1] - size_px))
        panels.append(rgb[top:top + size_px, left:left + size_px])
    return np.concatenate(panels, axis=1)


def _stats(values) -> str:
    """``mean | SD | RMS`` cells of a markdown row."""
    values = np.asarray(values, dtype=float)
    return f"{values.mean():+.2f} | {values.std():.2f} | {np.sqrt(np.mean(values ** 2)):.2f}"


def report(results: dict) -> str:
    """The markdown of ``docs/jtml/README.md`` from the numbers of a run (see :func:`main`)."""
    s = results["settings"]
    frames = results["frames"]
    last = frames[-1]
    lines = [
        "# The JTML biplane example: the femoral implant tracked, JTML's poses checked",
        "",
        f"Written by `make jtml` (`python -m femtrack_core.datasets.jtml`): every number below comes from that run "
        f"({len(frames)} frames, modes {', '.join(results['tracks'])}, {results['elapsed']:.0f} s on this machine).",
        "",
        "Data: `../shared/data/jtml-biplane-tka` (BSD-3; JTML's `example_studies/Subject0`): biplane frames "
        "(1024 x 1024, `Cam1/`, `Cam2/`) of a knee with a total knee replacement, the calibrations "
        "`Camcal/Camcal{1,2}.txt`, the femoral component `STLs/femur0.stl` and the poses JTML found "
        f"(`Cam{{1,2}}/fem_poses.jts`, {results['n_rows']} rows; row i is frame i, see below).",
        "",
        "## Method (the command's stated parameters)",
        "",
        f"* **Model**: `femur0.stl` ({results['stl_faces']} triangles, not watertight) reduced by quadric edge "
        f"collapse to {len(results['model_faces'])} triangles / {results['model_vertices']} vertices "
        f"(`--mesh-faces {s.mesh_faces}`; its outline differs from the full mesh's by "
        f"{results['outline_error_px']:.2f} px on average at frame 0), a zero-mode `ShapeModel` "
        "(known shape: default mode keeps scale 1, paper mode searches it as published).",
        f"* **Polarity** (`--polarity {s.polarity}`): the metal is dark; "
        + ("the images are inverted (`max - image`) before tracking, so that the default mode's edge-polarity "
           "filter (bright object) keeps the implant's outer outline." if s.polarity == "dark"
           else "the images are tracked as they are."),
        f"* **Field of view**: pixels brighter than {s.fov_threshold:g} (`--fov-threshold`), largest region, a "
        f"circle fitted to its boundary, shrunk by {s.fov_margin_px:g} px (`--fov-margin-px`), less the pixels "
        "closer than that to an unexposed one (a collimator blade cuts into the disc), fitted on each camera's "
        "frame 0 (the intensifier does not move): Cam1 "
        f"centre ({results['fov'][0][0]:.1f}, {results['fov'][0][1]:.1f}) px, radius {results['fov'][0][2]:.1f} px; "
        f"Cam2 ({results['fov'][1][0]:.1f}, {results['fov'][1][1]:.1f}) px, radius {results['fov'][1][2]:.1f} px.",
        "* **Implant outline mask** (keeps the tibial component, the beads, bone and soft tissue out): per frame "
        "and view, the implant's region is the connected region that overlaps the implant's projection at the "
        "last pose most, among those darker than the median grey inside that projection (eroded by "
        f"{s.level_margin_px:g} px, `--level-margin-px`) plus {s.level_fraction:g} (`--level-fraction`) of the step "
        f"to the median of the ring {s.level_margin_px:g}--{s.level_margin_px + s.level_ring_px:g} px outside it "
        "(`--level-ring-px`; a low fraction keeps the region out of dark bone next to the metal), holes filled; "
        "the tracker gets the "
        f"field of view intersected with the pixels within {s.outline_width_px:g} px of the region's outline "
        "(`--outline-width-px`) as `masks`. Inside it the tracker's own band (25 px around the predicted "
        "silhouette) and, in default mode, its polarity test apply.",
        f"* **Support**: {100 * results['fold_fraction']:.0f} % of the implant's contour generators at frame 0 "
        "are folds inside its own projection (box cuts, pegs, inner surface), which an X-ray of solid metal "
        f"does not show; the tracker's `min_support` is {s.min_support:g} (`--min-support`; its default 0.4 "
        "would declare every frame lost).",
        f"* **Frame 0**: `docs/jtml/landmarks_frame000.yaml` ({len(IMPLANT_LANDMARK_NAMES)} implant landmarks: "
        f"{', '.join(IMPLANT_LANDMARK_NAMES)}; STL axes: x medio-lateral, y antero-posterior, z proximal) and "
        "`FemurTracker.initialise`. The file was written by `--write-landmarks`: the landmark vertices projected "
        "with the pose established below and rounded to 0.1 px (so it is exact, not a human's clicks).",
        "",
        "## Frame 0 from the images alone",
        "",
        f"A global search (`search_pose`): {s.search_rotations} uniformly random orientations (`--search-rotations`, "
        f"`--seed {s.seed}`) with the STL origin at JTML's position (which the two files agree on), scored by the "
        "overlap (IoU) of the projected implant with the implant region in both views (the dark component, below "
        f"Otsu's threshold of the disc of {s.search_radius_px:g} px around that position's projection, that overlaps "
        "the disc most; `--search-radius-px`); the best distinct orientations refined by a "
        f"local random search (IoU {results['search'].iou:.3f} on 4 x 4 px cells, {results['search'].elapsed:.0f} s); "
        "then the default-mode tracker's frame 0 (GA, local refinement) from it. No JTML rotation is used. "
        f"The pose established so is {results['search_to_established_deg']:.2f} deg and "
        f"{results['search_to_established_mm']:.2f} mm from the search's; the landmark initialisation "
        f"reproduces it to {results['landmark_init_deg']:.3f} deg, {results['landmark_init_mm']:.3f} mm.",
        "",
        "## JTML's rotation convention: no convention matches the images",
        "",
        f"Positions: the two files' implant origins map to the same world point to "
        f"**{results['file_distance_max']:.4f} mm** (max over {results['n_rows']} rows), and to within "
        f"{results['position_3d'][results['reference_mode']][0]:.2f} mm (mean; max "
        f"{results['position_3d'][results['reference_mode']][1]:.2f}) of ours (table below): the camera-frame "
        "convention of the module docstring is right for positions. "
        f"Row i is frame i: the mean distance of our positions to row `frame + k` is "
        + ", ".join(f"{d:.2f} mm (k = {k:+d})" for k, d in results["row_offsets"]) + ".",
        "",
        f"Rotations: taken to the world with JTML's own reading (`Rz Rx Ry`, model to camera), the two files' "
        f"rotations of the same frame differ by {results['file_angles'][0]:.0f}--{results['file_angles'][1]:.0f} deg "
        f"({results['n_rows']} rows). Against the images (our {results['reference_mode']}-mode track, whose outline "
        "follows the implant in both views, see the overlays and residuals below):",
        "",
        "**How far the implant turns from frame 0** (an angle that no change of convention can alter: Euler order, "
        "direction or a constant offset on either side):",
        "",
        "| frame | " + " | ".join(str(f) for f in results["turn_frames"]) + " |",
        "|---|" + "---|" * len(results["turn_frames"]),
        f"| ours ({results['reference_mode']} mode), deg | "
        + " | ".join(f"{t:.2f}" for t in results["turns"]["ours"]) + " |",
    ]
    for camera in (1, 2):
        low, high = results["turns"][f"cam{camera}"]
        lines.append(f"| JTML Cam{camera} file, deg (6 axis orders: min--max) | "
                     + " | ".join(f"{a:.2f}--{b:.2f}" for a, b in zip(low, high)) + " |")
    lines += [
        "",
        f"**Each reading of the files** ({len(frames)} frames; 6 axis orders x 2 directions, intrinsic; an extrinsic "
        "reading is the intrinsic one of the reversed order; the angle between the file's rotation and ours, deg, "
        "mean / max; 'offset': after the best constant rotation on that side):",
        "",
        "| file | reading | direct | camera-side offset | model-side offset |",
        "|---|---|---|---|---|",
    ]
    for camera in (1, 2):
        fits = results["fits"][camera - 1]
        jt = next(f for f in fits if f.sequence == JT_EULER_SEQUENCE and not f.inverse)
        best_direct = fits[0]
        best_camera = min(fits, key=lambda f: f.camera_offset_deg[0])
        best_model = min(fits, key=lambda f: f.model_offset_deg[0])
        for label, fit in (("JTML's (ZXY, model to camera)", jt), ("best direct", best_direct),
                           ("best with camera-side offset", best_camera), ("best with model-side offset", best_model)):
            name = f"{fit.sequence}{', inverse' if fit.inverse else ''}"
            lines.append(f"| Cam{camera} | {label}: {name} | {fit.direct_deg[0]:.1f} / {fit.direct_deg[1]:.1f} | "
                         f"{fit.camera_offset_deg[0]:.1f} / {fit.camera_offset_deg[1]:.1f} | "
                         f"{fit.model_offset_deg[0]:.1f} / {fit.model_offset_deg[1]:.1f} |")
    lines += [
        "",
        f"So no convention makes JTML's rotations agree with the images: between frames 0 and {last} the implant "
        f"turns {results['turns']['ours'][-1]:.1f} deg in the images, {results['turns']['cam1'][1][-1]:.1f} deg "
        f"at most in Cam1's file and {results['turns']['cam2'][1][-1]:.1f} deg at most in Cam2's; even a free "
        "constant offset leaves errors of several degrees that grow along the sequence. Neither file's rotation is "
        "right (in JTML's reading their silhouettes miss the outline: `jtml_reference_frame000.png` and the "
        "residuals below). **Only positions are compared.**",
        "",
        f"How precisely the images fix our rotation: rotating our {results['reference_mode']}-mode pose of frame 0 "
        "about the implant's centroid raises the mean point-to-ray distance (residuals section) from "
        f"{results['sensitivity'][0]:.3f} mm to "
        + ", ".join(f"{value:.3f} mm ({angle:g} deg)" for angle, value in results["sensitivity"][1])
        + " (mean over rotations about the three model axes): rotation errors of several degrees, the size of "
        "the best constant-offset fits above, would be plain in the images.",
        "",
        "## Our poses minus JTML's: positions (mm)",
        "",
        "Position of the STL origin (JTML's model origin); JTML's from `Cam1/fem_poses.jts` (Cam2's agrees to "
        f"{results['file_distance_max']:.4f} mm). World = the calibrations' frame; Cam1 JT = Cam1's JointTrack frame "
        "(x along image columns, y up the image, z towards the source: depth).",
        "",
        "| mode | frame | axis | mean | SD | RMS |",
        "|---|---|---|---|---|---|",
    ]
    for mode, differences in results["positions"].items():
        for frame_name, label in (("world", "world"), ("cam1_jt", "Cam1 JT")):
            for axis, name in enumerate("xyz"):
                lines.append(f"| {mode} | {label} | {name} | {_stats(differences[frame_name][:, axis])} |")
    lines += ["", "3D distance: " + "; ".join(
        f"{mode} mean {d[0]:.2f} mm, max {d[1]:.2f} mm" for mode, d in results["position_3d"].items()) + ".", ""]
    if results["modes_agree"] is not None:
        angle, distance = results["modes_agree"]
        lines += [f"Our two modes differ from each other by {angle[0]:.2f} deg (mean; max {angle[1]:.2f}) and "
                  f"{distance[0]:.2f} mm (mean; max {distance[1]:.2f}); paper mode, a GA with a free scale every "
                  "frame, is the less precise (residuals below).", ""]
    lines += [
        "Rotations are not compared (no convention, above); for the record, the angle between our rotation and "
        "JTML's in its own reading: " + "; ".join(
            f"Cam{camera} file {a[0]:.0f}--{a[1]:.0f} deg" for camera, a in results["jtml_angles"].items()) + ".",
        "",
        "## Reprojection residuals",
        "",
        "Against the same image contours per frame (Canny edges of the tracking image within "
        f"{s.outline_width_px:g} px of the implant region's outline; no band, no polarity test): the point-to-ray "
        "distance `D_k` (paper Eq. 5) of each contour pixel to the nearest projected silhouette point (contour "
        "edges sampled every 0.5 mm, so the measure does not favour either mode's silhouette rule), and the IoU of "
        "the projected implant with the implant region. Per frame over both views, then over the frames.",
        "",
        "| poses | mean D, mm (mean over frames) | median D, mm (median over frames) | worst frame: mean D, mm "
        "(frame) | IoU mean | IoU min |",
        "|---|---|---|---|---|---|",
    ]
    for name, residuals in results["residuals"].items():
        worst = int(np.argmax(residuals.mean_mm))
        lines.append(f"| {name} | {residuals.mean_mm.mean():.3f} | {np.median(residuals.median_mm):.3f} | "
                     f"{residuals.mean_mm[worst]:.3f} ({frames[worst]}) | {residuals.iou.mean():.3f} | "
                     f"{residuals.iou.min():.3f} |")
    lines += ["", "## Tracking", "",
              "| mode | frames | lost (tracker's verdict) | scale min--max | `track_images` frame 0, s | later "
              "frames: median s | max s | our masks per frame: median s |",
              "|---|---|---|---|---|---|---|---|"]
    for mode, track in results["tracks"].items():
        later = track.seconds[1:] if len(track.seconds) > 1 else track.seconds
        scales = np.array([pose.scale for pose in track.stl_poses])
        lines.append(f"| {mode} | {len(track.seconds)} | {int(track.lost.sum())} | "
                     f"{scales.min():.4f}--{scales.max():.4f} | {track.seconds[0]:.1f} | {np.median(later):.2f} | "
                     f"{later.max():.2f} | {np.median(track.mask_seconds):.2f} |")
    lines += [
        "",
        "## Files",
        "",
        "* `overlay_frameNNN.png` (frames " + ", ".join(str(f) for f in results["overlay_frames"])
        + "; paper mode's worst frame included): our tracked outline on both views (left Cam1, right Cam2, 400 px "
        "crops around the implant): default mode red, paper mode blue.",
        "* `jtml_reference_frame000.png`: frame 0 with JTML's poses in JTML's reading (Cam1's file red, Cam2's "
        f"blue) and ours ({results['reference_mode']} mode, green).",
        "* `poses_default.csv`, `poses_paper.csv`: our STL-frame poses in the world "
        "(`femtrack_core.pose_export` format; `time_s` holds the frame index: the frame rate is not given).",
        "* `landmarks_frame000.yaml`: the frame-0 landmarks (`name, view, u, v`; view a = Cam1, b = Cam2).",
        "",
    ]
    return "\n".join(lines)


def fold_fraction(implant: Implant, stl_pose: SimilarityTransform, views, *, tolerance_px: float = 1.5) -> float:
    """Fraction of the contour-generator samples farther than ``tolerance_px`` from the projected outline."""
    from scipy.spatial import cKDTree

    from femtrack_core.contours import mask_outline, render_mask
    from femtrack_core.cost import EDGE_SAMPLE_SPACING_MM
    from femtrack_core.silhouette import MeshTopology, sample_contour_edges

    topology = MeshTopology.from_faces(implant.model.faces, len(implant.model.mean))
    world = stl_pose.apply(implant.stl_vertices)
    fractions = []
    for view in views:
        ends, along = sample_contour_edges(world, topology, view.source, EDGE_SAMPLE_SPACING_MM)
        points = (1.0 - along[:, None]) * world[ends[:, 0]] + along[:, None] * world[ends[:, 1]]
        outline = mask_outline(render_mask(world, implant.model.faces, view, supersample=2))
        distances, _ = cKDTree(outline).query(view.project(points))
        fractions.append(np.mean(distances > tolerance_px))
    return float(np.mean(fractions))


def outline_error_px(vertices, faces, implant: Implant, stl_pose: SimilarityTransform, views) -> float:
    """Mean distance (px) between the full and the decimated mesh's projected outlines, both ways, both views."""
    from scipy.spatial import cKDTree

    from femtrack_core.contours import mask_outline, render_mask

    errors = []
    for view in views:
        full = mask_outline(render_mask(stl_pose.apply(vertices), faces, view, supersample=2))
        reduced = mask_outline(render_mask(stl_pose.apply(implant.stl_vertices), implant.model.faces, view,
                                           supersample=2))
        errors += [cKDTree(reduced).query(full)[0].mean(), cKDTree(full).query(reduced)[0].mean()]
    return float(np.mean(errors))


def about_centroid(implant: Implant, axis: str, angle_deg: float) -> SimilarityTransform:
    """An STL-frame transform rotating by ``angle_deg`` about the model ``axis`` through the implant's centroid."""
    rotation = Rotation.from_euler(axis, angle_deg, degrees=True)
    return SimilarityTransform(rotation, implant.centroid - rotation.apply(implant.centroid), 1.0)


def modes_agreement(tracks: dict):
    """``((mean, max) deg, (mean, max) mm)`` between the two modes' STL-frame poses, or None with one mode."""
    if set(tracks) != set(MODES):
        return None
    pairs = list(zip(tracks["default"].stl_poses, tracks["paper"].stl_poses))
    angles = np.array([np.degrees((a.rotation.inv() * b.rotation).magnitude()) for a, b in pairs])
    distances = np.array([np.linalg.norm(a.translation - b.translation) for a, b in pairs])
    return (float(angles.mean()), float(angles.max())), (float(distances.mean()), float(distances.max()))


def save_png(path: Path, rgb) -> Path:
    """An RGB image as a small PNG (256-colour palette: X-ray grey plus the outline colours)."""
    from PIL import Image

    Image.fromarray(rgb).quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path
