"""The JTML biplane example (``../shared/data/jtml-biplane-tka``): tracking a femoral implant, checking JTML's poses.

``python -m femtrack_core.jtml`` (``make jtml``) tracks the femoral component
``STLs/femur0.stl`` through the 40 biplane frames with both tracker modes,
establishes the pose convention of JTML's reference poses
``Cam{1,2}/fem_poses.jts`` against the images, compares the two trackers and
writes ``docs/jtml/README.md`` (every number in it), overlays of our tracked
silhouette and our poses as CSV. See ``--help`` for the stated parameters.

World frame
-----------
Our world is the JTML calibrations' common frame: ``Camcal{1,2}.txt``
(:func:`femtrack_core.calibration_formats.read_camcal`, OpenCV pinhole
``x ~ K (R X + t)``, world mm; the world origin is ~1.3 m in front of each
source, presumably the calibration object).

Reference poses ``Cam{1,2}/fem_poses.jts``
------------------------------------------
``JT_EULER_312``: two header lines, then one row per time step (row ``i`` is
frame ``i``; the files have more rows than there are frames): ``x, y, z``
(mm), ``z_rot, x_rot, y_rot`` (deg). Each file is in **its own camera's
JointTrack frame**: origin at the X-ray source, x along image columns, y *up*
the image, z from the object towards the source (objects have z < 0), i.e.
the OpenCV camera frame with y and z negated (:data:`JT_TO_OPENCV`). JTML's
own reader (``jtsFunctions.read``) and renderer build the rotation as
``Rz(z_rot) Rx(x_rot) Ry(y_rot)`` (intrinsic z-x'-y'', "312"), implant model
frame (the STL's) to camera frame; :func:`jts_to_world` uses that.

The positions of both files are right: they agree with each other through the
calibrations and with the implant in the images. The rotations are not: the
command tests every Euler axis order (an extrinsic reading is the intrinsic
one of the reversed order), either direction, and a constant rotation offset
on the camera or on the model side, against the implant's orientation that
our tracker finds in the images; and, free of any convention, the angle the
implant turns between frames (a constant change of convention cannot change
it). ``docs/jtml/README.md`` has the numbers.

Tracking the implant
--------------------
* **Model**: the STL (73k triangles, not watertight) is reduced by quadric
  edge collapse (:func:`decimate`, Garland & Heckbert) to ``--mesh-faces``
  triangles (cached in ``out/jtml``) and becomes a zero-mode
  :class:`~femtrack_core.ssm.ShapeModel` (a known shape: scale 1 in default
  mode), model origin at the vertex centroid (:class:`Implant`).
* **Polarity**: the metal is *dark* on these radiographs; the default mode's
  edge-polarity filter expects a bright object, so the images are inverted
  (``max - image``) before tracking (``--polarity dark``).
* **Masks** passed to :meth:`~femtrack_core.tracker.FemurTracker.track_images`:
  the circular field of view (:func:`fov_mask`: a circle fitted to the edge of
  the exposed disc of each camera's frame 0, shrunk by a margin) intersected with a thin band around
  the outline of the dark region that the predicted implant overlaps
  (:func:`implant_region`, :func:`outline_mask`; the threshold a quarter of
  the way from the grey level inside the predicted implant to that just
  outside it, :func:`level_threshold`). The band keeps the edges of the tibial
  component, the beads, bone and soft tissue out; the tracker's own band
  around the predicted silhouette and (default mode) its polarity test act
  inside it.
* **Support**: most of the implant's contour generators are
  folds inside its own projection (box cuts, pegs, the inner surface), which
  an X-ray of solid metal does not show; the tracker's ``min_support`` is set
  to ``--min-support`` accordingly.
* **Frame 0**: the landmarks file ``docs/jtml/landmarks_frame000.yaml``
  (:data:`IMPLANT_LANDMARK_NAMES`, read by
  :func:`femtrack_core.pose_export.read_landmarks`) and
  :meth:`~femtrack_core.tracker.FemurTracker.initialise`. The file was made by
  ``--write-landmarks``: the landmarks projected from the pose that
  :func:`search_pose` (a global search over all orientations, independent of
  JTML's rotations) and the default-mode tracker establish at frame 0.
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import itertools
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.calibration_formats import read_camcal
from femtrack_core.shared_data import REPO_ROOT, jtml_dir
from femtrack_core.transform import SimilarityTransform

#: JointTrack camera frame (x right, y up, z towards the source) to OpenCV's (x right, y down, z along the beam).
JT_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
#: Euler order of ``JT_EULER_312`` in scipy notation (intrinsic z, x', y'').
JT_EULER_SEQUENCE = "ZXY"
#: Column of each axis' angle in a ``JT_EULER_312`` row.
JT_ANGLE_COLUMN = {"z": 3, "x": 4, "y": 5}
N_CAMERAS = 2
#: Landmarks of the implant (:func:`implant_landmark_vertices`), in the STL's axes: x medio-lateral,
#: y antero-posterior, z proximal.
IMPLANT_LANDMARK_NAMES = ("distal_condyle_x_neg", "distal_condyle_x_pos", "posterior_condyle_x_neg",
                          "posterior_condyle_x_pos", "anterior_flange_tip", "side_x_neg", "side_x_pos")
#: Where the decimated implant meshes are cached (git-ignored).
DEFAULT_CACHE_DIR = REPO_ROOT / "out" / "jtml"
DEFAULT_OUTPUT_DIR = REPO_ROOT / "docs" / "jtml"
DEFAULT_LANDMARKS = DEFAULT_OUTPUT_DIR / "landmarks_frame000.yaml"
MODES = ("default", "paper")
POLARITIES = ("dark", "bright")


@dataclass(frozen=True)
class Settings:
    """The stated parameters of the command (``--help`` names them).

    Attributes
    ----------
    polarity : {"dark", "bright"}
        Brightness of the implant on the radiographs; ``"dark"`` inverts the
        images (``max - image``) before tracking.
    mesh_faces : int
        Triangles of the decimated implant mesh.
    fov_threshold : float, grey level
        Pixels brighter than this belong to the exposed field of view.
    fov_margin_px : float, px
        The fitted field-of-view circle is shrunk by this much.
    level_fraction : float
        :func:`level_threshold`: the implant's region is darker than its grey
        level plus this fraction of the step to its surroundings' (low: the
        region must not leak into dark bone next to the metal; the outline
        moves inwards by only a pixel or two, well inside ``outline_width_px``).
    level_margin_px, level_ring_px : float, px
        :func:`level_threshold`: the implant's grey level is the median
        inside the predicted projection eroded by ``level_margin_px``, the
        surroundings' the median of the ring ``level_margin_px`` to
        ``level_margin_px + level_ring_px`` outside it.
    search_radius_px : float, px
        Frame 0's global search: the implant region is the dark component
        overlapping most a disc of this radius around the projected seed
        position, dark meaning below Otsu's threshold of the disc's pixels.
    outline_width_px : float, px
        Edges are kept within this distance of that region's outline.
    min_support : float
        The tracker's ``min_support`` (module docstring).
    search_rotations : int
        Orientations of the global search at frame 0 (:func:`search_pose`).
    seed : int
        Seed of the global search and of the tracker's GA.
    """

    polarity: str = "dark"
    mesh_faces: int = 12000
    fov_threshold: float = 10.0
    fov_margin_px: float = 10.0
    level_fraction: float = 0.25
    level_margin_px: float = 3.0
    level_ring_px: float = 8.0
    search_radius_px: float = 100.0
    outline_width_px: float = 5.0
    min_support: float = 0.1
    search_rotations: int = 20000
    seed: int = 0

    def __post_init__(self):
        if self.polarity not in POLARITIES:
            raise ValueError(f"polarity: expected one of {POLARITIES}, got {self.polarity!r}")
        positive_int("mesh_faces", self.mesh_faces)
        positive("fov_threshold", self.fov_threshold)
        if not self.fov_margin_px >= 0:
            raise ValueError(f"fov_margin_px: expected a number >= 0, got {self.fov_margin_px!r}")
        if not 0.0 < self.level_fraction < 1.0:
            raise ValueError(f"level_fraction: expected a number in (0, 1), got {self.level_fraction!r}")
        if not self.level_margin_px >= 0:
            raise ValueError(f"level_margin_px: expected a number >= 0, got {self.level_margin_px!r}")
        positive("level_ring_px", self.level_ring_px)
        positive("search_radius_px", self.search_radius_px)
        positive("outline_width_px", self.outline_width_px)
        if not 0.0 <= self.min_support <= 1.0:
            raise ValueError(f"min_support: expected a number in [0, 1], got {self.min_support!r}")
        positive_int("search_rotations", self.search_rotations)


# --------------------------------------------------------------------- data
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


# --------------------------------------------------------------------- mesh
def decimate(vertices, faces, n_faces: int, *, min_cosine: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error edge collapse (Garland & Heckbert 1997) of a triangle mesh.

    Each vertex carries the area-weighted sum of its faces' plane quadrics;
    the edge whose merged vertex (at the quadric's minimum, else the better of
    its end points and midpoint) adds the least squared distance to those
    planes is collapsed first. A collapse is refused if it would make the mesh
    non-manifold (link condition), flip or degenerate a triangle (normal turns
    by more than ``arccos(min_cosine)``), or move a boundary vertex.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    faces : (F, 3) int
        Manifold triangles (each edge shared by at most two).
    n_faces : int
        Stop when at most this many triangles are left (or no collapse is allowed).
    min_cosine : float
        Smallest cosine between a triangle's normal before and after a collapse.

    Returns
    -------
    vertices : (V', 3) float, mm
    faces : (F', 3) int
    """
    vertices = np.array(as_array("vertices", vertices, (None, 3)))
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu" or len(faces) == 0:
        raise ValueError(f"faces: expected (F, 3) integer vertex ids with F >= 1, got {faces.shape} {faces.dtype}")
    faces = faces.astype(np.int64)
    n_faces = positive_int("n_faces", n_faces)
    count = len(vertices)
    corner_a, corner_b, corner_c = (vertices[faces[:, i]] for i in range(3))
    normal = _cross(corner_b - corner_a, corner_c - corner_a)
    double_area = np.linalg.norm(normal, axis=1)
    unit = normal / np.maximum(double_area, 1e-300)[:, None]
    plane = np.column_stack([unit, -np.einsum("ij,ij->i", unit, corner_a)])
    quadric = np.zeros((count, 4, 4))
    for corner in range(3):
        np.add.at(quadric, faces[:, corner], 0.5 * double_area[:, None, None] * plane[:, :, None] * plane[:, None, :])
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    locked = np.zeros(count, dtype=bool)
    locked[unique[counts != 2].ravel()] = True
    face_list = faces.tolist()
    alive_face = np.ones(len(faces), dtype=bool)
    vertex_faces = [set() for _ in range(count)]
    for index, face in enumerate(face_list):
        for vertex in face:
            vertex_faces[vertex].add(index)
    stamp = [0] * count
    alive = [True] * count
    interior = unique[(counts == 2) & ~locked[unique].any(axis=1)]
    error, position = _collapse_costs(quadric, vertices, interior[:, 0], interior[:, 1])
    heap = [(e, u, w, 0, 0, p) for e, (u, w), p in zip(error.tolist(), interior.tolist(), position.tolist())]
    heapq.heapify(heap)
    remaining = len(faces)
    while remaining > n_faces and heap:
        _, keep, drop, stamp_keep, stamp_drop, target = heapq.heappop(heap)
        if not (alive[keep] and alive[drop]) or stamp[keep] != stamp_keep or stamp[drop] != stamp_drop:
            continue
        faces_keep, faces_drop = vertex_faces[keep], vertex_faces[drop]
        shared = faces_keep & faces_drop
        if len(shared) != 2:
            continue
        ring_keep = {x for f in faces_keep for x in face_list[f]}
        ring_drop = {x for f in faces_drop for x in face_list[f]}
        if ring_keep & ring_drop != {x for f in shared for x in face_list[f]}:
            continue  # the link condition: the collapse would pinch the surface
        moved = list((faces_keep | faces_drop) - shared)
        triangles = np.array([face_list[f] for f in moved])
        before = vertices[triangles]
        after = before.copy()
        after[(triangles == keep) | (triangles == drop)] = target
        normal_before = _cross(before[:, 1] - before[:, 0], before[:, 2] - before[:, 0])
        normal_after = _cross(after[:, 1] - after[:, 0], after[:, 2] - after[:, 0])
        length_after = np.sqrt((normal_after ** 2).sum(axis=1))
        if np.any(length_after < 1e-12) or np.any((normal_before * normal_after).sum(axis=1)
                                                  < min_cosine * np.sqrt((normal_before ** 2).sum(axis=1))
                                                  * length_after):
            continue
        for f in shared:
            alive_face[f] = False
            for x in face_list[f]:
                vertex_faces[x].discard(f)
        remaining -= len(shared)
        for f in faces_drop:
            face_list[f] = [keep if x == drop else x for x in face_list[f]]
        faces_keep |= faces_drop
        vertex_faces[drop] = set()
        alive[drop] = False
        vertices[keep] = target
        quadric[keep] += quadric[drop]
        stamp[keep] += 1
        neighbours = np.array(sorted({x for f in faces_keep for x in face_list[f]} - {keep}))
        neighbours = neighbours[~locked[neighbours]]
        if len(neighbours):
            error, position = _collapse_costs(quadric, vertices, np.full(len(neighbours), keep), neighbours)
            for e, x, p in zip(error.tolist(), neighbours.tolist(), position.tolist()):
                heapq.heappush(heap, (e, keep, x, stamp[keep], stamp[x], p))
    kept = np.array([face_list[f] for f in np.flatnonzero(alive_face)])
    used = np.unique(kept)
    remap = np.full(count, -1)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[kept]


