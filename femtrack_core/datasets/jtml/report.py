"""The JTML example's report (``docs/jtml/README.md``) and its overlay pictures.

:func:`report` writes the markdown from the numbers of a run of
``python -m femtrack_ros.benchmarks.jtml`` (``make jtml``), which tracks the
implant through the product path (``femtrack import`` + ``femtrack track``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from femtrack_core.datasets.jtml.data import JT_EULER_SEQUENCE


def overlay(picture, outlines) -> np.ndarray:
    """An RGB (H, W, 3) uint8 copy of a grey image with outlines (list of ((K, 2) px, (r, g, b))) drawn."""
    rgb = np.repeat(np.asarray(picture, dtype=np.uint8)[..., None], 3, axis=2)
    for pixels, colour in outlines:
        points = np.round(pixels).astype(int)
        inside = (points[:, 0] >= 0) & (points[:, 0] < rgb.shape[1]) \
            & (points[:, 1] >= 0) & (points[:, 1] < rgb.shape[0])
        rgb[points[inside, 1], points[inside, 0]] = colour
    return rgb


def overlay_panels(pictures, views, stl_vertices, faces, poses_and_colours, centre_pose, *,
                   size_px: int = 400) -> np.ndarray:
    """Both views of a frame side by side, each cropped to ``size_px`` around the implant, outlines drawn.

    Parameters
    ----------
    pictures : (image a, image b)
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
    for picture, view in zip(pictures, views):
        outlines = [(mask_outline(render_mask(pose.apply(stl_vertices), faces, view, supersample=2)), colour)
                    for pose, colour in poses_and_colours]
        rgb = overlay(picture, outlines)
        u, v = np.round(view.project(centre_pose.translation[None])[0]).astype(int)
        top = int(np.clip(v - size_px // 2, 0, rgb.shape[0] - size_px))
        left = int(np.clip(u - size_px // 2, 0, rgb.shape[1] - size_px))
        panels.append(rgb[top:top + size_px, left:left + size_px])
    return np.concatenate(panels, axis=1)


def save_png(path: Path, rgb) -> Path:
    """An RGB image as a small PNG (256-colour palette: X-ray grey plus the outline colours)."""
    from PIL import Image

    Image.fromarray(rgb).quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def _stats(values) -> str:
    """``mean | SD | RMS`` cells of a markdown row."""
    values = np.asarray(values, dtype=float)
    return f"{values.mean():+.2f} | {values.std():.2f} | {np.sqrt(np.mean(values ** 2)):.2f}"


def report(results: dict) -> str:
    """The markdown of ``docs/jtml/README.md`` from the numbers of a run.

    ``results`` holds: ``commands`` (the command lines run), ``frames``,
    ``n_rows``, ``tracks`` (mode -> dict with ``statuses``, ``messages``,
    ``cost_mm``, ``seconds``, ``scales``), ``initial_message`` (mode -> the
    initialising state's text), ``fits`` (name ->
    :func:`~femtrack_core.datasets.jtml.comparison.outline_fits` entry),
    ``positions``, ``position_3d``, ``file_distance_max``, ``file_angles``,
    ``row_offsets``, ``turn_frames``, ``turns``, ``convention_fits``,
    ``jtml_angles``, ``reference_mode``, ``overlay_frames``, ``elapsed``.
    """
    frames = results["frames"]
    last = frames[-1]
    reference = results["reference_mode"]
    lines = [
        "# The JTML biplane example: a femoral implant tracked through the product path",
        "",
        f"Written by `make jtml` (`python -m femtrack_ros.benchmarks.jtml`): every number below comes from that run "
        f"({len(frames)} frames, modes {', '.join(results['tracks'])}, {results['elapsed']:.0f} s on this machine).",
        "",
        "Data: `../shared/data/jtml-biplane-tka` (BSD-3; JTML's `example_studies/Subject0`): biplane frames "
        "(1024 x 1024, `Cam1/`, `Cam2/`, 8-bit, the metal dark) of a knee with a total knee replacement, the "
        "calibrations `Camcal/Camcal{1,2}.txt`, the femoral component `STLs/femur0.stl` and the poses JTML found "
        f"(`Cam{{1,2}}/fem_poses.jts`, {results['n_rows']} rows; row i is frame i).",
        "",
        "## What ran",
        "",
        "The user's path, with no JTML-specific image code: the frames, calibrations and frame-0 clicks imported "
        "into a bag, then tracked offline with the node's parameters:",
        "",
    ]
    lines += [f"    {command}" for command in results["commands"]]
    lines += [
        "",
        "The implant is a known shape: `model_path` is the STL (a zero-mode model, decimated to 12 000 triangles "
        "by `ShapeModel.from_mesh`, poses reported in the STL's own coordinates) with its landmarks "
        "`docs/jtml/femur0_landmarks.yaml`; `silhouette:=outer` fits only the outer outline (solid metal shows no "
        "folds inside its shadow). Polarity (`image_polarity` auto), field of view (`field_of_view` auto) and the "
        "intensity window are the tracker's own; at frame 0 the tracker said:",
        "",
    ]
    lines += [f"* {mode}: `{text}`" for mode, text in results["initial_message"].items()]
    lines += [
        "",
        f"Frame-0 clicks: `{results['clicks_file']}` (`name, view, u, v`; view a = Cam1). "
        + results["clicks_provenance"],
        "",
        "## Tracking (the tracker's own verdicts)",
        "",
        "| mode | frames | OK | INITIALISING | LOST | BAD_INPUT | mean point-to-ray distance, mm: mean / max "
        "| scale min--max | time per frame, s: frame 0 / median of the others |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, track in results["tracks"].items():
        statuses = np.array(track["statuses"])
        cost = np.array(track["cost_mm"])
        tracked = cost[cost >= 0]
        later = track["seconds"][1:] or track["seconds"]
        lines.append(
            f"| {mode} | {len(statuses)} | {int(np.sum(statuses == 'OK'))} | {int(np.sum(statuses == 'INITIALISING'))} "
            f"| {int(np.sum(statuses == 'LOST'))} | {int(np.sum(statuses == 'BAD_INPUT'))} | "
            f"{tracked.mean():.3f} / {tracked.max():.3f} | {min(track['scales']):.4f}--{max(track['scales']):.4f} | "
            f"{track['seconds'][0]:.1f} / {np.median(later):.2f} |" if len(tracked) else
            f"| {mode} | {len(statuses)} | 0 | 0 | {int(np.sum(statuses == 'LOST'))} | "
            f"{int(np.sum(statuses == 'BAD_INPUT'))} | - | - | - |")
    for mode, track in results["tracks"].items():
        reasons = sorted({m for s, m in zip(track["statuses"], track["messages"]) if s in ("LOST", "BAD_INPUT")})
        if reasons:
            lines += ["", f"{mode} mode, reasons given: " + "; ".join(f"`{r}`" for r in reasons[:5])]
    lines += [
        "",
        "## Fit to the images, without segmentation",
        "",
        "For each pose: the distance from each point of the implant's projected outer outline to the nearest "
        "Canny edge (the tracker's settings, read through the image's robust window) whose gradient has the "
        "implant's polarity, within 15 px (`femtrack_core.validation.evaluation.outline_edge_distances`); no "
        "threshold on grey levels is involved. Per frame over both views; then over the frames.",
        "",
        "| poses | median distance, px (mean over frames) | worst frame (frame) | outline within 2 px of an edge "
        "(mean over frames) |",
        "|---|---|---|---|",
    ]
    for name, fit in results["fits"].items():
        worst = int(np.argmax(fit["median_px"]))
        lines.append(f"| {name} | {np.mean(fit['median_px']):.2f} | {fit['median_px'][worst]:.2f} ({frames[worst]}) | "
                     f"{100 * np.mean(fit['within_2px']):.0f} % |")
    lines += [
        "",
        "## Our positions minus JTML's (mm)",
        "",
        "Position of the STL origin; JTML's from `Cam1/fem_poses.jts` (Cam2's agrees to "
        f"{results['file_distance_max']:.4f} mm over {results['n_rows']} rows). World = the calibrations' frame; "
        "Cam1 JT = Cam1's JointTrack frame (x along image columns, y up the image, z towards the source: depth). "
        "Row i is frame i: the mean distance of our positions to row `frame + k` is "
        + ", ".join(f"{d:.2f} mm (k = {k:+d})" for k, d in results["row_offsets"]) + ".",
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
    lines += [
        "## Rotations: unresolved",
        "",
        "JTML's rotations do not agree with ours under any reading we tried, and we have not found why. Taken to "
        f"the world with JTML's own reading (`Rz Rx Ry`, model to camera), the two files' rotations of the same "
        f"frame differ from each other by {results['file_angles'][0]:.0f}--{results['file_angles'][1]:.0f} deg. How "
        "far the implant turns from frame 0 (an angle no change of convention alters):",
        "",
        "| frame | " + " | ".join(str(f) for f in results["turn_frames"]) + " |",
        "|---|" + "---|" * len(results["turn_frames"]),
        f"| ours ({reference} mode), deg | " + " | ".join(f"{t:.2f}" for t in results["turns"]["ours"]) + " |",
    ]
    for camera in (1, 2):
        low, high = results["turns"][f"cam{camera}"]
        lines.append(f"| JTML Cam{camera} file, deg (6 axis orders: min--max) | "
                     + " | ".join(f"{a:.2f}--{b:.2f}" for a, b in zip(low, high)) + " |")
    lines += [
        "",
        f"Each reading of the files ({len(frames)} frames; 6 axis orders x 2 directions; the angle between the "
        "file's rotation and ours, deg, mean / max; 'offset': after the best constant rotation on that side):",
        "",
        "| file | reading | direct | camera-side offset | model-side offset |",
        "|---|---|---|---|---|",
    ]
    for camera in (1, 2):
        fits = results["convention_fits"][camera - 1]
        jt = next(f for f in fits if f.sequence == JT_EULER_SEQUENCE and not f.inverse)
        candidates = (("JTML's (ZXY, model to camera)", jt), ("best direct", fits[0]),
                      ("best with camera-side offset", min(fits, key=lambda f: f.camera_offset_deg[0])),
                      ("best with model-side offset", min(fits, key=lambda f: f.model_offset_deg[0])))
        for label, fit in candidates:
            name = f"{fit.sequence}{', inverse' if fit.inverse else ''}"
            lines.append(f"| Cam{camera} | {label}: {name} | {fit.direct_deg[0]:.1f} / {fit.direct_deg[1]:.1f} | "
                         f"{fit.camera_offset_deg[0]:.1f} / {fit.camera_offset_deg[1]:.1f} | "
                         f"{fit.model_offset_deg[0]:.1f} / {fit.model_offset_deg[1]:.1f} |")
    lines += [
        "",
        f"Between frames 0 and {last} the implant turns {results['turns']['ours'][-1]:.1f} deg in our track, "
        f"{results['turns']['cam1'][1][-1]:.1f} deg at most in Cam1's file and {results['turns']['cam2'][1][-1]:.1f} "
        "deg at most in Cam2's. The outline fit above scores JTML's poses in its own reading too. Only positions "
        "are compared; the angle between our rotation and JTML's in its own reading is, for the record, "
        + "; ".join(f"Cam{camera} file {a[0]:.0f}--{a[1]:.0f} deg" for camera, a in results["jtml_angles"].items())
        + ".",
        "",
        "## Files",
        "",
        "* `overlay_frameNNN.png` (frames " + ", ".join(str(f) for f in results["overlay_frames"])
        + "): our tracked outline on both views (left Cam1, right Cam2, 400 px crops around the implant): "
        "default mode red, paper mode blue.",
        "* `jtml_reference_frame000.png`: frame 0 with JTML's poses in JTML's reading (Cam1's file red, Cam2's "
        f"blue) and ours ({reference} mode, green).",
        "* `poses_default.csv`, `poses_paper.csv`: our STL-frame poses in the world "
        "(`femtrack_core.pose_export` format; `time_s` holds the frame index: the frame rate is not given).",
        "",
    ]
    return "\n".join(lines)
