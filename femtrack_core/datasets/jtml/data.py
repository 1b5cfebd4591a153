"""The JTML data set on disk: frames, calibrations, implant surfaces and JointTrack's ``.jts`` pose files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.calibration_formats import read_camcal
from femtrack_core.datasets.shared_data import jtml_dir
from femtrack_core.transform import SimilarityTransform


#: JointTrack camera frame (x right, y up, z towards the source) to OpenCV's (x right, y down, z along the beam).
JT_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
#: Euler order of ``JT_EULER_312`` in scipy notation (intrinsic z, x', y'').
JT_EULER_SEQUENCE = "ZXY"
#: Column of each axis' angle in a ``JT_EULER_312`` row.
JT_ANGLE_COLUMN = {"z": 3, "x": 4, "y": 5}
N_CAMERAS = 2


def read_jts(path) -> np.ndarray:
    """A ``JT_EULER_312`` file as (N, 6): ``x, y, z`` mm, ``z_rot, x_rot, y_rot`` deg."""
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip() not in ("JT_EULER_312", "JTA_EULER_KINEMATICS"):
        raise ValueError(f"{path}: expected a JT_EULER_312 header, got {lines[:1]}")
    rows = [[float(value) for value in line.replace("\t", "").split(",") if value.strip()]
            for line in lines[2:] if line.strip()]
    table = np.array(rows)
    if table.ndim != 2 or table.shape[1] != 6:
        raise ValueError(f"{path}: expected 6 values per row, got shape {table.shape}")
    return table


def jts_to_world(row, view) -> SimilarityTransform:
    """One ``JT_EULER_312`` row of a camera's file as a model-to-world pose (module docstring).

    Parameters
    ----------
    row : (6,) float
        ``x, y, z`` mm, ``z_rot, x_rot, y_rot`` deg, in that camera's JointTrack frame.
    view : XRayView
        That camera's calibration.
    """
    row = as_array("row", row, (6,))
    in_camera = Rotation.from_euler(JT_EULER_SEQUENCE, row[3:6], degrees=True).as_matrix()
    return camera_to_world(in_camera, row[:3], view)


def camera_to_world(rotation, position, view) -> SimilarityTransform:
    """A model-to-JointTrack-camera pose as a model-to-world pose.

    Parameters
    ----------
    rotation : (3, 3) float
        Model frame to the camera's JointTrack frame.
    position : (3,) float, mm
        Model origin in that frame.
    view : XRayView
    """
    rotation = as_array("rotation", rotation, (3, 3))
    position = as_array("position", position, (3,))
    _, camera_rotation, camera_translation = view.as_pinhole()
    return SimilarityTransform(Rotation.from_matrix(camera_rotation.T @ JT_TO_OPENCV @ rotation),
                               camera_rotation.T @ (JT_TO_OPENCV @ position - camera_translation), 1.0)


def world_to_camera(pose: SimilarityTransform, view) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`camera_to_world`: ``(rotation (3, 3), position (3,) mm)`` in the camera's JT frame."""
    _, camera_rotation, camera_translation = view.as_pinhole()
    rotation = JT_TO_OPENCV @ camera_rotation @ pose.rotation.as_matrix()
    position = JT_TO_OPENCV @ (camera_rotation @ pose.translation + camera_translation)
    return rotation, position


def load(root=None):
    """``(views, poses per camera (2, N, 6), vertices (V, 3) mm, faces (F, 3))`` of the example."""
    import trimesh

    root = Path(root) if root else jtml_dir()
    if root is None:
        raise ValueError("root: the JTML data (../shared/data/jtml-biplane-tka) is absent")
    views = tuple(read_camcal(root / "Camcal" / f"Camcal{i}.txt") for i in range(1, N_CAMERAS + 1))
    poses = np.stack([read_jts(root / f"Cam{i}" / "fem_poses.jts") for i in range(1, N_CAMERAS + 1)])
    mesh = trimesh.load(root / "STLs" / "femur0.stl")
    return views, poses, np.asarray(mesh.vertices), np.asarray(mesh.faces)


def n_frames(root) -> int:
    """Number of image frames (``Cam1/frames/NNN.png``)."""
    return len(list((Path(root) / "Cam1" / "frames").glob("*.png")))


def image(root, camera: int, frame: int) -> np.ndarray:
    """Frame ``frame`` of camera ``camera`` (1 or 2) as a (1024, 1024) uint8 array."""
    from PIL import Image

    with Image.open(Path(root) / f"Cam{camera}" / "frames" / f"{frame:03d}.png") as picture:
        return np.asarray(picture)


def consistency(views, poses) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: distance (mm) and rotation angle (deg) between the two files' world poses, (N,) each."""
    distances, angles = [], []
    for row_1, row_2 in zip(poses[0], poses[1]):
        pose_1, pose_2 = jts_to_world(row_1, views[0]), jts_to_world(row_2, views[1])
        distances.append(np.linalg.norm(pose_1.translation - pose_2.translation))
        angles.append(np.degrees((pose_1.rotation.inv() * pose_2.rotation).magnitude()))
    return np.array(distances), np.array(angles)