def _collapse_costs(quadric, vertices, keep, drop) -> tuple[np.ndarray, np.ndarray]:
    """Quadric error (mm^2 x area) and position of merging each vertex pair, (P,) and (P, 3)."""
    merged = quadric[keep] + quadric[drop]
    linear, rhs = merged[:, :3, :3], -merged[:, :3, 3]
    scale = np.maximum(np.abs(linear).max(axis=(1, 2)), 1e-300)
    solvable = np.abs(np.linalg.det(linear)) > 1e-9 * scale ** 3
    candidates = np.stack([0.5 * (vertices[keep] + vertices[drop]), vertices[keep], vertices[drop]], axis=1)
    if np.any(solvable):
        candidates[solvable, 0] = np.linalg.solve(linear[solvable], rhs[solvable][..., None])[..., 0]
    homogeneous = np.concatenate([candidates, np.ones(candidates.shape[:2] + (1,))], axis=2)
    errors = np.einsum("pki,pij,pkj->pk", homogeneous, merged, homogeneous)
    best = np.argmin(errors, axis=1)
    rows = np.arange(len(keep))
    return errors[rows, best], candidates[rows, best]


def _cross(a, b) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (cheaper than ``np.cross`` on small arrays)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


@dataclass(frozen=True)
class Implant:
    """The femoral component as a tracker model.

    Attributes
    ----------
    model : ShapeModel
        Zero-mode model of the decimated STL; model frame = the STL's axes
        with the origin at :attr:`centroid`; landmarks
        :data:`IMPLANT_LANDMARK_NAMES`.
    centroid : (3,) float, mm
        STL-frame position of the model origin (the vertex centroid).
    """

    model: object
    centroid: np.ndarray

    @property
    def stl_vertices(self) -> np.ndarray:
        """Decimated vertices in the STL frame, (V, 3) mm."""
        return self.model.mean + self.centroid

    def stl_pose(self, pose: SimilarityTransform) -> SimilarityTransform:
        """A tracker pose (model frame to world) as the STL frame's pose (what JTML reports)."""
        return pose * SimilarityTransform(Rotation.identity(), -self.centroid, 1.0)

    def model_pose(self, stl_pose: SimilarityTransform) -> SimilarityTransform:
        """The inverse of :meth:`stl_pose`."""
        return stl_pose * SimilarityTransform(Rotation.identity(), self.centroid, 1.0)


