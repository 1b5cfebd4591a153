"""Tracker files in and out besides calibrations: landmark clicks in, tracked poses out.

Landmarks (CSV or YAML)
-----------------------
One row per click: ``name, view, u, v`` -- the landmark's name (one of the
model's ``landmark_names``), the view (``a`` or ``b``), and the pixel ``(u, v)``
= (column, row) from the top-left pixel centre. CSV has that header line; YAML
is a list of mappings with those keys (``{landmarks: [...]}`` also accepted).

Poses (CSV)
-----------
One row per frame: ``time_s, tx_mm, ty_mm, tz_mm, qx, qy, qz, qw,
euler_x_deg, euler_y_deg, euler_z_deg, scale`` -- the pose maps the model frame
to the world (``x_world = scale R x_model + t``); quaternion scalar-last; the
Euler angles are **extrinsic rotations about the world x, then y, then z**
(``R = Rz(z) Ry(y) Rx(x)``; scipy ``"xyz"``, :data:`femtrack_core.transform.EULER_SEQUENCE`).

Autoscoper ``.tra``
-------------------
What Autoscoper writes with its default export options (matrix, rows, commas,
mm): one line per frame, the 16 entries of the 4x4 homogeneous model-to-world
matrix **row-major** (``R00, R01, R02, tx, R10, ..., 0, 0, 0, 1``), a frame
without a pose written as 16 ``NaN``. (Autoscoper's ``save_tracking_results``
stores the OpenGL column-major ``m`` and writes ``m[0], m[4], m[8], m[12], m[1],
...``, i.e. the rows.) A scale other than 1 is multiplied into the rotation
block, which Autoscoper, a rigid tracker, would not produce.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.transform import EULER_SEQUENCE, SimilarityTransform

#: Header of the pose CSV.
POSE_COLUMNS = ("time_s", "tx_mm", "ty_mm", "tz_mm", "qx", "qy", "qz", "qw",
                "euler_x_deg", "euler_y_deg", "euler_z_deg", "scale")
#: Header of the landmark CSV.
LANDMARK_COLUMNS = ("name", "view", "u", "v")
VIEWS = ("a", "b")


# ------------------------------------------------------------------ landmarks
def read_landmarks(path, names) -> tuple[np.ndarray, np.ndarray]:
    """Landmark clicks from CSV or YAML (by the file's suffix) as arrays in ``names`` order.

    Parameters
    ----------
    path : str or Path
        ``.csv``, ``.yaml`` or ``.yml``.
    names : sequence of str
        The landmarks wanted, in the order of the returned rows (e.g. the
        model's ``landmark_names``); each at most once per view. A landmark
        hidden in a view (or not clicked) has no row there: NaN.

    Returns
    -------
    pixels_a, pixels_b : (L, 2) float
        ``(u, v)`` of each landmark in view a and view b (NaN where not clicked).

    Raises
    ------
    ValueError
        If the file does not parse, names a landmark not in ``names``, repeats one in a view, or
        has no click at all.
    """
    path = Path(path)
    rows = _landmark_rows(path)
    names = list(names)
    clicks = {view: {} for view in VIEWS}
    for number, row in enumerate(rows, start=1):
        try:
            name, view, u, v = str(row["name"]).strip(), str(row["view"]).strip().lower(), float(row["u"]), float(row["v"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: row {number}: expected name, view, u, v, got {row}") from None
        if view not in VIEWS:
            raise ValueError(f"{path}: row {number}: view: expected one of {VIEWS}, got {view!r}")
        if not np.isfinite(u) or not np.isfinite(v):
            raise ValueError(f"{path}: row {number}: u, v: expected finite pixels, got {u}, {v}")
        if name in clicks[view]:
            raise ValueError(f"{path}: row {number}: landmark {name!r} given twice in view {view}")
        clicks[view][name] = (u, v)
    unknown = sorted({name for view in VIEWS for name in clicks[view]} - set(names))
    if unknown:
        raise ValueError(f"{path}: unknown landmark(s) {', '.join(unknown)}; expected names from {', '.join(names)}")
    if not any(clicks[view] for view in VIEWS):
        raise ValueError(f"{path}: no landmark clicked; expected rows name, view, u, v of {', '.join(names)}")
    arrays = [np.array([clicks[view].get(name, (np.nan, np.nan)) for name in names], dtype=float).reshape(-1, 2)
              for view in VIEWS]
    return arrays[0], arrays[1]


def write_landmarks(path, names, pixels_a, pixels_b) -> Path:
    """Write clicks as a landmark CSV or YAML (by the suffix); the inverse of :func:`read_landmarks`.

    A NaN row (a landmark not clicked in that view) writes no row.
    """
    names = list(names)
    pixels_a = as_array("pixels_a", pixels_a, (len(names), 2), finite=False)
    pixels_b = as_array("pixels_b", pixels_b, (len(names), 2), finite=False)
    rows = [{"name": name, "view": view, "u": float(p[0]), "v": float(p[1])}
            for view, pixels in zip(VIEWS, (pixels_a, pixels_b)) for name, p in zip(names, pixels)
            if np.all(np.isfinite(p))]
    path = Path(path)
    if path.suffix.lower() == ".csv":
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=LANDMARK_COLUMNS)
            writer.writeheader()
            writer.writerows({**row, "u": f"{row['u']:.3f}", "v": f"{row['v']:.3f}"} for row in rows)
    elif path.suffix.lower() in (".yaml", ".yml"):
        path.write_text(yaml.safe_dump({"landmarks": rows}, sort_keys=False))
    else:
        raise ValueError(f"path: expected a .csv, .yaml or .yml file, got {path.name!r}")
    return path


def _landmark_rows(path: Path) -> list:
    try:
        text = path.read_text()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror})") from None
    suffix = path.suffix.lower()
    if suffix == ".csv":
        reader = csv.DictReader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))
        if reader.fieldnames is None or any(c not in reader.fieldnames for c in LANDMARK_COLUMNS):
            raise ValueError(f"{path}: expected the header {','.join(LANDMARK_COLUMNS)}, got {reader.fieldnames}")
        return list(reader)
    if suffix in (".yaml", ".yml"):
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise ValueError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
        if isinstance(data, dict) and "landmarks" in data:
            data = data["landmarks"]
        if not isinstance(data, list):
            raise ValueError(f"{path}: expected a list of {{name, view, u, v}} mappings")
        return data
    raise ValueError(f"{path}: expected a .csv, .yaml or .yml landmark file")


# ---------------------------------------------------------------------- poses
def write_pose_csv(path, times, poses) -> Path:
    """Write poses as the pose CSV (module docstring).

    Parameters
    ----------
    path : str or Path
    times : (N,) float, s
        Frame times.
    poses : sequence of SimilarityTransform or None
        Model to world (mm); ``None`` (no pose for the frame) writes empty fields.
    """
    times = as_array("times", times, (None,))
    poses = list(poses)
    if len(poses) != len(times):
        raise ValueError(f"poses: expected {len(times)} poses (one per time), got {len(poses)}")
    path = Path(path)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(POSE_COLUMNS)
        for time, pose in zip(times, poses):
            if pose is None:
                writer.writerow([f"{time:.6f}"] + [""] * (len(POSE_COLUMNS) - 1))
                continue
            _check_pose(pose)
            values = [*pose.translation, *pose.rotation.as_quat(),
                      *pose.rotation.as_euler(EULER_SEQUENCE, degrees=True), pose.scale]
            writer.writerow([f"{time:.6f}", *(f"{value:.9g}" for value in values)])
    return path


def read_pose_csv(path) -> tuple[np.ndarray, list]:
    """Read a pose CSV: ``(times (N,) s, poses)`` with ``None`` for frames without a pose."""
    path = Path(path)
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    times, poses = [], []
    for row in rows:
        times.append(float(row["time_s"]))
        if not row["qw"]:
            poses.append(None)
            continue
        quaternion = [float(row[name]) for name in ("qx", "qy", "qz", "qw")]
        translation = [float(row[name]) for name in ("tx_mm", "ty_mm", "tz_mm")]
        poses.append(SimilarityTransform(Rotation.from_quat(quaternion), translation, float(row["scale"])))
    return np.array(times), poses


def write_tra(path, poses) -> Path:
    """Write poses as an Autoscoper ``.tra`` file (module docstring); ``None`` writes a NaN row."""
    lines = []
    for pose in poses:
        if pose is None:
            lines.append(",".join(["NaN"] * 16))
        else:
            lines.append(",".join(f"{value:.16f}" for value in _check_pose(pose).as_matrix().ravel()))
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_tra(path) -> list:
    """Read an Autoscoper ``.tra`` (row-major 4x4 per line, comma or space): poses or ``None``."""
    path = Path(path)
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        values = np.array([float(value) for value in line.replace(",", " ").split()])
        if values.size != 16:
            raise ValueError(f"{path}: line {number}: expected 16 values (a 4x4 matrix), got {values.size}")
        poses.append(None if np.isnan(values).any() else SimilarityTransform.from_matrix(values.reshape(4, 4)))
    return poses


def _check_pose(pose) -> SimilarityTransform:
    if not isinstance(pose, SimilarityTransform):
        raise ValueError(f"poses: expected SimilarityTransform or None, got {type(pose).__name__}")
    return pose
