"""Conversions between ROS messages and the core's arrays and value objects.

The one place where units and conventions change: metres on ROS topics,
millimetres in :mod:`femtrack_core`; quaternions ``(x, y, z, w)`` on both
sides; pixels ``(u, v)`` = (column, row) on both sides. Every failure raises
:class:`ConversionError` (a ``ValueError``) naming the message field and the
offending value, like cv_bridge's ``CvBridgeError``.

``sensor_msgs/CameraInfo`` as a calibration
--------------------------------------------
A CameraInfo carries a pinhole model. Here ``p`` (3x4, row-major) is the
full projection matrix from the **world frame** (``header.frame_id``; points
in metres) to pixels ``(u, v)``: ``p = K [R | t]`` with ``K`` the X-ray view's
intrinsics (``fx = source-to-detector distance / pixel pitch``, principal point
= foot of the perpendicular from the source on the detector) and ``R, t`` the
world-to-source pose; ``k`` repeats ``K``, ``r`` is the identity, ``d`` is
empty (no distortion model). Rays only depend on ``p``; the physical pixel
pitch, which a CameraInfo cannot hold, only places the detector plane along
the rays and is given separately (:func:`camera_info_to_view`).
"""

from __future__ import annotations

import array as pyarray
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, TransformStamped, Vector3
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from femtrack.msg import Landmark, Landmarks, Silhouette, XRayCalibration
from femtrack_core.geometry import XRayView
from femtrack_core.transform import SimilarityTransform

MM_PER_M = 1000.0

#: Image encodings accepted on input, with their numpy dtype and channel count.
IMAGE_ENCODINGS = {"mono8": np.dtype(np.uint8), "mono16": np.dtype(np.uint16), "32FC1": np.dtype(np.float32)}

#: Largest image accepted (pixels), to refuse absurd sizes before allocating.
MAX_IMAGE_PIXELS = 8192 * 8192


class ConversionError(ValueError):
    """A message could not be converted; the text names the field and value."""