def implant_landmark_vertices(vertices) -> np.ndarray:
    """Vertex ids of :data:`IMPLANT_LANDMARK_NAMES` on a femoral component in its STL axes.

    Distal condyles: lowest z on either side of x = 0; posterior condyles:
    extreme y (the side opposite the anterior flange) on either side; the
    anterior flange's tip: highest z; the sides: extreme x.

    Parameters
    ----------
    vertices : (V, 3) float, mm

    Returns
    -------
    ids : (7,) int
    """
    vertices = as_array("vertices", vertices, (None, 3))
    x, y, z = vertices.T
    flange = int(np.argmax(z))
    # The posterior direction is away from the flange along y.
    posterior = -np.sign(y[flange] - np.median(y))
    sides = (x < 0, x >= 0)
    ids = [np.flatnonzero(side)[np.argmin(z[side])] for side in sides]
    ids += [np.flatnonzero(side)[np.argmax(posterior * y[side])] for side in sides]
    ids += [flange, int(np.argmin(x)), int(np.argmax(x))]
    return np.array(ids, dtype=np.int64)


def load_implant(vertices, faces, n_faces: int, *, cache_dir=DEFAULT_CACHE_DIR) -> Implant:
    """The decimated implant model (:class:`Implant`), cached as ``.npz`` under ``cache_dir``.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        The STL's vertices.
    faces : (F, 3) int
    n_faces : int
        Triangles of the decimated mesh (:func:`decimate`).
    cache_dir : path or None
        Folder of the cache (``None``: no cache); the file is named by a hash
        of the mesh and ``n_faces``.
    """
    from femtrack_core.ssm import ShapeModel

    vertices = as_array("vertices", vertices, (None, 3))
    faces = np.asarray(faces)
    n_faces = positive_int("n_faces", n_faces)
    digest = hashlib.sha1(vertices.tobytes() + faces.astype(np.int64).tobytes()).hexdigest()[:12]
    path = Path(cache_dir) / f"implant_{digest}_{n_faces}.npz" if cache_dir is not None else None
    if path is not None and path.is_file():
        with np.load(path) as cached:
            reduced_vertices, reduced_faces = cached["vertices"], cached["faces"]
    else:
        reduced_vertices, reduced_faces = decimate(vertices, faces, n_faces)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, vertices=reduced_vertices, faces=reduced_faces)
    centroid = reduced_vertices.mean(axis=0)
    model = ShapeModel(reduced_vertices - centroid, np.zeros((0, len(reduced_vertices), 3)), np.zeros(0),
                       reduced_faces, IMPLANT_LANDMARK_NAMES, implant_landmark_vertices(reduced_vertices),
                       ("femur0",), {"source": "jtml-biplane-tka STLs/femur0.stl (BSD-3)",
                                     "decimation": f"quadric edge collapse to {n_faces} faces"})
    return Implant(model, centroid)


# ------------------------------------------------------------------- images
def tracking_image(picture, polarity: str) -> np.ndarray:
    """The image the tracker sees: ``max - picture`` for a dark implant (``"dark"``), else ``picture``; (H, W) float."""
    picture = as_array("picture", picture, (None, None))
    if polarity not in POLARITIES:
        raise ValueError(f"polarity: expected one of {POLARITIES}, got {polarity!r}")
    return picture.max() - picture if polarity == "dark" else picture


