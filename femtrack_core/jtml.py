"""The JTML biplane example (``../shared/data/jtml-biplane-tka``): calibration, reference poses, checks.

``python -m femtrack_core.jtml [--frames 0 20 39] [-o docs/jtml]`` checks the
conventions below on the data and writes overlays of the reference poses'
silhouettes (``jtml_reference_frameNNN.png``).

World frame
-----------
Our world is the JTML calibrations' common frame: ``Camcal{1,2}.txt``
(:func:`femtrack_core.calibration_formats.read_camcal`, OpenCV pinhole
``x ~ K (R X + t)``, world mm; the world origin is ~1.3 m in front of each
source, presumably the calibration object).

Reference poses ``Cam{1,2}/fem_poses.jts``
------------------------------------------
``JT_EULER_312``: two header lines, then one row per time step:
``x, y, z`` (mm), ``z_rot, x_rot, y_rot`` (deg). Each file is in **its own
camera's JointTrack frame**: origin at the X-ray source, x along image columns,
y *up* the image, z from the object towards the source (objects have z < 0),
i.e. the OpenCV camera frame with y and z negated (:data:`JT_TO_OPENCV`).
JTML's own reader (``jtsFunctions.read``, JTML repository) builds the rotation
as ``Rz(z_rot) Rx(x_rot) Ry(y_rot)`` (intrinsic z-x'-y'', "312"), implant
model frame to camera frame; :func:`jts_to_world` uses that.

What was verified and what was not (numbers from ``python -m femtrack_core.jtml``):

* translation: the implant origin of ``Cam1`` and of ``Cam2`` map to the same
  world point through their calibrations to < 0.001 mm in every frame: the
  camera-frame convention above is right for positions;
* rotation: **not consistent**. Taken to the world as above, the two files'
  rotations of the same frame differ by 69--94 deg (261 frames). Of the other
  conventions tried (12 Euler orders, intrinsic or extrinsic, either
  direction, each of the 24 axis permutations of the camera frame), the best
  still differ by 3 deg at frame 0 and 18 deg at frame 39: the difference
  drifts, so no fixed convention reconciles them. The silhouettes of both
  files' poses sit on the implant in both images but do not follow its
  outline (``jtml_reference_frame000.png``: Cam1's pose red, Cam2's blue; an
  orientation error of the order of 90 deg about the image vertical). The
  reference rotations are therefore not usable as a reference yet; see
  ``docs/jtml/README.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core.calibration_formats import read_camcal
from femtrack_core.shared_data import REPO_ROOT, jtml_dir
from femtrack_core.transform import SimilarityTransform

#: JointTrack camera frame (x right, y up, z towards the source) to OpenCV's (x right, y down, z along the beam).
JT_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
#: Euler order of ``JT_EULER_312`` in scipy notation (intrinsic z, x', y'').
JT_EULER_SEQUENCE = "ZXY"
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
    row = np.asarray(row, dtype=float)
    _, rotation, translation = view.as_pinhole()
    in_camera = Rotation.from_euler(JT_EULER_SEQUENCE, row[3:6], degrees=True).as_matrix()
    world_rotation = rotation.T @ JT_TO_OPENCV @ in_camera
    world_translation = rotation.T @ (JT_TO_OPENCV @ row[:3] - translation)
    return SimilarityTransform(Rotation.from_matrix(world_rotation), world_translation, 1.0)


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


def overlay(picture, outlines) -> np.ndarray:
    """An RGB (H, W, 3) uint8 copy of a grey image with outlines (list of ((K, 2) px, (r, g, b))) drawn."""
    rgb = np.repeat(np.asarray(picture, dtype=np.uint8)[..., None], 3, axis=2)
    for pixels, colour in outlines:
        points = np.round(pixels).astype(int)
        inside = (points[:, 0] >= 0) & (points[:, 0] < rgb.shape[1]) & (points[:, 1] >= 0) & (points[:, 1] < rgb.shape[0])
        rgb[points[inside, 1], points[inside, 0]] = colour
    return rgb


def main(argv=None) -> int:
    from PIL import Image

    from femtrack_core.contours import mask_outline, render_mask

    parser = argparse.ArgumentParser(prog="python -m femtrack_core.jtml", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[0, 20, 39])
    parser.add_argument("-o", "--output", default=str(REPO_ROOT / "docs" / "jtml"))
    arguments = parser.parse_args(argv)
    root = jtml_dir()
    if root is None:
        print("jtml: ../shared/data/jtml-biplane-tka is absent", file=sys.stderr)
        return 1
    views, poses, vertices, faces = load(root)
    distances, angles = consistency(views, poses)
    print(f"Cam1 vs Cam2 reference poses in the world, {len(distances)} frames:")
    print(f"  position difference: max {distances.max():.4f} mm")
    print(f"  rotation difference: {angles.min():.1f} .. {angles.max():.1f} deg")
    output = Path(arguments.output)
    output.mkdir(parents=True, exist_ok=True)
    colours = ((255, 0, 0), (0, 160, 255))  # Cam1's pose red, Cam2's blue
    for frame in arguments.frames:
        panels = []
        for camera, view in enumerate(views, start=1):
            outlines = []
            for source, colour in enumerate(colours):
                world = jts_to_world(poses[source, frame], views[source]).apply(vertices)
                outlines.append((mask_outline(render_mask(world, faces, view, supersample=1)), colour))
            panels.append(overlay(image(root, camera, frame), outlines))
        path = output / f"jtml_reference_frame{frame:03d}.png"
        Image.fromarray(np.concatenate(panels, axis=1)).resize((1024, 512)).save(path)
        print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