# ------------------------------------------------------------------- stamps
def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(nanoseconds: int) -> Time:
    """Integer nanoseconds to ``builtin_interfaces/Time``."""
    if nanoseconds < 0:
        raise ConversionError(f"stamp: expected a time >= 0 ns, got {nanoseconds}")
    return Time(sec=int(nanoseconds // 1_000_000_000), nanosec=int(nanoseconds % 1_000_000_000))


# ------------------------------------------------------------------- images
def image_to_array(message: Image, *, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """``sensor_msgs/Image`` (mono8, mono16, 32FC1) to a (H, W) array.

    A read-only view of the message's data where it can be (packed rows,
    native byte order): no copy of a 1024^2 image at 30 Hz per view. Rows
    padded by ``step`` or big-endian data are copied.

    Raises
    ------
    ConversionError
        For an unsupported encoding, zero or huge size, a ``step`` shorter than
        a row, data of the wrong length, or non-finite float pixels.
    """
    if message.encoding not in IMAGE_ENCODINGS:
        raise ConversionError(f"encoding: expected one of {sorted(IMAGE_ENCODINGS)}, got {message.encoding!r}")
    dtype = IMAGE_ENCODINGS[message.encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    if height < 1 or width < 1:
        raise ConversionError(f"height, width: expected a non-empty image, got {height} x {width}")
    if height * width > max_pixels:
        raise ConversionError(f"height, width: expected at most {max_pixels} pixels, got {height} x {width}")
    row_bytes = width * dtype.itemsize
    if step < row_bytes:
        raise ConversionError(f"step: expected >= {row_bytes} bytes for width {width} {message.encoding}, got {step}")
    data = message.data
    if len(data) != step * height:
        raise ConversionError(f"data: expected step * height = {step * height} bytes, got {len(data)}")
    buffer = np.frombuffer(data, dtype=np.uint8)  # bytes or the array.array rclpy deserialises to: a view
    rows = buffer.reshape(height, step)[:, :row_bytes]
    array = rows.view(dtype.newbyteorder(">" if message.is_bigendian else "<"))
    if not array.dtype.isnative:
        array = array.astype(dtype)
    elif step != row_bytes:
        array = np.ascontiguousarray(array)
    array.flags.writeable = False  # it may be the message's own memory
    if dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ConversionError("data: expected finite 32FC1 pixels, got NaN or infinite values")
    return array


def array_to_image(array, encoding: str, header: Header) -> Image:
    """A (H, W) array to ``sensor_msgs/Image`` with the given encoding (little-endian, packed rows)."""
    if encoding not in IMAGE_ENCODINGS and encoding != "rgb8":
        raise ConversionError(f"encoding: expected one of {sorted(IMAGE_ENCODINGS) + ['rgb8']}, got {encoding!r}")
    dtype = np.dtype(np.uint8) if encoding == "rgb8" else IMAGE_ENCODINGS[encoding]
    array = np.ascontiguousarray(array, dtype=dtype.newbyteorder("<"))
    channels = 3 if encoding == "rgb8" else 1
    if array.ndim != (3 if channels == 3 else 2) or (channels == 3 and array.shape[2] != 3):
        raise ConversionError(f"array: expected shape (H, W{', 3' if channels == 3 else ''}) for {encoding}, "
                              f"got {array.shape}")
    message = Image(header=header, height=array.shape[0], width=array.shape[1], encoding=encoding,
                    is_bigendian=0, step=array.shape[1] * channels * dtype.itemsize)
    message.data = array.tobytes()
    return message


# -------------------------------------------------------------- calibration
def calibration_to_view(message: XRayCalibration) -> XRayView:
    """``femtrack/XRayCalibration`` (m) to an :class:`XRayView` (mm)."""
    try:
        return XRayView.from_detector(
            _point_mm(message.source), _point_mm(message.detector_origin),
            _vector(message.detector_u), _vector(message.detector_v),
            (message.pixel_spacing_u * MM_PER_M, message.pixel_spacing_v * MM_PER_M),
            (int(message.width), int(message.height)))
    except ValueError as error:
        raise ConversionError(f"calibration: {error}") from None


def view_to_calibration(view: XRayView, header: Header) -> XRayCalibration:
    """An :class:`XRayView` (mm) to ``femtrack/XRayCalibration`` (m)."""
    return XRayCalibration(
        header=header, source=_point_m(view.source), detector_origin=_point_m(view.detector_origin),
        detector_u=Vector3(x=float(view.detector_u[0]), y=float(view.detector_u[1]), z=float(view.detector_u[2])),
        detector_v=Vector3(x=float(view.detector_v[0]), y=float(view.detector_v[1]), z=float(view.detector_v[2])),
        pixel_spacing_u=float(view.pixel_spacing[0] / MM_PER_M),
        pixel_spacing_v=float(view.pixel_spacing[1] / MM_PER_M),
        width=int(view.image_size[0]), height=int(view.image_size[1]))


def view_to_camera_info(view: XRayView, header: Header) -> CameraInfo:
    """An :class:`XRayView` to ``sensor_msgs/CameraInfo`` (see the module docstring)."""
    intrinsic, rotation, translation = view.as_pinhole()
    projection = intrinsic @ np.column_stack([rotation, translation / MM_PER_M])
    return CameraInfo(header=header, width=int(view.image_size[0]), height=int(view.image_size[1]),
                      distortion_model="", d=[], k=intrinsic.ravel().tolist(), r=np.eye(3).ravel().tolist(),
                      p=projection.ravel().tolist())


def camera_info_to_view(message: CameraInfo, pixel_spacing_m: float) -> XRayView:
    """``sensor_msgs/CameraInfo`` (``p`` in the world frame, m) to an :class:`XRayView`.

    Parameters
    ----------
    message : CameraInfo
    pixel_spacing_m : float, m
        Detector pitch along ``u``: places the detector plane along the rays.
    """
    projection = np.asarray(message.p, dtype=float).reshape(3, 4).copy()
    if not np.all(np.isfinite(projection)):
        raise ConversionError("p: expected finite values, got NaN or infinite entries")
    projection[:, 3] *= MM_PER_M  # translation column: metres to mm
    try:
        return XRayView.from_projection_matrix(projection, (int(message.width), int(message.height)),
                                               pixel_spacing_m * MM_PER_M)
    except ValueError as error:
        raise ConversionError(f"camera_info: {error}") from None


# ---------------------------------------------------------------- landmarks
def landmarks_to_arrays(message: Landmarks, names) -> tuple[np.ndarray, np.ndarray]:
    """``femtrack/Landmarks`` to pixel arrays in the order of ``names``.

    A landmark may be clicked in one view only (NaN ``u, v`` in the other:
    hidden there) and any may be left out; how many are needed is the
    tracker's rule (:meth:`~femtrack_core.tracker.FemurTracker.initialise`).

    Returns
    -------
    pixels_a, pixels_b : (L, 2) float
        ``(u, v)`` in view a and view b; NaN rows where not clicked.

    Raises
    ------
    ConversionError
        For a duplicated or unknown landmark name, a view with one coordinate NaN or infinite, or a
        landmark clicked in no view.
    """
    by_name = {}
    for index, landmark in enumerate(message.landmarks):
        if landmark.name in by_name:
            raise ConversionError(f"landmarks[{index}].name: duplicated landmark {landmark.name!r}")
        values = (landmark.u_a, landmark.v_a, landmark.u_b, landmark.v_b)
        views = [values[:2], values[2:]]
        if (any(math.isinf(v) for v in values) or any(math.isnan(p[0]) != math.isnan(p[1]) for p in views)
                or all(math.isnan(p[0]) for p in views)):
            raise ConversionError(f"landmarks[{index}] ({landmark.name!r}): expected finite u, v in each view "
                                  f"where it is clicked (NaN u and v where hidden, not in both views), got {values}")
        by_name[landmark.name] = values
    unknown = sorted(set(by_name) - set(names))
    if unknown:
        raise ConversionError(f"landmarks: unknown landmark names {unknown}; expected names from {list(names)}")
    values = np.array([by_name.get(name, (math.nan,) * 4) for name in names], dtype=float)
    return values[:, :2], values[:, 2:]


def landmark_fit_to_state(state, names, ray_gaps_mm, residuals_mm, rms_mm: float) -> None:
    """Fill ``state``'s landmark fields (``femtrack/TrackerState``) from an initialisation's mm values (to m)."""
    state.landmark_names = list(names)
    state.landmark_ray_gaps = (np.asarray(ray_gaps_mm, dtype=float) / MM_PER_M).tolist()
    state.landmark_residuals = (np.asarray(residuals_mm, dtype=float) / MM_PER_M).tolist()
    state.landmark_rms = float(rms_mm) / MM_PER_M


def arrays_to_landmarks(names, pixels_a, pixels_b, header: Header) -> Landmarks:
    """Pixel arrays (L, 2) per view to ``femtrack/Landmarks``; a landmark clicked in neither view is left out.

    The inverse of :func:`landmarks_to_arrays`: NaN rows (not clicked in that
    view) become NaN ``u, v``; a landmark NaN in both views has no entry.
    """
    pixels_a, pixels_b = np.asarray(pixels_a, dtype=float), np.asarray(pixels_b, dtype=float)
    if pixels_a.shape != (len(names), 2) or pixels_b.shape != (len(names), 2):
        raise ConversionError(f"pixels_a, pixels_b: expected shape ({len(names)}, 2), "
                              f"got {pixels_a.shape} and {pixels_b.shape}")
    return Landmarks(header=header, landmarks=[
        Landmark(name=name, u_a=float(a[0]), v_a=float(a[1]), u_b=float(b[0]), v_b=float(b[1]))
        for name, a, b in zip(names, pixels_a, pixels_b) if not (np.isnan(a).all() and np.isnan(b).all())])


# -------------------------------------------------------------------- poses
def pose_to_msg(pose: SimilarityTransform) -> Pose:
    """Model-to-world pose (mm) to ``geometry_msgs/Pose`` (m, quaternion x, y, z, w); scale is not carried."""
    x, y, z, w = pose.as_quat()
    return Pose(position=_point_m(pose.translation), orientation=Quaternion(x=float(x), y=float(y), z=float(z),
                                                                              w=float(w)))


def covariance_to_msg(covariance) -> list:
    """Pose covariance (6, 6) in mm and rad to the 36 floats of ``PoseWithCovariance`` (m and rad).

    Parameters
    ----------
    covariance : (6, 6) float
        Order tx, ty, tz (mm), rx, ry, rz (rad, rotations about the parent
        frame's axes), as :class:`femtrack_core.tracker.FrameResult` gives it.

    Returns
    -------
    list of 36 float
        Row-major, translation block in m^2, cross terms in m rad.

    Raises
    ------
    ConversionError
        If ``covariance`` is not a finite (6, 6) array.
    """
    covariance = np.asarray(covariance, dtype=float)
    if covariance.shape != (6, 6) or not np.all(np.isfinite(covariance)):
        raise ConversionError(f"covariance: expected a finite (6, 6) array, got shape {covariance.shape}")
    units = np.array([1.0 / MM_PER_M] * 3 + [1.0] * 3)
    return (covariance * np.outer(units, units)).ravel().tolist()


def msg_to_pose(message: Pose, scale: float = 1.0) -> SimilarityTransform:
    """``geometry_msgs/Pose`` (m) plus a scale to a :class:`SimilarityTransform` (mm)."""
    quaternion = [message.orientation.x, message.orientation.y, message.orientation.z, message.orientation.w]
    norm = float(np.linalg.norm(quaternion))
    if not math.isfinite(norm) or abs(norm - 1.0) > 1e-3:
        raise ConversionError(f"orientation: expected a unit quaternion, got norm {norm:.6g}")
    try:
        return SimilarityTransform(Rotation.from_quat(quaternion), _point_mm(message.position), scale)
    except ValueError as error:
        raise ConversionError(f"pose: {error}") from None


# ---------------------------------------------------------- display outputs
def silhouette_to_msg(view_name: str, silhouette_pixels, contour_pixels, header: Header) -> Silhouette:
    """Projected silhouette and contour pixels ``(u, v)`` to ``femtrack/Silhouette``."""
    silhouette_pixels = np.asarray(silhouette_pixels, dtype=np.float32).reshape(-1, 2)
    contour_pixels = np.asarray(contour_pixels, dtype=np.float32).reshape(-1, 2)
    return Silhouette(header=header, view=view_name,
                      silhouette_u=_floats(silhouette_pixels[:, 0]), silhouette_v=_floats(silhouette_pixels[:, 1]),
                      contour_u=_floats(contour_pixels[:, 0]), contour_v=_floats(contour_pixels[:, 1]))


def _floats(values: np.ndarray) -> pyarray.array:
    """A float32[] field's value as an array.array: 20x faster than a list (5 ms for 10^4 points)."""
    return pyarray.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def mesh_points(vertices_mm, faces) -> list:
    """Model-frame vertices (V, 3) mm and faces (F, 3) to the 3 F corner points (m) of a TRIANGLE_LIST."""
    corners = np.asarray(vertices_mm, dtype=float)[np.asarray(faces)].reshape(-1, 3) / MM_PER_M
    return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in corners]


def mesh_to_marker(points, scale: float, header: Header, *, namespace: str = "femur",
                   rgba=(0.9, 0.85, 0.7, 1.0)) -> Marker:
    """A frame-locked ``visualization_msgs/Marker`` TRIANGLE_LIST of the model in its own frame.

    Parameters
    ----------
    points : list of Point
        The triangles' corners in the model frame, m (:func:`mesh_points`).
    scale : float
        The model's scale: the marker's ``scale`` (viewers scale the points by it).
    header : Header
        ``frame_id`` the model frame, whose pose is on ``/tf``: ``frame_locked``
        makes RViz2 and Foxglove move the bone with it at every new transform,
        so the (large) marker is only sent again when the shape or scale change.
    """
    marker = Marker(header=header, ns=namespace, id=0, type=Marker.TRIANGLE_LIST, action=Marker.ADD,
                    frame_locked=True)
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(scale)
    marker.color.r, marker.color.g, marker.color.b, marker.color.a = (float(c) for c in rgba)
    marker.points = points
    return marker


def transform_to_msg(transform: SimilarityTransform, header: Header, child_frame_id: str) -> TransformStamped:
    """The rigid part of ``child -> header.frame_id`` (mm) as ``geometry_msgs/TransformStamped`` (m).

    A tf transform has no scale: the caller folds a scale into the translations
    of the frames below (see :meth:`femtrack_ros.processing.FrameProcessor.process`).
    """
    x, y, z, w = transform.as_quat()
    translation = np.asarray(transform.translation, dtype=float) / MM_PER_M
    message = TransformStamped(header=header, child_frame_id=child_frame_id)
    message.transform.translation = Vector3(x=float(translation[0]), y=float(translation[1]),
                                            z=float(translation[2]))
    message.transform.rotation = Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))
    return message


def overlay_image(image, silhouette_pixels, contour_pixels) -> np.ndarray:
    """An (H, W, 3) uint8 picture: the X-ray in grey, contour green, silhouette red."""
    image = np.asarray(image)
    low, high = float(image.min()), float(image.max())
    if image.dtype == np.uint8 and (low, high) == (0.0, 255.0):
        grey = image  # already full range: no float pass over the image
    else:
        # float32 and in place: this runs on every frame at 30 Hz.
        grey = image.astype(np.float32)
        grey -= low
        grey *= 255.0 / (high - low) if high > low else 0.0
        grey = grey.astype(np.uint8)
    picture = np.empty(grey.shape + (3,), dtype=np.uint8)
    for channel in range(3):  # channel by channel: several times faster than a broadcast copy
        picture[:, :, channel] = grey
    for pixels, colour in ((contour_pixels, (0, 255, 0)), (silhouette_pixels, (255, 0, 0))):
        points = np.round(np.asarray(pixels, dtype=float).reshape(-1, 2)).astype(int)
        inside = ((points[:, 0] >= 0) & (points[:, 0] < image.shape[1])
                  & (points[:, 1] >= 0) & (points[:, 1] < image.shape[0]))
        picture[points[inside, 1], points[inside, 0]] = colour
    return picture


# ------------------------------------------------------------------ helpers
def _point_mm(point) -> np.ndarray:
    return np.array([point.x, point.y, point.z], dtype=float) * MM_PER_M


def _point_m(values) -> Point:
    return Point(x=float(values[0] / MM_PER_M), y=float(values[1] / MM_PER_M), z=float(values[2] / MM_PER_M))


def _vector(vector) -> np.ndarray:
    return np.array([vector.x, vector.y, vector.z], dtype=float)