def fov_mask(picture, *, threshold: float = Settings.fov_threshold,
             margin_px: float = Settings.fov_margin_px) -> tuple[np.ndarray, tuple]:
    """The circular field of view of an image intensifier radiograph.

    The exposed disc is the largest connected region brighter than
    ``threshold`` (holes filled); a circle is fitted (algebraic least squares)
    to its boundary pixels. The mask is the circle shrunk by ``margin_px``
    and, within it, the pixels at least ``margin_px`` from any unexposed one
    (a collimator blade cuts into the disc), so that neither the dark
    surround nor the disc's rim reaches the edge detector.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph (grey levels).
    threshold : float, grey level
    margin_px : float, px

    Returns
    -------
    mask : (H, W) bool
        The field of view.
    circle : (float, float, float)
        Fitted centre ``(u, v)`` and radius, px (before shrinking).
    """
    picture = as_array("picture", picture, (None, None))
    if not margin_px >= 0:
        raise ValueError(f"margin_px: expected a number >= 0, got {margin_px!r}")
    labels, count = ndimage.label(ndimage.binary_opening(picture > threshold, iterations=2))
    if count == 0:
        raise ValueError(f"picture: no pixel brighter than threshold={threshold!r}")
    disc = ndimage.binary_fill_holes(labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    rows, cols = np.nonzero(disc & ~ndimage.binary_erosion(disc))
    design = np.column_stack([cols, rows, np.ones(len(cols))])
    (a, b, c), *_ = np.linalg.lstsq(design, cols.astype(float) ** 2 + rows.astype(float) ** 2, rcond=None)
    centre_u, centre_v = a / 2.0, b / 2.0
    radius = float(np.sqrt(c + centre_u ** 2 + centre_v ** 2))
    v, u = np.mgrid[:picture.shape[0], :picture.shape[1]]
    mask = ((u - centre_u) ** 2 + (v - centre_v) ** 2 <= max(radius - margin_px, 0.0) ** 2) \
        & (ndimage.distance_transform_edt(disc) > margin_px)
    return mask, (float(centre_u), float(centre_v), radius)


def level_threshold(picture, fov, expected, *, fraction: float = Settings.level_fraction,
                    margin_px: float = Settings.level_margin_px, ring_px: float = Settings.level_ring_px) -> float:
    """Grey level ``fraction`` of the way from the implant's to its immediate surroundings'.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph.
    fov : (H, W) bool
        Field of view (:func:`fov_mask`).
    expected : (H, W) bool
        Where the implant is expected (e.g. the predicted pose's projection).
    fraction : float
        In (0, 1).
    margin_px, ring_px : float, px
        The implant's level is the median inside ``expected`` eroded by
        ``margin_px``, the surroundings' the median of the field-of-view ring
        from ``margin_px`` to ``margin_px + ring_px`` outside it (medians: a
        prediction a few pixels off barely moves them).

    Returns
    -------
    threshold : float, grey level (NaN if either part is empty)
    """
    picture = as_array("picture", picture, (None, None))
    expected = _as_mask("expected", expected, picture.shape)
    fov = _as_mask("fov", fov, picture.shape)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction: expected a number in (0, 1), got {fraction!r}")
    if not margin_px >= 0:
        raise ValueError(f"margin_px: expected a number >= 0, got {margin_px!r}")
    ring_px = positive("ring_px", ring_px)
    outside = ndimage.distance_transform_edt(~expected)
    inside = ndimage.distance_transform_edt(expected)
    core = (inside > margin_px) & fov
    ring = (outside > margin_px) & (outside <= margin_px + ring_px) & fov
    if not np.any(core) or not np.any(ring):
        return float("nan")
    level, surroundings = float(np.median(picture[core])), float(np.median(picture[ring]))
    return level + fraction * (surroundings - level)


def implant_region(picture, fov, expected, threshold: float, *, polarity: str = "dark") -> np.ndarray:
    """The implant's region: the connected darker (or brighter) component that overlaps ``expected`` most.

    Parameters
    ----------
    picture : (H, W) array
        The raw radiograph.
    fov : (H, W) bool
        Field of view (:func:`fov_mask`); the region stays inside it.
    expected : (H, W) bool
        Where the implant is expected.
    threshold : float, grey level
        E.g. :func:`level_threshold`.
    polarity : {"dark", "bright"}

    Returns
    -------
    region : (H, W) bool
        The component with its holes filled; all False if none overlaps ``expected``.
    """
    picture = as_array("picture", picture, (None, None))
    expected = _as_mask("expected", expected, picture.shape)
    fov = _as_mask("fov", fov, picture.shape)
    if polarity not in POLARITIES:
        raise ValueError(f"polarity: expected one of {POLARITIES}, got {polarity!r}")
    labels, _ = ndimage.label(((picture < threshold) if polarity == "dark" else (picture > threshold)) & fov)
    overlap = np.bincount(labels[expected], minlength=labels.max() + 1)
    overlap[0] = 0
    if not np.any(overlap):
        return np.zeros(picture.shape, dtype=bool)
    return ndimage.binary_fill_holes(labels == np.argmax(overlap))


def _as_mask(name: str, mask, shape) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)} (the picture's), got {mask.shape}")
    return mask.astype(bool)


def outline_mask(region, width_px: float) -> np.ndarray:
    """Pixels within ``width_px`` of a region's outline, (H, W) bool."""
    region = np.asarray(region, dtype=bool)
    width_px = positive("width_px", width_px)
    outline = region & ~ndimage.binary_erosion(region)
    if not np.any(outline):
        return np.zeros(region.shape, dtype=bool)
    return ndimage.distance_transform_edt(~outline) <= width_px


# ------------------------------------------------------------ global search
def splat_iou(points, rotations, translations, projection, target, cell_px: int) -> np.ndarray:
    """IoU of point clouds' projections (as covered cells) with a target region, for many poses.

    Parameters
    ----------
    points : (K, 3) float, mm
        Samples of the model (model frame).
    rotations : (B, 3, 3) float
        Model to world.
    translations : (B, 3) float, mm
    projection : (3, 4) float
        The view's projection matrix.
    target : (H / cell_px, W / cell_px) bool
        The region on the grid of ``cell_px`` x ``cell_px`` pixel cells.
    cell_px : int

    Returns
    -------
    iou : (B,) float
    """
    points = as_array("points", points, (None, 3))
    rotations = as_array("rotations", rotations, (None, 3, 3))
    translations = as_array("translations", translations, (len(rotations), 3))
    projection = as_array("projection", projection, (3, 4))
    target = np.asarray(target, dtype=bool)
    world = np.einsum("bij,kj->bki", rotations, points) + translations[:, None, :]
    homogeneous = world @ projection[:, :3].T + projection[:, 3]
    cells = np.floor((homogeneous[..., :2] / homogeneous[..., 2:] + 0.5) / cell_px).astype(np.int64)
    rows, cols = target.shape
    valid = (cells[..., 0] >= 0) & (cells[..., 0] < cols) & (cells[..., 1] >= 0) & (cells[..., 1] < rows) \
        & (homogeneous[..., 2] > 0)
    batch = np.broadcast_to(np.arange(len(rotations))[:, None], valid.shape)
    covered = np.zeros((len(rotations), rows, cols), dtype=bool)
    covered[batch[valid], cells[..., 1][valid], cells[..., 0][valid]] = True
    intersection = (covered & target).sum(axis=(1, 2))
    union = (covered | target).sum(axis=(1, 2))
    return intersection / np.maximum(union, 1)


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`search_pose`.

    Attributes
    ----------
    pose : SimilarityTransform
        Best STL-frame pose (model to world).
    iou : float
        Its mean IoU over the views at the finest grid.
    candidates : int
        Distinct orientations refined.
    elapsed : float, s
    """

    pose: SimilarityTransform
    iou: float
    candidates: int
    elapsed: float


def search_pose(views, regions, stl_points, position, *, n_rotations: int = Settings.search_rotations,
                seed: int = 0, batch: int = 250, n_candidates: int = 4,
                distinct_deg: float = 20.0) -> SearchResult:
    """A global search of the implant's orientation: best overlap of its projections with the implant regions.

    Uniform random orientations (``n_rotations``) with the STL origin at
    ``position`` are scored by the mean IoU over the views of the projected
    surface samples (covered 8 x 8 px cells) with the regions; the best
    ``n_candidates`` orientations at least ``distinct_deg`` apart are refined
    in all six degrees of freedom by a shrinking random local search on 4 x 4
    px cells (``batch`` trials per step, steps 8, 4, 2, 1, 0.5 deg and half
    as many mm). Nothing here uses a reference rotation.

    Parameters
    ----------
    views : (XRayView, XRayView)
    regions : ((H, W) bool, (H, W) bool)
        The implant's region in each view (:func:`implant_region`).
    stl_points : (K, 3) float, mm
        Samples of the implant's surface, STL frame (8000 of them are used
        for the coarse scores, up to 12000 for the refinement).
    position : (3,) float, mm
        World position of the STL origin to start from.
    n_rotations, seed, batch, n_candidates : int
    distinct_deg : float, deg

    Returns
    -------
    SearchResult
    """
    started = time.perf_counter()
    position = as_array("position", position, (3,))
    stl_points = as_array("stl_points", stl_points, (None, 3))
    rng = np.random.default_rng(seed)
    projections = [view.as_projection_matrix() for view in views]

    def grid(region, cell_px):
        height, width = region.shape
        trimmed = region[:height - height % cell_px, :width - width % cell_px]
        return trimmed.reshape(height // cell_px, cell_px, width // cell_px, cell_px).mean(axis=(1, 3)) > 0.5

    grids = {cell_px: [grid(np.asarray(region, dtype=bool), cell_px) for region in regions] for cell_px in (8, 4)}

    def score(rotations, translations, cell_px, points):
        return np.mean([splat_iou(points, rotations, translations, projection, target, cell_px)
                        for projection, target in zip(projections, grids[cell_px])], axis=0)

    shuffled = stl_points[rng.permutation(len(stl_points))]
    coarse_points, fine_points = shuffled[:8000], shuffled[:12000]
    rotations = Rotation.random(n_rotations, random_state=rng)
    matrices = rotations.as_matrix()
    scores = np.concatenate([score(matrices[i:i + batch], np.broadcast_to(position, (len(matrices[i:i + batch]), 3)),
                                   8, coarse_points) for i in range(0, n_rotations, batch)])
    chosen = []
    for index in np.argsort(-scores):
        if all(np.degrees((rotations[index].inv() * rotations[other]).magnitude()) > distinct_deg for other in chosen):
            chosen.append(index)
        if len(chosen) == n_candidates:
            break
    best_pose, best_score = None, -np.inf
    for index in chosen:
        rotation, translation = rotations[index], position.copy()
        current = score(rotation.as_matrix()[None], translation[None], 4, fine_points)[0]
        for step in (8.0, 4.0, 2.0, 1.0, 0.5):
            trial_rotations = Rotation.from_rotvec(rng.normal(0.0, np.radians(step), (batch, 3))) * rotation
            trial_translations = translation + rng.normal(0.0, step / 2.0, (batch, 3))
            trial = score(trial_rotations.as_matrix(), trial_translations, 4, fine_points)
            if trial.max() > current:
                best = int(np.argmax(trial))
                current, rotation, translation = float(trial[best]), trial_rotations[best], trial_translations[best]
        if current > best_score:
            best_pose, best_score = SimilarityTransform(rotation, translation, 1.0), current
    return SearchResult(best_pose, float(best_score), len(chosen), time.perf_counter() - started)


# ----------------------------------------------------------------- tracking
def tracker_config(mode: str, settings: Settings):
    """The :class:`~femtrack_core.tracker.TrackerConfig` of a mode for the implant (``min_support`` set)."""
    from femtrack_core.tracker import TrackerConfig

    return TrackerConfig(mode=mode, min_support=settings.min_support, seed=settings.seed)


def frame_masks(pictures, views, fovs, world_vertices, faces, settings: Settings, *,
                pad_px: int = 64) -> tuple[tuple, tuple]:
    """Per view: the mask passed to the tracker and the implant region.

    Parameters
    ----------
    pictures : ((H, W) array, (H, W) array)
        Raw radiographs of the frame.
    views : (XRayView, XRayView)
    fovs : ((H, W) bool, (H, W) bool)
        Fields of view (:func:`fov_mask`).
    world_vertices : (V, 3) float, mm
        The implant where it is expected (the tracker's last pose).
    faces : (F, 3) int
    settings : Settings
    pad_px : int, px
        The region is looked for within the bounding box of the expected
        projection grown by this (the implant moves less between frames).

    Returns
    -------
    masks : ((H, W) bool, (H, W) bool)
        Field of view and within ``outline_width_px`` of the implant region's outline.
    regions : ((H, W) bool, (H, W) bool)
    """
    from femtrack_core.contours import render_mask

    masks, regions = [], []
    for picture, view, fov in zip(pictures, views, fovs):
        picture = np.asarray(picture)
        expected = render_mask(world_vertices, faces, view, supersample=1) > 0.5
        region, mask = np.zeros(picture.shape, dtype=bool), np.zeros(picture.shape, dtype=bool)
        if np.any(expected):
            rows, cols = np.nonzero(expected)
            window = (slice(max(rows.min() - pad_px, 0), rows.max() + pad_px + 1),
                      slice(max(cols.min() - pad_px, 0), cols.max() + pad_px + 1))
            threshold = level_threshold(picture[window], fov[window], expected[window],
                                        fraction=settings.level_fraction, margin_px=settings.level_margin_px,
                                        ring_px=settings.level_ring_px)
            region[window] = implant_region(picture[window], fov[window], expected[window], threshold,
                                            polarity=settings.polarity)
            mask[window] = outline_mask(region[window], settings.outline_width_px) & fov[window]
        masks.append(mask)
        regions.append(region)
    return tuple(masks), tuple(regions)


def fields_of_view(root, settings: Settings) -> tuple:
    """Each camera's field of view (:func:`fov_mask`), fitted on its frame 0 (the intensifier does not move)."""
    return tuple(fov_mask(image(root, camera, 0), threshold=settings.fov_threshold,
                          margin_px=settings.fov_margin_px)[0] for camera in range(1, N_CAMERAS + 1))


@dataclass(frozen=True)
class Track:
    """One mode's track of the implant.

    Attributes
    ----------
    mode : str
    stl_poses : list of SimilarityTransform
        Per frame, the STL frame's pose (model to world, mm).
    lost : (N,) bool
        The tracker's verdict per frame.
    seconds : (N,) float, s
        Wall time of :meth:`~femtrack_core.tracker.FemurTracker.track_images` per frame.
    mask_seconds : (N,) float, s
        Wall time of :func:`frame_masks` per frame (our preprocessing, not the tracker's).
    initial_pose : SimilarityTransform
        The STL frame's pose from the landmarks (before frame 0 is tracked).
    """

    mode: str
    stl_poses: list
    lost: np.ndarray
    seconds: np.ndarray
    mask_seconds: np.ndarray
    initial_pose: SimilarityTransform


def track_sequence(implant: Implant, views, root, frames, mode: str, landmarks, settings: Settings,
                   *, progress=None) -> Track:
    """Track the implant through ``frames`` with the public tracker API.

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
        The JTML data folder.
    frames : sequence of int
    mode : {"default", "paper"}
    landmarks : ((L, 2) float, (L, 2) float)
        Frame 0's landmark pixels ``(u, v)`` in each view, in
        :data:`IMPLANT_LANDMARK_NAMES` order.
    settings : Settings
    progress : callable, optional
        Called with a line of text per frame.

    Returns
    -------
    Track
    """
    from femtrack_core.tracker import FemurTracker

    tracker = FemurTracker(implant.model, tracker_config(mode, settings))
    initial = tracker.initialise(views, *landmarks)
    fovs = fields_of_view(root, settings)
    poses, lost, seconds, mask_seconds = [], [], [], []
    for frame in frames:
        pictures = [image(root, camera, frame) for camera in range(1, N_CAMERAS + 1)]
        started = time.perf_counter()
        masks, _ = frame_masks(pictures, views, fovs, tracker.pose.apply(tracker.vertices), implant.model.faces,
                               settings)
        mask_seconds.append(time.perf_counter() - started)
        started = time.perf_counter()
        result = tracker.track_images(views, [tracking_image(p, settings.polarity) for p in pictures], masks=masks)
        seconds.append(time.perf_counter() - started)
        poses.append(implant.stl_pose(result.pose))
        lost.append(result.lost)
        if progress:
            progress(f"  {mode} frame {frame:3d}: {seconds[-1]:6.1f} s, mean distance {result.mean_distance:.3f} mm"
                     f"{', lost' if result.lost else ''}")
    return Track(mode, poses, np.array(lost), np.array(seconds), np.array(mask_seconds),
                 implant.stl_pose(initial.pose))


def establish_frame0(implant: Implant, views, root, seed_position, settings: Settings) -> tuple:
    """Frame 0's pose from the images alone: :func:`search_pose`, then the default-mode tracker's frame 0.

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
    seed_position : (3,) float, mm
        World position of the STL origin to start from (JTML's, which both
        files agree on); the orientation search is global.
    settings : Settings

    Returns
    -------
    search : SearchResult
    stl_pose : SimilarityTransform
        The STL frame's pose after the tracker's frame 0 (GA and local refinement).
    """
    import trimesh
    from skimage.filters import threshold_otsu

    from femtrack_core.contours import silhouette_band
    from femtrack_core.tracker import FemurTracker

    pictures = [image(root, camera, 0) for camera in range(1, N_CAMERAS + 1)]
    fovs = fields_of_view(root, settings)
    regions = []
    for picture, view, fov in zip(pictures, views, fovs):
        disc = silhouette_band(view.project(np.asarray(seed_position)[None]), picture.shape,
                               settings.search_radius_px) & fov
        regions.append(implant_region(picture, fov, disc, float(threshold_otsu(picture[disc])),
                                      polarity=settings.polarity))
    mesh = trimesh.Trimesh(implant.stl_vertices, implant.model.faces, process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, 12000, seed=settings.seed)
    search = search_pose(views, regions, samples, seed_position, n_rotations=settings.search_rotations,
                         seed=settings.seed)
    tracker = FemurTracker(implant.model, tracker_config("default", settings))
    tracker.initialise_from_pose(implant.model_pose(search.pose))
    masks, _ = frame_masks(pictures, views, fovs, tracker.pose.apply(tracker.vertices), implant.model.faces, settings)
    result = tracker.track_images(views, [tracking_image(p, settings.polarity) for p in pictures], masks=masks)
    return search, implant.stl_pose(result.pose)


def landmark_pixels(implant: Implant, stl_pose: SimilarityTransform, views, *, decimals: int = 1) -> tuple:
    """The implant's landmarks projected with a pose, rounded like clicks: ((L, 2), (L, 2)) px."""
    points = stl_pose.apply(implant.stl_vertices[implant.model.landmark_vertices])
    return tuple(np.round(view.project(points), decimals) for view in views)


# --------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class Residuals:
    """Reprojection residuals of one pose sequence against the images.

    Attributes
    ----------
    mean_mm, median_mm : (N,) float, mm
        Per frame, mean and median over both views of the point-to-ray
        distance ``D_k`` (paper Eq. 5) of each image contour pixel to its
        nearest projected silhouette point (sampled every 0.5 mm along the
        contour edges).
    iou : (N,) float
        Per frame, mean over the views of the IoU of the projected implant
        with the implant region.
    """

    mean_mm: np.ndarray
    median_mm: np.ndarray
    iou: np.ndarray


def evaluate(implant: Implant, views, root, frames, pose_sets: dict, reference: str, settings: Settings) -> dict:
    """Residuals (:class:`Residuals`) of several pose sequences against the same image contours.

    The image contour of a frame is the Canny edge set (the tracker's
    settings) of the tracking image within ``outline_width_px`` of the outline
    of the implant region (no band around a prediction, no polarity test); the
    region is the one :func:`frame_masks` finds where ``pose_sets[reference]``
    projects (it only selects the dark region and sets its threshold).

    Parameters
    ----------
    implant : Implant
    views : (XRayView, XRayView)
    root : path
    frames : sequence of int
    pose_sets : dict of str to list of SimilarityTransform
        Per name, the STL frame's pose per frame.
    reference : str
        Key of ``pose_sets`` that selects the region.
    settings : Settings

    Returns
    -------
    dict of str to Residuals
    """
    from femtrack_core.contours import extract_edges, render_mask
    from femtrack_core.cost import ContourObservation, match_view
    from femtrack_core.silhouette import MeshTopology

    config = tracker_config("default", settings)
    topology = MeshTopology.from_faces(implant.model.faces, len(implant.model.mean))
    stl_vertices, faces = implant.stl_vertices, implant.model.faces
    values = {name: ([], [], []) for name in pose_sets}
    fovs = fields_of_view(root, settings)
    for index, frame in enumerate(frames):
        pictures = [image(root, camera, frame) for camera in range(1, N_CAMERAS + 1)]
        masks, regions = frame_masks(pictures, views, fovs, pose_sets[reference][index].apply(stl_vertices), faces,
                                     settings)
        observations = [ContourObservation(view, extract_edges(
            tracking_image(picture, settings.polarity), sigma=config.edge_sigma_px,
            low_threshold=config.edge_low_threshold, high_threshold=config.edge_high_threshold, mask=mask))
            for view, picture, mask in zip(views, pictures, masks)]
        for name, poses in pose_sets.items():
            world = poses[index].apply(stl_vertices)
            matches = [match_view(world, topology, observation, silhouette="contour_edges")
                       for observation in observations]
            distances = np.concatenate([m.distances for m in matches if m is not None] or [np.array([np.inf])])
            covered = [render_mask(world, faces, view, supersample=1) > 0.5 for view in views]
            iou = np.mean([(c & r).sum() / max((c | r).sum(), 1) for c, r in zip(covered, regions)])
            for store, value in zip(values[name], (distances.mean(), np.median(distances), iou)):
                store.append(value)
    return {name: Residuals(*(np.array(v) for v in stores)) for name, stores in values.items()}


def position_differences(ours, reference, views) -> dict:
    """Per frame, our STL-origin position minus the reference's, in the world and in Cam1's JT frame.

    Parameters
    ----------
    ours, reference : sequence of SimilarityTransform
        STL-frame poses, one per frame.
    views : (XRayView, XRayView)

    Returns
    -------
    dict
        ``"world"`` and ``"cam1_jt"``: (N, 3) float, mm.
    """
    world = np.array([a.translation - b.translation for a, b in zip(ours, reference)])
    _, camera_rotation, _ = views[0].as_pinhole()
    return {"world": world, "cam1_jt": world @ (JT_TO_OPENCV @ camera_rotation).T}


def _chordal_mean(matrices) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of rotation matrices (N, 3, 3)."""
    left, _, right = np.linalg.svd(np.sum(matrices, axis=0))
    return left @ np.diag([1.0, 1.0, np.linalg.det(left @ right)]) @ right


def _angles_deg(a, b) -> np.ndarray:
    """Angle of ``a_n^T b_n`` per pair of rotation matrices (N, 3, 3), deg."""
    return np.degrees(Rotation.from_matrix(np.einsum("nji,njk->nik", a, b)).magnitude())


@dataclass(frozen=True)
class ConventionFit:
    """How well one reading of a camera's ``.jts`` rotations matches the images' rotations.

    Attributes
    ----------
    sequence : str
        scipy Euler sequence (intrinsic), the angle of each axis taken from
        the column of that name. (An extrinsic reading is the intrinsic one of
        the reversed order: ``Rz Rx Ry`` is intrinsic ZXY and extrinsic yxz.)
    inverse : bool
        The rotation read maps the camera frame to the model frame (it is inverted).
    direct_deg : (float, float)
        Mean and max over frames of the angle to our rotation, deg.
    camera_offset_deg : (float, float)
        The same after the best constant rotation on the camera side (``D R``).
    model_offset_deg : (float, float)
        The same after the best constant rotation on the model side (``R C``).
    """

    sequence: str
    inverse: bool
    direct_deg: tuple
    camera_offset_deg: tuple
    model_offset_deg: tuple


def convention_fits(our_rotations, rows, view) -> list:
    """Every Tait--Bryan reading of one camera's ``.jts`` rotations against ours (:class:`ConventionFit`).

    Parameters
    ----------
    our_rotations : (N, 3, 3) float
        Our STL-to-world rotations per frame.
    rows : (N, 6) float
        That camera's ``JT_EULER_312`` rows of the same frames.
    view : XRayView
        That camera.

    Returns
    -------
    list of ConventionFit
        6 axis orders x 2 directions, best direct fit first.
    """
    our_rotations = as_array("our_rotations", our_rotations, (None, 3, 3))
    rows = as_array("rows", rows, (len(our_rotations), 6))
    _, camera_rotation, _ = view.as_pinhole()
    truth = np.einsum("ij,njk->nik", JT_TO_OPENCV @ camera_rotation, our_rotations)
    fits = []
    for order in ("".join(p) for p in itertools.permutations("xyz")):
        angles = rows[:, [JT_ANGLE_COLUMN[axis] for axis in order]]
        sequence = order.upper()
        read = Rotation.from_euler(sequence, angles, degrees=True).as_matrix()
        for inverse in (False, True):
            candidate = np.transpose(read, (0, 2, 1)) if inverse else read
            camera_side = _chordal_mean(np.einsum("nij,nkj->nik", candidate, truth))
            model_side = _chordal_mean(np.einsum("nji,njk->nik", truth, candidate))
            errors = (_angles_deg(candidate, truth),
                      _angles_deg(candidate, np.einsum("ij,njk->nik", camera_side, truth)),
                      _angles_deg(candidate, np.einsum("nij,jk->nik", truth, model_side)))
            fits.append(ConventionFit(sequence, inverse, *((float(e.mean()), float(e.max())) for e in errors)))
    return sorted(fits, key=lambda fit: fit.direct_deg[0])


def turn_from_first(rotations) -> np.ndarray:
    """Angle of each rotation relative to the first, (N,) deg (the same in every frame and convention)."""
    rotations = as_array("rotations", rotations, (None, 3, 3))
    return _angles_deg(np.broadcast_to(rotations[0], rotations.shape), rotations)


def jts_turns(rows) -> np.ndarray:
    """:func:`turn_from_first` of a ``.jts`` file's rotations under each Tait--Bryan reading, (6, N) deg.

    The 6 axis orders (intrinsic; an extrinsic reading is the intrinsic one
    of the reversed order); the inverse reading turns by the same angles, and
    so does any reading with a constant offset on either side.
    """
    rows = as_array("rows", rows, (None, 6))
    turns = []
    for order in ("".join(p) for p in itertools.permutations("xyz")):
        angles = rows[:, [JT_ANGLE_COLUMN[axis] for axis in order]]
        turns.append(turn_from_first(Rotation.from_euler(order.upper(), angles, degrees=True).as_matrix()))
    return np.array(turns)


# ------------------------------------------------------------------- output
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
        f"Written by `make jtml` (`python -m femtrack_core.jtml`): every number below comes from that run "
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


def _fold_fraction(implant: Implant, stl_pose: SimilarityTransform, views, *, tolerance_px: float = 1.5) -> float:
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


def _outline_error_px(vertices, faces, implant: Implant, stl_pose: SimilarityTransform, views) -> float:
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


def _about_centroid(implant: Implant, axis: str, angle_deg: float) -> SimilarityTransform:
    """An STL-frame transform rotating by ``angle_deg`` about the model ``axis`` through the implant's centroid."""
    rotation = Rotation.from_euler(axis, angle_deg, degrees=True)
    return SimilarityTransform(rotation, implant.centroid - rotation.apply(implant.centroid), 1.0)


def _modes_agreement(tracks: dict):
    """``((mean, max) deg, (mean, max) mm)`` between the two modes' STL-frame poses, or None with one mode."""
    if set(tracks) != set(MODES):
        return None
    pairs = list(zip(tracks["default"].stl_poses, tracks["paper"].stl_poses))
    angles = np.array([np.degrees((a.rotation.inv() * b.rotation).magnitude()) for a, b in pairs])
    distances = np.array([np.linalg.norm(a.translation - b.translation) for a, b in pairs])
    return (float(angles.mean()), float(angles.max())), (float(distances.mean()), float(distances.max()))


def _save_png(path: Path, rgb) -> Path:
    """An RGB image as a small PNG (256-colour palette: X-ray grey plus the outline colours)."""
    from PIL import Image

    Image.fromarray(rgb).quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def main(argv=None) -> int:
    from femtrack_core.pose_export import read_landmarks, write_landmarks, write_pose_csv

    defaults = Settings()
    parser = argparse.ArgumentParser(prog="python -m femtrack_core.jtml", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None, help="track the first N frames (default: all)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--overlay-frames", type=int, nargs="+", default=[0, 20, 39])
    parser.add_argument("--landmarks", default=str(DEFAULT_LANDMARKS), help="frame-0 landmarks (name, view, u, v)")
    parser.add_argument("--write-landmarks", action="store_true",
                        help="(re)write --landmarks from the pose established at frame 0, then use it "
                             "(done anyway if the file is absent)")
    parser.add_argument("-o", "--output", default=str(DEFAULT_OUTPUT_DIR))
    parser.add_argument("--cache", default=str(DEFAULT_CACHE_DIR), help="folder of the decimated-mesh cache")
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
    implant = load_implant(vertices, faces, settings.mesh_faces, cache_dir=arguments.cache)
    frames = list(range(min(arguments.frames or n_frames(root), n_frames(root))))
    jtml_poses = {camera: [jts_to_world(poses[camera - 1, frame], views[camera - 1]) for frame in frames]
                  for camera in (1, 2)}

    print("frame 0: global search of the orientation, then the default-mode tracker ...")
    search, established = establish_frame0(implant, views, root, jtml_poses[1][0].translation, settings)
    print(f"  search IoU {search.iou:.3f} ({search.elapsed:.0f} s); established pose "
          f"{np.degrees((search.pose.rotation.inv() * established.rotation).magnitude()):.2f} deg from it")
    landmarks_path = Path(arguments.landmarks)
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
    rotated = {f"{angle:g} deg about {axis}": [reference.stl_poses[0] * _about_centroid(implant, axis, angle)]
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
        "outline_error_px": _outline_error_px(vertices, faces, implant, established, views),
        "fov": [fov_mask(p, threshold=settings.fov_threshold, margin_px=settings.fov_margin_px)[1] for p in pictures],
        "fold_fraction": _fold_fraction(implant, established, views),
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
        "jtml_angles": {camera: (float(a.min()), float(a.max())) for camera in (1, 2) for a in [_angles_deg(
            our_rotations, np.array([p.rotation.as_matrix() for p in jtml_poses[camera]]))]},
        "residuals": residuals,
        "modes_agree": _modes_agreement(tracks),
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
        print(f"  wrote {_save_png(output / f'overlay_frame{frame:03d}.png', rgb)}")
    rgb = overlay_panels(root, 0, views, implant.stl_vertices, implant.model.faces,
                         [(jtml_poses[1][0], (255, 0, 0)), (jtml_poses[2][0], (0, 128, 255)),
                          (reference.stl_poses[0], (0, 200, 0))], reference.stl_poses[0])
    print(f"  wrote {_save_png(output / 'jtml_reference_frame000.png', rgb)}")
    for mode, track in tracks.items():
        print(f"  wrote {write_pose_csv(output / f'poses_{mode}.csv', np.array(frames, dtype=float), track.stl_poses)}")
    results["elapsed"] = time.perf_counter() - started
    (output / "README.md").write_text(report(results))
    print(f"  wrote {output / 'README.md'} ({results['elapsed']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
