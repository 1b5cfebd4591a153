"""The validation benchmark's report: statistics of tracked runs, the paper's tables beside ours, boxplots.

Pure: it reads run records (the dicts
:func:`femtrack_ros.benchmarks.driver.run_sequence` returns, with ``patient``,
``variant``, ``setup``, ``shape`` and ``mode`` added) and writes
``README.md`` (tables in the paper's Table 1 layout with the paper's numbers
beside them, per-axis medians, precision, Kruskal--Wallis p-values, the
issue's targets), boxplots like the paper's Fig. 8--9 and the raw numbers as
JSON. ``python -m femtrack_ros.benchmarks.validation`` (``make benchmark``)
runs the benchmark and calls it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from femtrack_core.validation.evaluation import AXES, UNITS, kruskal_between, remeaned, summarise_errors
from femtrack_core.validation.protocol import SETUPS

SHAPES = ("CT", "SSM")

#: The paper's Table 1 (signed point-to-surface distance, mean +- SD, mm), per DRR set (patient).
PAPER_TABLE_1 = {"L0-L10": [(0.516, 2.438), (-0.607, 5.104), (2.188, 2.933)],
                 "L0-F": [(0.545, 2.391), (-0.418, 4.955), (2.066, 2.835)]}

#: What the paper's text says of its Fig. 8--9 (no per-axis numbers are printed).
PAPER_SUMMARY = {"CT": "all median translation errors < 1 mm; rotations not quantified in the text",
                 "SSM": "rotation errors about 2 deg (up to 4 deg), median translation errors < 1.5 mm"}

#: The issue's targets for the default mode: median |error| per axis (deg, mm) and SSM mean |d| (mm).
TARGETS = {"CT": (0.5, 0.5), "SSM": (1.5, 1.0), "surface_mean_abs_mm": 1.5}

def aggregate(runs: list) -> dict:
    """Statistics of finished runs, grouped by variant, mode, shape and set-up (the report's numbers)."""
    summary = {}
    keys = sorted({(r["variant"], r["mode"]) for r in runs})
    for variant, mode in keys:
        selected = [r for r in runs if r["variant"] == variant and r["mode"] == mode]
        groups, absolute_remeaned = {}, {}
        for shape in SHAPES:
            for setup in SETUPS:
                group = [r for r in selected if r["shape"] == shape and r["setup"] == setup]
                if not group:
                    continue
                errors = np.concatenate([r["errors"] for r in group])
                ids = np.concatenate([[r["patient"]] * len(r["errors"]) for r in group])
                name = f"{shape}({setup})"
                groups[name] = {
                    "patients": [r["patient"] for r in group], "errors": summarise_errors(errors, ids),
                    "surface": {r["patient"]: r["surface"] for r in group},
                    "elapsed_s_per_frame": float(np.mean(np.concatenate([r["elapsed_s"] for r in group]))),
                    "lost_frames": int(sum(sum(r["lost"]) for r in group)),
                    "initial_error_median_abs": np.median(np.abs([r["initial_error"] for r in group]), axis=0).tolist()}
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
                    errors = np.concatenate([r["errors"] for r in group])
                    ids = np.concatenate([[r["patient"]] * len(r["errors"]) for r in group])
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


def write_report(runs: list, output_dir: Path, command: str, settings: dict) -> Path:
    """README.md, results.json and the boxplots in ``output_dir``; the README path."""
    output_dir.mkdir(parents=True, exist_ok=True)
    summary = aggregate(runs)
    targets = check_targets(summary)
    boxplots(runs, output_dir)
    (output_dir / "results.json").write_text(json.dumps(
        {"command": command, "settings": settings, "summary": summary, "targets": targets, "runs": runs},
        indent=1) + "\n")
    lines = ["# DRR benchmark of the femur tracker (paper protocol, issue 3)", "",
             "Generated by `femtrack_core.validation.report`; do not edit by hand. Command:", "",
             f"    {command}", "",
             f"Settings: {json.dumps(settings)}", "",
             "Protocol (see `femtrack_core/protocol.py`): knee phantoms of llp26 subjects held out of the SSM, "
             "views L0, L10, F; *static* = the published protocol (phantom fixed, views turning 8 deg per step "
             "about the femur's medio-lateral axis); *flexion* = static rig, tibia flexing 8 deg per step, "
             "small random whole-knee motion. Errors in the true femur's anatomical frame (Grood & Suntay: "
             "X medio-lateral, Y antero-posterior, Z long axis), deg and mm; precision = SD after removing "
             "each sequence's mean (paper ref. [29]).", ""]
    complete = {(r["patient"], r["variant"], r["setup"], r["shape"], r["mode"]) for r in runs}
    lines += [f"Finished sequences: {len(complete)}; frames: {sum(len(r['errors']) for r in runs)}.", ""]
    for key, entry in summary.items():
        lines += [f"## {entry['variant']} variant, {entry['mode']} mode", ""]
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
        lines += ["", "| set-up | frames | lost frames | mean time per frame (s) | paper (text) |", "|---|---|---|---|---|"]
        for name, group in entry["groups"].items():
            lines.append(f"| {name} | {group['errors']['n']} | {group['lost_frames']} | "
                         f"{group['elapsed_s_per_frame']:.2f} | {PAPER_SUMMARY[name.split('(')[0]]} |")
        if entry["kruskal_wallis"]:
            lines += ["", "Kruskal-Wallis p-values on |re-meaned error| (p < 0.05: the precisions differ):", "",
                      "| comparison | " + " | ".join(AXES) + " |", "|---" * 7 + "|"]
            for comparison, p_values in entry["kruskal_wallis"].items():
                lines.append(f"| {comparison} | " + " | ".join(f"{p_values[a]:.3g}" for a in AXES) + " |")
        figure = output_dir / f"precision_{entry['variant']}_{entry['mode']}.png"
        lines += ["", f"![precision boxplots]({figure.name})", ""]
    if targets:
        lines += ["## Targets of the default mode (issue 3)", "", "| variant | set-up | quantity | measured | target | met |",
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
