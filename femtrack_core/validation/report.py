"""The validation benchmark's report: statistics of tracked runs, the paper's tables beside ours, boxplots.

Pure: it reads run records (the dicts
:func:`femtrack_ros.benchmarks.driver.run_sequence` returns, with ``patient``,
``variant``, ``condition``, ``negative``, ``setup``, ``shape``, ``mode`` and
``revision`` added) of one code revision and writes ``README.md``: first the
squat variant (a femur moving relative to the rig) with the status columns
(false OK, true OK), then one row per condition
(:mod:`femtrack_core.validation.conditions`) and the negative set, then the
paper's static protocol (tables in the paper's Table 1 layout with the
paper's numbers beside them, per-axis medians, precision, Kruskal--Wallis
p-values, the issue's targets), boxplots like the paper's Fig. 8--9 and the
raw numbers as JSON. Runs made without clicks (``clicks`` false: the
tracker's automatic initialisation) are kept out of all that and set beside
the same sequence's run with clicks in a section of their own
(:func:`automatic_rows`). ``python -m femtrack_ros.benchmarks.validation``
(``make benchmark``) runs the benchmark and calls it.

A frame's pose is *published* when its status is OK or INITIALISING (the
node publishes it on ``/femtrack/pose``); it is a **false OK** when it is
published and its error exceeds :data:`WRONG_DEG` about an axis or
:data:`WRONG_MM` along one; a **true OK** when published and within both.
Frames that were not tracked (clicks refused) have no pose and count as
neither.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from femtrack_core.frame_fit import NOT_VERIFIED
from femtrack_core.loss_detection import NOT_DETERMINED
from femtrack_core.validation.evaluation import AXES, UNITS, kruskal_between, remeaned, summarise_errors
from femtrack_core.validation.protocol import SETUPS
from femtrack_core.tracker_config import TrackerConfig

SHAPES = ("CT", "SSM")

#: The paper's Table 1 (signed point-to-surface distance, mean +- SD, mm), per DRR set (patient).
PAPER_TABLE_1 = {"L0-L10": [(0.516, 2.438), (-0.607, 5.104), (2.188, 2.933)],
                 "L0-F": [(0.545, 2.391), (-0.418, 4.955), (2.066, 2.835)]}

#: What the paper's text says of its Fig. 8--9 (no per-axis numbers are printed).
PAPER_SUMMARY = {"CT": "all median translation errors < 1 mm; rotations not quantified in the text",
                 "SSM": "rotation errors about 2 deg (up to 4 deg), median translation errors < 1.5 mm"}

#: A published pose is wrong (a false OK) beyond these errors about / along any anatomical axis (issue 13).
WRONG_DEG, WRONG_MM = 3.0, 3.0

#: Statuses whose pose is published.
PUBLISHED = ("OK", "INITIALISING")

#: The issue's targets for the default mode: median |error| per axis (deg, mm) and SSM mean |d| (mm).
TARGETS = {"CT": (0.5, 0.5), "SSM": (1.5, 1.0), "surface_mean_abs_mm": 1.5}

#: Automatic initialisation (issue 16): within this of the clicks' frame-0 pose (deg about, mm along any axis),
#: in at most this much time (s, wall clock: the tracker uses both cores of the benchmark machine).
AUTO_AGREEMENT = (2.0, 2.0)
AUTO_MAX_S = 10.0

def status_summary(runs: list) -> dict:
    """Frames, published poses, false and true OK, and the median |error| of the published poses of ``runs``.

    Returns
    -------
    summary : dict
        ``frames``, ``tracked`` (frames with a pose), ``published``,
        ``false_ok`` (count), ``false_ok_rate`` and ``true_ok_rate`` (over all
        frames), ``not_published`` (LOST, BAD_INPUT, WAITING...),
        ``median_abs`` {axis: value} over the published poses (NaN if none),
        ``worst_false_ok`` (the largest false OK: patient, setup, shape,
        frame, errors) or ``None``; ``support`` {"true_ok", "false_ok"}:
        the weaker view's support of those frames (min, median, max; the
        loss test's evidence, where the runs recorded it).
    """
    frames = tracked = published = false_ok = true_ok = 0
    published_errors, worst = [], None
    supports = {"true_ok": [], "false_ok": []}
    for run in runs:
        run_support = run.get("support") or [None] * len(run["status"])
        for index, (status, errors) in enumerate(zip(run["status"], run["errors"])):
            frames += 1
            if errors is None:
                continue
            tracked += 1
            if status not in PUBLISHED:
                continue
            published += 1
            errors = np.asarray(errors, dtype=float)
            published_errors.append(np.abs(errors))
            size = max(np.abs(errors[:3]).max() / WRONG_DEG, np.abs(errors[3:]).max() / WRONG_MM)
            weaker = run_support[index]
            if weaker is not None and all(v is not None for v in weaker):
                supports["false_ok" if size > 1.0 else "true_ok"].append(min(weaker))
            if size > 1.0:
                false_ok += 1
                if worst is None or size > worst["size"]:
                    worst = {"size": float(size), "patient": run["patient"], "setup": run["setup"],
                             "shape": run["shape"], "frame": index, "status": status, "errors": errors.tolist()}
            else:
                true_ok += 1
    medians = np.median(published_errors, axis=0) if published_errors else np.full(6, np.nan)
    return {"frames": frames, "tracked": tracked, "published": published, "false_ok": false_ok,
            "false_ok_rate": false_ok / frames if frames else float("nan"),
            "true_ok_rate": true_ok / frames if frames else float("nan"), "not_published": frames - published,
            "median_abs": {axis: float(value) for axis, value in zip(AXES, medians)}, "worst_false_ok": worst,
            "support": {kind: [float(np.min(v)), float(np.median(v)), float(np.max(v))] if v else None
                        for kind, v in supports.items()}}


#: How a frame's reason starts when the automatic initialisation found no pose (its candidate is not a track's).
NO_SEARCHED_POSE = "automatic initialisation"


def tracked_frames(run: dict) -> tuple:
    """(errors (N, 6), indices) of the frames of ``run`` that have a pose the tracker fitted.

    Not the frames whose search for the femur found none (:data:`NO_SEARCHED_POSE`): their
    pose is a refused candidate, not a track's (a tracker with clicks restarted without them
    searches every frame of an L0-L10 sequence and finds nothing).
    """
    reasons = run.get("reasons") or [""] * len(run["errors"])
    indices = [i for i, (errors, reason) in enumerate(zip(run["errors"], reasons))
               if errors is not None and not (reason or "").startswith(NO_SEARCHED_POSE)]
    return np.array([run["errors"][i] for i in indices], dtype=float).reshape(-1, 6), indices


def aggregate(runs: list) -> dict:
    """Statistics of finished nominal runs, grouped by variant, mode, shape and set-up (the paper's tables)."""
    summary = {}
    runs = [r for r in runs if r.get("condition", "nominal") == "nominal"]
    keys = sorted({(r["variant"], r["mode"]) for r in runs})
    for variant, mode in keys:
        selected = [r for r in runs if r["variant"] == variant and r["mode"] == mode]
        groups, absolute_remeaned = {}, {}
        for shape in SHAPES:
            for setup in SETUPS:
                group = [r for r in selected if r["shape"] == shape and r["setup"] == setup]
                if not group:
                    continue
                errors = np.concatenate([tracked_frames(r)[0] for r in group])
                ids = np.concatenate([[r["patient"]] * len(tracked_frames(r)[1]) for r in group])
                name = f"{shape}({setup})"
                groups[name] = {
                    "patients": [r["patient"] for r in group], "errors": summarise_errors(errors, ids),
                    "surface": {r["patient"]: r["surface"] for r in group},
                    "elapsed_s_per_frame": float(np.mean([t for r in group for t in r["elapsed_s"] if t is not None])),
                    "lost_frames": int(sum(sum(bool(lost) for lost in r["lost"]) for r in group)),
                    "status": status_summary(group),
                    "initial_error_median_abs": np.median(np.abs([r["initial_error"] for r in group
                                                                  if r["initial_error"] is not None]), axis=0).tolist()}
                absolute_remeaned[name] = np.abs(remeaned(errors, ids))
        # Kruskal--Wallis on |re-meaned error| (the spread the paper's precision
        # boxplots compare), between the pairs the paper's brackets compare.
        pairs = [("CT(L0-L10)", "CT(L0-F)"), ("SSM(L0-L10)", "SSM(L0-F)"),
                 ("CT(L0-L10)", "SSM(L0-L10)"), ("CT(L0-F)", "SSM(L0-F)")]
        tests = {}
        for a, b in pairs:
            if a in absolute_remeaned and b in absolute_remeaned:
                p_values = kruskal_between({a: absolute_remeaned[a], b: absolute_remeaned[b]})
                tests[f"{a} vs {b}"] = {AXES[column]: p for column, p in p_values.items()}
        summary[f"{variant}/{mode}"] = {"variant": variant, "mode": mode, "groups": groups, "kruskal_wallis": tests}
    return summary


def check_targets(summary: dict) -> list:
    """The issue's default-mode targets: one row per (variant, group, quantity) with measured, target, met."""
    rows = []
    for entry in summary.values():
        if entry["mode"] != "default":
            continue
        for name, group in entry["groups"].items():
            shape = name.split("(")[0]
            rotation_target, translation_target = TARGETS[shape]
            for axis, unit in zip(AXES, UNITS):
                target = rotation_target if unit == "deg" else translation_target
                value = group["errors"]["median_abs"][axis]
                rows.append({"variant": entry["variant"], "group": name, "quantity": f"median abs {axis}",
                             "unit": unit, "measured": value, "target": target, "met": value <= target})
            if shape == "SSM":
                for patient, surface in group["surface"].items():
                    rows.append({"variant": entry["variant"], "group": name,
                                 "quantity": f"surface mean abs d, {patient}", "unit": "mm",
                                 "measured": surface["mean_abs"], "target": TARGETS["surface_mean_abs_mm"],
                                 "met": surface["mean_abs"] <= TARGETS["surface_mean_abs_mm"]})
    return rows


def boxplots(runs: list, output_dir: Path) -> list:
    """Fig. 8--9-style boxplots of the re-meaned errors per axis and set-up; the PNG paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    runs = [r for r in runs if r.get("condition", "nominal") == "nominal"]
    for variant, mode in sorted({(r["variant"], r["mode"]) for r in runs}):
        figure, axes = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
        for column, (axis_name, unit) in enumerate(zip(AXES, UNITS)):
            plot = axes[column // 3, column % 3]
            data, labels = [], []
            for shape in SHAPES:
                for setup in SETUPS:
                    group = [r for r in runs if (r["variant"], r["mode"], r["shape"], r["setup"])
                             == (variant, mode, shape, setup)]
                    if not group:
                        continue
                    errors = np.concatenate([tracked_frames(r)[0] for r in group])
                    ids = np.concatenate([[r["patient"]] * len(tracked_frames(r)[1]) for r in group])
                    data.append(remeaned(errors, ids)[:, column])
                    labels.append(f"{shape}\n{setup}")
            plot.boxplot(data, whis=(5, 95), showfliers=True)
            plot.set_xticks(range(1, len(labels) + 1), labels)
            plot.axhline(0.0, color="grey", linewidth=0.5)
            plot.set_title(f"{axis_name} ({unit})")
            plot.set_ylabel(f"error - sequence mean ({unit})")
        figure.suptitle(f"Precision (re-meaned errors), {variant} variant, {mode} mode; "
                        "box: quartiles, whiskers: 5th-95th percentile")
        path = output_dir / f"precision_{variant}_{mode}.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        paths.append(path)
    return paths


def _status_header() -> list:
    return ["| " + " | ".join(["frames"] + [f"median {a} ({u})" for a, u in zip(AXES, UNITS)]
                              + ["not published", "false OK", "true OK"]) + " |"]


def _status_cells(status: dict) -> str:
    medians = " | ".join(f"{status['median_abs'][a]:.2f}" for a in AXES)
    return (f"{status['frames']} | {medians} | {status['not_published']} | "
            f"**{status['false_ok']}** ({100 * status['false_ok_rate']:.1f} %) | {100 * status['true_ok_rate']:.1f} %")


def condition_rows(runs: list) -> list:
    """One row per mode and condition (all set-ups and shapes pooled), in run order; ``[]`` for nominal runs only.

    The conditions' variant is the one whose runs have conditions other than
    nominal; a mode appears if it has runs of such a condition.
    """
    variants = {r["variant"] for r in runs if r.get("condition", "nominal") != "nominal"}
    if len(variants) != 1:
        return []
    variant = variants.pop()
    rows = []
    for mode in sorted({r["mode"] for r in runs if r["variant"] == variant
                        and r.get("condition", "nominal") != "nominal"}):
        selected = [r for r in runs if r["variant"] == variant and r["mode"] == mode]
        for name in dict.fromkeys(r.get("condition", "nominal") for r in selected):
            group = [r for r in selected if r.get("condition", "nominal") == name]
            rows.append({"condition": name, "variant": variant, "mode": mode,
                         "negative": bool(group[0].get("negative", False)), "status": status_summary(group),
                         "per_group": {f"{r['patient']} {r['shape']}({r['setup']})": status_summary([r])
                                       for r in group}})
    return rows


def _sequence_key(run: dict) -> tuple:
    return (run["patient"], run["variant"], run.get("condition", "nominal"), run["setup"], run["shape"], run["mode"])


def automatic_rows(automatic: list, clicked: list) -> list:
    """Each run without clicks beside the same sequence's run with them (issue 16), in run order.

    Returns
    -------
    rows : list of dict
        ``sequence`` (patient shape(set-up), and the variant if not the squat), ``condition``, ``negative``,
        ``frame0`` (the automatic run's frame-0 status and, if not published,
        its reason), ``frame0_s`` (the automatic run's frame 0: wall-clock and
        CPU time; the run with clicks' wall-clock time or ``None``),
        ``difference`` (largest |difference| of the frame-0 errors about and
        along the anatomical axes, deg and mm: how far the two frame-0 poses
        are apart; ``None`` if either run has no frame-0 pose), ``agrees``
        (frame 0 found within :data:`AUTO_AGREEMENT` of the clicks' pose
        in at most :data:`AUTO_MAX_S`: published, or LOST only because its
        fitted shape is not verified about the long axis or the views do not determine its pose), ``reacquired`` (later frames
        where the tracker found the femur itself again, trusted or not), ``status`` (:func:`status_summary` of the
        automatic run).
    """
    by_key = {_sequence_key(run): run for run in clicked}
    rows = []
    for run in automatic:
        partner = by_key.get(_sequence_key(run))
        difference = None
        if partner is not None and run["errors"][0] is not None and partner["errors"][0] is not None:
            delta = np.abs(np.subtract(run["errors"][0], partner["errors"][0]))
            difference = (float(delta[:3].max()), float(delta[3:].max()))
        times = (run["end_to_end_s"][0], run["cpu_s"][0], partner["end_to_end_s"][0] if partner is not None else None)
        published = run["status"][0] in PUBLISHED
        reason = "" if published else (run["reasons"][0] or "")
        # Found: published, or LOST only because nothing verified its fitted shape or the views do not determine
        # the pose (the pose the images support; the run with clicks is LOST for the same reasons).
        found = published or reason.startswith((NOT_VERIFIED, NOT_DETERMINED))
        variant = "" if run["variant"] == "squat" else f", {run['variant']}"
        rows.append({"sequence": f"{run['patient']} {run['shape']}({run['setup']}){variant}",
                     "condition": run.get("condition", "nominal"), "negative": bool(run.get("negative", False)),
                     "frame0": {"status": run["status"][0], "reason": reason}, "frame0_s": times,
                     "difference": difference,
                     "agrees": bool(found and difference is not None and difference[0] <= AUTO_AGREEMENT[0]
                                    and difference[1] <= AUTO_AGREEMENT[1] and times[0] <= AUTO_MAX_S),
                     "reacquired": sum(bool(found) for found in run["initialisation"][1:]),
                     "status": status_summary([run])})
    return rows


def _automatic_lines(rows: list) -> list:
    lines = ["## Automatic initialisation (issue 16): the same sequences without clicks", "",
             "The clicks not sent: the tracker (`initialisation: auto`, the default) finds the femur in the "
             "images at frame 0 and "
             "again after a loss. *Apart*: the largest |difference| between this run's frame-0 errors and the run "
             "with clicks' (deg about, mm along an anatomical axis: how far the two frame-0 poses are apart). "
             f"*Agrees*: frame 0 found within {AUTO_AGREEMENT[0]:g} deg / {AUTO_AGREEMENT[1]:g} mm of the clicks' "
             f"pose in <= {AUTO_MAX_S:g} s (wall clock, the tracker on both cores): published, or `LOST` only because "
             f"an SSM shape fitted without clicks is not verified about the long axis (then no frame is published) "
             f"or because the views do not determine the pose (as with clicks: L0-L10). "
             "*Re-acquired*: later frames where the tracker found the femur in the images again (published "
             "or not).",
             "", "| condition | sequence | frame 0 | apart (deg / mm) | frame 0 s: auto (CPU) / clicks | agrees | "
             "re-acquired | not published | false OK | true OK |", "|---" * 10 + "|"]
    for row in rows:
        status, (auto_s, auto_cpu, click_s) = row["status"], row["frame0_s"]
        apart = "-" if row["difference"] is None else f"{row['difference'][0]:.2f} / {row['difference'][1]:.2f}"
        frame0 = row["frame0"]["status"] + (f": {row['frame0']['reason'][:120]}" if row["frame0"]["reason"] else "")
        lines.append(f"| {row['condition']}{' (negative)' * row['negative']} | {row['sequence']} | {frame0} | {apart} | "
                     f"{auto_s:.1f} ({auto_cpu:.1f}) / {'-' if click_s is None else f'{click_s:.1f}'} | "
                     f"{'yes' if row['agrees'] else '**no**'} | {row['reacquired']} | {status['not_published']} | "
                     f"**{status['false_ok']}** | {100 * status['true_ok_rate']:.1f} % |")
    good = [row for row in rows if not row["negative"]]
    lines += ["", f"Good sequences: {sum(row['agrees'] for row in good)} of {len(good)} agree; false OK in all "
              f"{len(rows)} runs without clicks: **{sum(row['status']['false_ok'] for row in rows)}**.", ""]
    return lines


def write_report(runs: list, output_dir: Path, command: str, settings: dict, descriptions: dict | None = None) -> Path:
    """README.md, results.json and the boxplots in ``output_dir``; the README path.

    Raises
    ------
    ValueError
        If the runs are not all of one code revision (``revision``).
    """
    revisions = sorted({str(r.get("revision")) for r in runs})
    if len(revisions) != 1:
        raise ValueError(f"runs: expected runs of one code revision, got {revisions}")
    descriptions = descriptions or {}
    output_dir.mkdir(parents=True, exist_ok=True)
    commands = list(dict.fromkeys(r.get("command", command) for r in runs))
    every = runs
    runs = [r for r in every if r.get("clicks", True)]
    automatic = automatic_rows([r for r in every if not r.get("clicks", True)], runs)
    summary = aggregate(runs)
    targets = check_targets(summary)
    conditions = condition_rows(runs)
    boxplots(runs, output_dir)
    (output_dir / "results.json").write_text(json.dumps(
        {"command": command, "revision": revisions[0], "settings": settings, "summary": summary,
         "conditions": conditions, "automatic_initialisation": automatic, "targets": targets, "runs": every},
        indent=1) + "\n")
    lines = ["# DRR benchmark of the femur tracker (issues 3, 12, 13)", "",
             "Generated by `femtrack_core.validation.report`; do not edit by hand. "
             f"Every run is of code revision **`{revisions[0]}`** (`git describe --always --dirty`). The runs were "
             "made by:", ""]
    lines += [f"    {line}" for line in commands] + ["", f"and the report by `{command}`.", "",
              "Sequences: " + "; ".join(
                  f"{variant} {size} px x {frames} frames" for variant, size, frames in sorted(
                      {(r["variant"], r.get("image_size", "?"), r.get("n_frames", len(r["errors"]))) for r in runs},
                      key=str)) + f"; patients {', '.join(sorted({r['patient'] for r in runs}))}.", "",
              f"Settings: {json.dumps(settings)}", "",
              "Protocol (see `femtrack_core/validation/protocol.py`): knee phantoms of llp26 subjects held out of the "
             "SSM, views L0, L10, F, tracked through the node's processing path with its default parameters. "
             "*squat* = static rig, the whole leg moving (femur 3-5 deg and 2-5 mm per frame relative to the rig, "
             "the tibia flexing with it); *static* = the published protocol (phantom fixed, views turning 8 deg per "
             "step about the femur's medio-lateral axis: **the femur does not move relative to the rig, so every "
             "frame's warm start is the truth**); *flexion* = static rig, tibia flexing 8 deg per step, small random "
             "whole-knee jitter. Errors in the true femur's anatomical frame (Grood & Suntay: X medio-lateral, "
             "Y antero-posterior, Z long axis), deg and mm; precision = SD after removing each sequence's mean "
             "(paper ref. [29]).", "",
             f"A pose is *published* when its status is OK or INITIALISING; a **false OK** is a published pose off "
             f"by more than {WRONG_DEG:g} deg about or {WRONG_MM:g} mm along an axis (target: 0 everywhere); "
             f"**true OK** = published and within both, as a share of all frames (target >= 99 % on good "
             f"sequences). Medians are of the published poses' |error|.", ""]
    headline = [r for r in runs if r["variant"] == "squat" and r.get("condition", "nominal") == "nominal"]
    if headline:
        lines += ["## Headline: the squat variant (a femur moving relative to the rig)", ""]
        for mode in sorted({r["mode"] for r in headline}):
            lines += [f"{mode} mode, patients {', '.join(sorted({r['patient'] for r in headline}))}:", "",
                      "| set-up " + _status_header()[0], "|---" * 11 + "|"]
            for shape in SHAPES:
                for setup in SETUPS:
                    group = [r for r in headline if (r["mode"], r["shape"], r["setup"]) == (mode, shape, setup)]
                    if group:
                        lines.append(f"| {shape}({setup}) | " + _status_cells(status_summary(group)) + " |")
            lines.append("")
    if conditions:
        tables = [(negative, title, mode) for negative, title in ((False, "Conditions (good sequences)"),
                                                                  (True, "Negative set"))
                  for mode in sorted({row["mode"] for row in conditions})]
        for negative, title, mode in tables:
            rows = [row for row in conditions if row["negative"] == negative and row["mode"] == mode]
            if not rows:
                continue
            lines += [f"## {title}: {rows[0]['variant']} variant, {mode} mode, set-ups and shapes pooled", "",
                      "| condition " + _status_header()[0] + " what changes |", "|---" * 12 + "|"]
            for row in rows:
                lines.append(f"| {row['condition']} | " + _status_cells(row["status"])
                             + f" | {descriptions.get(row['condition'], '')} |")
            evidence = [row for row in rows if row["status"]["support"]["false_ok"]]
            if evidence:
                lines += ["", "The loss test's support (the weaker view's share of the outline with a polarity-consistent "
                          f"edge; `min_support` {TrackerConfig().min_support:g}) of the true and the false OKs, min / median / "
                          "max:", "",
                          "| condition | true OK | false OK |", "|---|---|---|"]
                for row in evidence:
                    cells = [" / ".join(f"{v:.2f}" for v in row["status"]["support"][kind])
                             if row["status"]["support"][kind] else "-" for kind in ("true_ok", "false_ok")]
                    lines.append(f"| {row['condition']} | {cells[0]} | {cells[1]} |")
            worst = [row for row in rows if row["status"]["worst_false_ok"]]
            for row in worst:
                case = row["status"]["worst_false_ok"]
                lines.append("")
                lines.append(f"Worst false OK of {row['condition']}: {case['patient']} {case['shape']}({case['setup']}) "
                             f"frame {case['frame']} ({case['status']}), errors "
                             + ", ".join(f"{e:.2f}" for e in case["errors"]) + ".")
            lines.append("")
    if automatic:
        lines += _automatic_lines(automatic)
    lines += ["## The paper's protocol and the other nominal sequences", ""]
    complete = {(r["patient"], r["variant"], r.get("condition", "nominal"), r["setup"], r["shape"], r["mode"])
                for r in runs}
    lines += [f"Finished sequences: {len(complete)}; frames: {sum(len(r['errors']) for r in runs)}.", ""]
    for key, entry in summary.items():
        lines += [f"### {entry['variant']} variant, {entry['mode']} mode", ""]
        if entry["variant"] == "static":
            lines += ["The published protocol: its femur does not move relative to the rig (the views turn about "
                      "it), so each frame's warm start is the truth; kept for the comparison with the paper's "
                      "Table 1.", ""]
        patients = sorted({p for g in entry["groups"].values() for p in g["patients"]})
        ssm_groups = {name: g for name, g in entry["groups"].items() if name.startswith("SSM")}
        if ssm_groups:
            lines += ["Table 1 layout: signed distance of the fitted SSM mesh (t = 0, posed) to the true femur, "
                      "mean +- SD mm (measured | paper's DRR 1-3):", "",
                      "| set-up | " + " | ".join(f"{p} measured | paper DRR {i + 1}" for i, p in enumerate(patients))
                      + " |", "|---" * (1 + 2 * len(patients)) + "|"]
            for name, group in ssm_groups.items():
                setup = name[4:-1]
                cells = []
                for index, patient in enumerate(patients):
                    surface = group["surface"].get(patient)
                    cells.append(f"{surface['mean']:.3f} +- {surface['sd']:.3f}" if surface else "-")
                    mean, sd = PAPER_TABLE_1[setup][index] if index < 3 else (np.nan, np.nan)
                    cells.append(f"{mean:.3f} +- {sd:.3f}")
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            lines += ["", "SSM surface, more statistics (mm): mean |d|, RMS, 95th percentile of |d|:", "",
                      "| set-up | patient | mean abs | RMS | p95 abs |", "|---|---|---|---|---|"]
            for name, group in ssm_groups.items():
                for patient, surface in group["surface"].items():
                    lines.append(f"| {name} | {patient} | {surface['mean_abs']:.3f} | {surface['rms']:.3f} | "
                                 f"{surface['p95_abs']:.3f} |")
            lines.append("")
        header = "| set-up | statistic | " + " | ".join(f"{a} ({u})" for a, u in zip(AXES, UNITS)) + " |"
        lines += ["Pose errors (all patients' frames pooled):", "", header, "|---" * 8 + "|"]
        for name, group in entry["groups"].items():
            for statistic in ("median_abs", "iqr_abs", "p95_abs", "precision", "bias"):
                values = group["errors"][statistic]
                lines.append(f"| {name} | {statistic} | " + " | ".join(f"{values[a]:.3f}" for a in AXES) + " |")
        lines += ["", "| set-up | frames | lost frames | false OK | true OK | mean time per frame (s) | paper (text) |",
                  "|---|---|---|---|---|---|---|"]
        for name, group in entry["groups"].items():
            status = group["status"]
            lines.append(f"| {name} | {group['errors']['n']} | {group['lost_frames']} | {status['false_ok']} | "
                         f"{100 * status['true_ok_rate']:.1f} % | "
                         f"{group['elapsed_s_per_frame']:.2f} | {PAPER_SUMMARY[name.split('(')[0]]} |")
        if entry["kruskal_wallis"]:
            lines += ["", "Kruskal-Wallis p-values on |re-meaned error| (p < 0.05: the precisions differ):", "",
                      "| comparison | " + " | ".join(AXES) + " |", "|---" * 7 + "|"]
            for comparison, p_values in entry["kruskal_wallis"].items():
                lines.append(f"| {comparison} | " + " | ".join(f"{p_values[a]:.3g}" for a in AXES) + " |")
        figure = output_dir / f"precision_{entry['variant']}_{entry['mode']}.png"
        lines += ["", f"![precision boxplots]({figure.name})", ""]
    if targets:
        lines += ["### Targets of the default mode (issue 3)", "", "| variant | set-up | quantity | measured | target | met |",
                  "|---|---|---|---|---|---|"]
        for row in targets:
            lines.append(f"| {row['variant']} | {row['group']} | {row['quantity']} | {row['measured']:.3f} "
                         f"{row['unit']} | <= {row['target']} | {'yes' if row['met'] else '**no**'} |")
        missed = [row for row in targets if not row["met"]]
        lines += ["", f"{len(targets) - len(missed)} of {len(targets)} targets met."]
    lines.append("")
    readme = output_dir / "README.md"
    readme.write_text("\n".join(lines))
    return readme
