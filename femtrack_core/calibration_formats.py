"""Readers and writers of other tools' X-ray calibration files, each to an :class:`XRayView`.

Every reader returns a view in **world millimetres** with pixels ``(u, v)`` =
(column, row) from the top-left pixel centre (:mod:`femtrack_core.geometry`).
None of these formats carries the detector pitch: it only places the detector
plane along the rays (the projection is the same for any pitch), so readers take
it as ``pixel_spacing_mm`` (default :data:`DEFAULT_PIXEL_SPACING_MM`).

Formats
-------
``camcal`` -- JointTrack / JTML ``Camcal`` text files, and ``mayacam`` --
Autoscoper **MayaCam 2.0** (the camera file XMALab exports). Both have the same
17-line layout::

    image size
    W,H
    <blank>
    camera matrix
    fx,s,cx
    0,fy,cy
    0,0,1
    <blank>
    rotation
    r11,r12,r13        (three rows of R)
    ...
    <blank>
    translation
    tx                 (one value per line, mm)
    ty
    tz

The model is the OpenCV pinhole ``[u, v, 1]^T ~ K (R X + t)``: ``R, t`` map
world mm to a camera frame with x right, y down, z along the beam; ``K`` in
pixels, origin at the top-left pixel centre. Verified: Autoscoper's
``Camera::loadMayaCam2`` (BrownBiomechanics/Autoscoper, libautoscoper/src/
Camera.cpp) reads exactly this layout, ``K`` row-major with ``cx = K[0][2]``,
and converts it to its OpenGL camera by negating the camera y and z axes and
flipping ``cy`` to ``(H - 1) - cy``, which is the OpenCV convention above seen
from OpenGL. For the JTML ``Camcal`` files, the per-camera implant positions
of ``Cam1/fem_poses.jts`` and ``Cam2/fem_poses.jts`` map to the same world
point through the two calibrations (to 0.001 mm over the 40 frames) under this
convention, and the projection lands on the implant in both images
(:mod:`femtrack_core.datasets.jtml`). MayaCam 1.0 (5 lines, cm, Euler angles) is not
supported.

``dlt`` -- **XROMM DLT** (DLTdv / XMALab), 11 coefficients per camera::

    u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)
    v = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1)

i.e. the projection matrix ``[[L1..L4], [L5..L8], [L9, L10, L11, 1]]``
(Hedrick's ``dlt_inverse``). The file is text with 11 rows and one column per
camera (comma or white space), as DLTdv and XMALab write it. **Image origin**:
DLTdv digitises in MATLAB axes with ``v`` increasing *upwards* from the bottom
edge (conversion scripts between DLTdv and top-left tools flip ``y`` with the
image height), so by default ``v_ours = (H - 1) - v_dlt``; pass
``origin="top-left"`` for coefficients computed in top-left pixel coordinates.
Not verified against a DLTdv session here: whether the bottom-left origin is at
a pixel centre (``H - 1 - v``, assumed) or an edge (``H - v``) is a 1 px
question, and MATLAB's 1-based pixel centres may add another 1 px in ``u`` and
``v``; check with one known point when it matters.

``yaml`` -- our own: the :class:`XRayView` fields in mm::

    source: [x, y, z]
    detector_origin: [x, y, z]     # centre of pixel (0, 0)
    detector_u: [x, y, z]          # unit, along increasing u (columns)
    detector_v: [x, y, z]          # unit, along increasing v (rows)
    pixel_spacing: [du, dv]
    image_size: [width, height]
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml

from femtrack_core._checks import as_array, positive
from femtrack_core.geometry import XRayView

#: Detector pitch assumed when a format does not carry one, mm (a typical
#: image intensifier / flat panel at full resolution; it does not change the projection).
DEFAULT_PIXEL_SPACING_MM = 0.3

#: ``--format`` names of :func:`read_calibration`.
FORMATS = ("camcal", "mayacam", "dlt", "yaml")

_DLT_ORIGINS = ("bottom-left", "top-left")
_YAML_FIELDS = ("source", "detector_origin", "detector_u", "detector_v", "pixel_spacing", "image_size")


def read_calibration(path, format: str, *, pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM,
                     camera: int = 0, image_size=None) -> XRayView:
    """Read one view's calibration in one of :data:`FORMATS`.

    Parameters
    ----------
    path : str or Path
    format : {"camcal", "mayacam", "dlt", "yaml"}
    pixel_spacing_mm : float, mm
        Detector pitch for the formats without one (all but ``yaml``).
    camera : int
        ``dlt`` only: the column (camera) of a multi-camera coefficient file.
    image_size : (2,) int, optional
        ``dlt`` only (the coefficients do not carry it): ``(width, height)``.

    Raises
    ------
    ValueError
        If the format is unknown or the file does not parse (the message names the file).
    """
    if format == "camcal":
        return read_camcal(path, pixel_spacing_mm=pixel_spacing_mm)
    if format == "mayacam":
        return read_mayacam2(path, pixel_spacing_mm=pixel_spacing_mm)
    if format == "dlt":
        if image_size is None:
            raise ValueError("image_size: expected (width, height) for a DLT calibration, got None")
        return read_dlt(path, image_size, camera=camera, pixel_spacing_mm=pixel_spacing_mm)
    if format == "yaml":
        return read_yaml(path)
    raise ValueError(f"format: expected one of {FORMATS}, got {format!r}")


# ------------------------------------------------------------ camcal / mayacam
def read_camcal(path, *, pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM) -> XRayView:
    """JointTrack / JTML ``Camcal`` file (module docstring) as a view."""
    return _read_krt(path, pixel_spacing_mm)


def read_mayacam2(path, *, pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM) -> XRayView:
    """Autoscoper MayaCam 2.0 camera file (same layout as ``Camcal``) as a view."""
    return _read_krt(path, pixel_spacing_mm)


def write_camcal(path, view: XRayView) -> Path:
    """Write a view as a ``Camcal`` / MayaCam 2.0 file (``K, R, t`` of :meth:`XRayView.as_pinhole`)."""
    intrinsic, rotation, translation = _check_view(view).as_pinhole()

    def rows(matrix):
        return [",".join(f"{value:.12g}" for value in row) for row in matrix]

    lines = ["image size", f"{view.image_size[0]},{view.image_size[1]}", "",
             "camera matrix", *rows(intrinsic), "", "rotation", *rows(rotation), "",
             "translation", *(f"{value:.12g}" for value in translation)]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


write_mayacam2 = write_camcal


def _read_krt(path, pixel_spacing_mm) -> XRayView:
    path = Path(path)
    lines = [line.strip() for line in _read_text(path).splitlines()]
    sections = {}
    for heading, count in (("image size", 1), ("camera matrix", 3), ("rotation", 3), ("translation", 3)):
        if heading not in lines:
            raise ValueError(f"{path}: expected a line {heading!r} (Camcal / MayaCam 2.0 layout), found none")
        start = lines.index(heading) + 1
        body = [line for line in lines[start:start + count + 1] if line][:count]
        try:
            sections[heading] = [[float(value) for value in re.split(r"[,\s]+", line)] for line in body]
        except ValueError:
            raise ValueError(f"{path}: expected numbers after {heading!r}, got {body}") from None
    size = sections["image size"][0]
    translation = [row[0] for row in sections["translation"]]
    if len(size) != 2 or len(translation) != 3:
        raise ValueError(f"{path}: expected 'W,H' and three translation lines, got {size} and {translation}")
    intrinsic = _matrix(path, "camera matrix", sections["camera matrix"])
    rotation = _matrix(path, "rotation", sections["rotation"])
    try:
        return XRayView.from_pinhole(intrinsic, rotation, translation, (int(size[0]), int(size[1])),
                                     positive("pixel_spacing_mm", pixel_spacing_mm))
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _matrix(path, name, rows) -> np.ndarray:
    if len(rows) != 3 or any(len(row) != 3 for row in rows):
        raise ValueError(f"{path}: expected a 3x3 {name}, got rows of lengths {[len(row) for row in rows]}")
    return np.array(rows)


# ------------------------------------------------------------------------ dlt
def dlt_to_projection(coefficients, image_size, *, origin: str = "bottom-left") -> np.ndarray:
    """Our (3, 4) projection matrix (top-left pixel origin) from 11 DLT coefficients.

    Parameters
    ----------
    coefficients : (11,) float
        ``L1..L11`` (world mm to DLT image coordinates).
    image_size : (2,) int
        ``(width, height)``.
    origin : {"bottom-left", "top-left"}
        Where the DLT image coordinates start (module docstring).
    """
    coefficients = as_array("coefficients", coefficients, (11,))
    projection = np.append(coefficients, 1.0).reshape(3, 4)
    if origin not in _DLT_ORIGINS:
        raise ValueError(f"origin: expected one of {_DLT_ORIGINS}, got {origin!r}")
    if origin == "bottom-left":
        # v_ours = (H - 1) - v_dlt, applied to the homogeneous rows.
        height = as_array("image_size", image_size, (2,))[1]
        projection[1] = (height - 1.0) * projection[2] - projection[1]
    return projection


def read_dlt(path, image_size, *, camera: int = 0, origin: str = "bottom-left",
             pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM) -> XRayView:
    """One camera of an XROMM DLT coefficient file (11 rows, one column per camera)."""
    path = Path(path)
    rows = [re.split(r"[,\s]+", line.strip()) for line in _read_text(path).splitlines() if line.strip()]
    try:
        table = np.array([[float(value) for value in row if value] for row in rows])
    except ValueError:
        raise ValueError(f"{path}: expected 11 rows of numbers (DLT coefficients), got non-numeric text") from None
    if table.ndim != 2 or table.shape[0] != 11:
        raise ValueError(f"{path}: expected 11 rows of DLT coefficients with one column per camera, "
                         f"got {len(rows)} rows")
    if not 0 <= camera < table.shape[1]:
        raise ValueError(f"camera: expected an index in [0, {table.shape[1]}), got {camera}")
    try:
        return _view_from_signed_projection(dlt_to_projection(table[:, camera], image_size, origin=origin),
                                            tuple(int(n) for n in image_size),
                                            positive("pixel_spacing_mm", pixel_spacing_mm))
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _view_from_signed_projection(projection, image_size, pixel_spacing_u) -> XRayView:
    """A view from ``P`` *with its sign*: ``w > 0`` in front of the source.

    :meth:`XRayView.from_projection_matrix` fixes the sign of ``P`` by
    ``det > 0``, which holds for a right-handed pixel frame only; a DLT with a
    bottom-left origin is mirrored (``det < 0``). Its normalisation ``L12 = 1``
    gives ``w = 1`` at the world origin, which lies in the calibrated volume,
    in front of the source: so the sign of ``P`` as given is the right one.
    """
    left = projection[:, :3]
    if abs(np.linalg.det(left)) <= 1e-12 * np.linalg.norm(left) ** 3:
        raise ValueError("coefficients: expected an invertible left 3x3 block, got a singular one")
    source = -np.linalg.solve(left, projection[:, 3])
    # Columns of M^-1: du e_u, dv e_v, D0 - S (pixel [u, v, 1] to ray vector), scaled by the pitch along u.
    frame = np.linalg.inv(left)
    frame *= pixel_spacing_u / np.linalg.norm(frame[:, 0])
    spacing_v = np.linalg.norm(frame[:, 1])
    return XRayView(source, source + frame[:, 2], frame[:, 0] / pixel_spacing_u, frame[:, 1] / spacing_v,
                    (pixel_spacing_u, spacing_v), image_size)


def view_to_dlt(view: XRayView, *, origin: str = "bottom-left") -> np.ndarray:
    """The 11 DLT coefficients (11,) of a view (the inverse of :func:`dlt_to_projection`)."""
    projection = _check_view(view).as_projection_matrix()
    if origin not in _DLT_ORIGINS:
        raise ValueError(f"origin: expected one of {_DLT_ORIGINS}, got {origin!r}")
    if origin == "bottom-left":
        projection = projection.copy()
        projection[1] = (view.image_size[1] - 1.0) * projection[2] - projection[1]
    if abs(projection[2, 3]) < 1e-12:
        raise ValueError("view: the world origin lies in the source's focal plane; DLT (L12 = 1) cannot express it")
    return (projection / projection[2, 3]).ravel()[:11]


def write_dlt(path, views, *, origin: str = "bottom-left") -> Path:
    """Write the DLT coefficients of ``views`` (one column each) as CSV."""
    columns = np.column_stack([view_to_dlt(view, origin=origin) for view in views])
    path = Path(path)
    path.write_text("\n".join(",".join(f"{value:.15g}" for value in row) for row in columns) + "\n")
    return path


# ----------------------------------------------------------------------- yaml
def read_yaml(path) -> XRayView:
    """Our own YAML calibration (module docstring)."""
    path = Path(path)
    try:
        data = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    if not isinstance(data, dict) or any(name not in data for name in _YAML_FIELDS):
        missing = [n for n in _YAML_FIELDS if not isinstance(data, dict) or n not in data]
        raise ValueError(f"{path}: expected the fields {', '.join(_YAML_FIELDS)}; missing {', '.join(missing)}")
    try:
        return XRayView.from_detector(*(data[name] for name in _YAML_FIELDS[:5]), tuple(data["image_size"]))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from None


def write_yaml(path, view: XRayView) -> Path:
    """Write a view as our YAML calibration."""
    view = _check_view(view)
    data = {name: np.asarray(getattr(view, name)).tolist() for name in _YAML_FIELDS[:5]}
    data["image_size"] = list(view.image_size)
    path = Path(path)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror})") from None


def _check_view(view) -> XRayView:
    if not isinstance(view, XRayView):
        raise ValueError(f"view: expected XRayView, got {type(view).__name__}")
    return view
