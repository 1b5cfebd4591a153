"""A voxel knee phantom from the llp26 bone meshes, for DRR-based validation.

The phantom is the CT stand-in of paper section 2.4.1: the bones of one llp26
subject (``../shared/data/llp26-lower-limb``) voxelised into a
:class:`~femtrack_core.validation.drr.Volume` of linear attenuation, which
:func:`~femtrack_core.validation.drr.render_drr` projects like a real CT.

Frame and placement rule
------------------------
The world frame is the data's common knee frame (mm; left leg, extended;
``z`` superior along the knee's long axis, ``-y`` anterior, ``x``
medial–lateral). The **femur stays where the data has it**, so its
ground-truth pose is the identity. The other bones are moved by pure
translations (the data's bones interpenetrate, see the data README):

1. *Tibia + fibula* are translated along ``z`` until the joint space measured
   along ``z`` is ``joint_gap_mm`` (default 4 mm): the minimum, over vertical
   lines through both bones on a 0.25 mm grid, of (lowest femur surface point)
   minus (highest tibia/fibula surface point). Because the move is along the
   lines themselves this is solved in closed form (one ray cast per bone).
   The 3-D closest distance between the surfaces is then slightly smaller
   (about 3.5-4 mm for the default; see :attr:`KneePhantom.tibia_distance_mm`).
2. The *patella* is translated along ``-y`` (anteriorly) so that its clearance
   from the femur along ``y``, measured the same way on lines parallel to
   ``y``, is ``patella_gap_mm`` (default 2 mm).
3. Optional rigid transforms (e.g. :func:`flexion_transform`) are then applied
   to the tibia+fibula and to the patella, for flexed variants.

Tissues
-------
Each bone is a cortical shell of ``cortical_mm`` (default 2.5 mm; the mesh
offset inward along its vertex normals bounds the cancellous interior) around
a cancellous core. All bones sit in a soft-tissue envelope whose cross-section
in each axial slice is an ellipse around the bones' bounding box in that slice
grown by ``envelope_margin_mm``: centre and semi-axes (``sqrt(2)`` times the
half-extents, i.e. through the box corners) smoothed along ``z`` (running
maximum, then Gaussian with sigma 10 mm) and scaled up where needed so that it
always contains the grown box. Outside is air (attenuation 0). Attenuation is set
from CT numbers (:data:`TISSUE_HOUNSFIELD`) by ``mu = mu_water (1 + HU/1000)``.

The volume is cropped around the knee from ``above_mm`` above the lowest femur
point down to ``below_mm`` below it, and laterally to the envelope.

Voxelisation is by winding number along ``z``: for each column of voxel
centres, every triangle the column pierces adds +1 (facing down, entering) or
-1 (facing up, leaving) at its height, and a running sum along the column marks
the inside (exact for watertight meshes, vectorised over all columns).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.ndimage
import scipy.spatial
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive
from femtrack_core.validation.drr import MU_WATER_PER_MM, Volume
from femtrack_core.datasets.shared_data import lower_limb_dir

#: CT numbers (HU) of the phantom's tissues.
TISSUE_HOUNSFIELD = {"soft_tissue": 40.0, "cancellous": 300.0, "cortical": 1500.0}

#: Bones of a phantom (keys of :attr:`KneePhantom.meshes`) and their llp26 files.
BONE_FILES = {"femur": "femur", "tibfib": "tibfib", "patella": "patella"}

#: Tissue parts that can be included in the volume.
ALL_PARTS = ("femur", "tibfib", "patella", "soft_tissue")

#: Grid pitch of the vertical/horizontal lines used to measure joint clearance, mm.
_CLEARANCE_GRID_MM = 0.25

#: Smoothing of the soft-tissue envelope along z (Gaussian sigma), mm.
_ENVELOPE_SMOOTHING_MM = 10.0


@dataclass(frozen=True)
class KneePhantom:
    """A voxelised knee with its meshes and ground truth.

    Attributes
    ----------
    subject : str
        llp26 subject, e.g. ``"S05"``.
    meshes : dict of str to trimesh.Trimesh, mm
        ``"femur"``, ``"tibfib"``, ``"patella"`` in their phantom positions
        (world frame = data frame; the femur is untouched).
    volume : Volume
        Attenuation, 1/mm.
    tissue_mu : dict of str to float, 1/mm
        Attenuation of ``"soft_tissue"``, ``"cancellous"``, ``"cortical"``.
    tibia_shift_mm, patella_shift_mm : (3,) float, mm
        Translations applied to the data's tibia+fibula and patella by the
        placement rule (before any extra transform).
    tibia_axial_gap_mm : float, mm
        :func:`axial_clearance` of tibia+fibula below the femur along ``z`` in
        the final position (``joint_gap_mm`` unless ``tibia_transform`` moved
        it); > 0 proves they do not intersect.
    patella_axial_gap_mm : float, mm
        The same for the patella in front of the femur along ``y``.
    tibia_distance_mm, patella_distance_mm : float, mm
        :func:`surface_distance` of each bone from the femur.
    parts : tuple of str
        Tissues present in the volume.
    """

    subject: str
    meshes: dict
    volume: Volume
    tissue_mu: dict
    tibia_shift_mm: np.ndarray
    patella_shift_mm: np.ndarray
    tibia_axial_gap_mm: float
    patella_axial_gap_mm: float
    tibia_distance_mm: float
    patella_distance_mm: float
    parts: tuple = field(default=ALL_PARTS)


def load_subject_meshes(subject: str = "S05", data_dir=None) -> dict:
    """The llp26 femur, tibia+fibula and patella of ``subject`` as trimesh, mm.

    Parameters
    ----------
    subject : str
        ``"S01"`` to ``"S23"``.
    data_dir : str or Path, optional
        Folder of the ``Sxx_*.ply`` files (default: :func:`lower_limb_dir`).
    """
    folder = Path(data_dir) if data_dir is not None else lower_limb_dir()
    if folder is None or not folder.is_dir():
        raise ValueError(f"data_dir: expected the llp26-lower-limb folder, got {folder}")
    meshes = {}
    for bone, suffix in BONE_FILES.items():
        path = folder / f"{subject}_{suffix}.ply"
        if not path.is_file():
            raise ValueError(f"subject: expected one of S01..S23 with {path.name} in {folder}, "
                             f"got {subject!r}")
        meshes[bone] = trimesh.load(path, process=False)
    return meshes


#: Height of the distal femur whose bounding-box centre is the knee centre, mm.
KNEE_CENTRE_DISTAL_MM = 30.0


def knee_centre(femur_vertices) -> np.ndarray:
    """The knee centre: the centre of the bounding box of the femur's distal 30 mm, (3,) mm.

    Roughly the centre of the condyles' posterior arcs; the point
    :func:`flexion_transform` rotates about and the protocol moves the knee
    about.

    Parameters
    ----------
    femur_vertices : (V, 3) float, mm
        The whole femur, in a frame whose ``z`` is proximal.
    """
    vertices = as_array("femur_vertices", femur_vertices, (None, 3))
    distal = vertices[vertices[:, 2] < vertices[:, 2].min() + KNEE_CENTRE_DISTAL_MM]
    return (distal.min(axis=0) + distal.max(axis=0)) / 2.0


def flexion_transform(femur: trimesh.Trimesh, angle_deg: float) -> np.ndarray:
    """Rigid (4, 4) flexion of the tibia about an approximate knee axis.

    The axis is parallel to the frame's ``x`` (medial–lateral) axis through the
    :func:`knee_centre`. Positive angles swing
    the tibia's distal end posteriorly (+y): knee flexion. The rotation is an
    approximation: check the clearance of the result if it matters.

    Parameters
    ----------
    femur : trimesh.Trimesh, mm
    angle_deg : float, degrees
    """
    angle = float(angle_deg)
    if not np.isfinite(angle):
        raise ValueError(f"angle_deg: expected a finite angle, got {angle_deg!r}")
    centre = knee_centre(femur.vertices)
    rotation = Rotation.from_euler("x", angle, degrees=True).as_matrix()
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = centre - rotation @ centre
    return transform


def build_knee_phantom(subject: str = "S05", voxel_mm=(0.35, 0.35, 0.5), *,
                       joint_gap_mm: float = 4.0, patella_gap_mm: float = 2.0,
                       cortical_mm: float = 2.5, envelope_margin_mm: float = 5.0,
                       above_mm: float = 150.0, below_mm: float = 100.0,
                       tibia_transform=None, patella_transform=None,
                       parts=ALL_PARTS, mu_water: float = MU_WATER_PER_MM,
                       data_dir=None, meshes: dict | None = None) -> KneePhantom:
    """Voxelise a knee phantom (see the module docstring for the rules).

    Parameters
    ----------
    subject : str
        llp26 subject.
    voxel_mm : (3,) float, mm
        Voxel pitch ``(dx, dy, dz)``.
    joint_gap_mm : float, mm
        Femur–tibia clearance along ``z`` after placement.
    patella_gap_mm : float, mm
        Femur–patella clearance along ``y`` after placement.
    cortical_mm : float, mm
        Cortical shell thickness of every bone.
    envelope_margin_mm : float, mm
        Minimum soft tissue beyond the bones' bounding box in each slice.
    above_mm, below_mm : float, mm
        Crop above and below the lowest femur point.
    tibia_transform, patella_transform : (4, 4) float, optional
        Rigid transforms applied after placement (e.g. :func:`flexion_transform`).
    parts : sequence of str
        Subset of :data:`ALL_PARTS` to put in the volume (e.g. ``("femur",)``
        for a femur-only DRR); the crop and meshes are the same regardless.
    mu_water : float, 1/mm
    data_dir : str or Path, optional
        llp26 folder (default :func:`lower_limb_dir`).
    meshes : dict, optional
        Preloaded :func:`load_subject_meshes` output (not modified).

    Returns
    -------
    KneePhantom
    """
    voxel = as_array("voxel_mm", voxel_mm, (3,))
    if np.any(voxel <= 0):
        raise ValueError(f"voxel_mm: expected values > 0, got {voxel.tolist()}")
    gap = positive("joint_gap_mm", joint_gap_mm)
    patella_gap = positive("patella_gap_mm", patella_gap_mm)
    cortical = positive("cortical_mm", cortical_mm)
    margin = positive("envelope_margin_mm", envelope_margin_mm)
    above, below = positive("above_mm", above_mm), positive("below_mm", below_mm)
    parts = tuple(parts)
    unknown = [p for p in parts if p not in ALL_PARTS]
    if unknown or not parts:
        raise ValueError(f"parts: expected a non-empty subset of {ALL_PARTS}, got {parts}")
    extra = {name: _rigid_matrix(name, value) for name, value in
             (("tibia_transform", tibia_transform), ("patella_transform", patella_transform))}
    source = meshes if meshes is not None else load_subject_meshes(subject, data_dir)
    missing = [bone for bone in BONE_FILES if bone not in source]
    if missing:
        raise ValueError(f"meshes: expected keys {tuple(BONE_FILES)}, missing {missing}")
    femur = source["femur"].copy()

    # Step 1: placement rule (pure translations), then the optional transforms.
    tibfib, patella = source["tibfib"].copy(), source["patella"].copy()
    # Moving the lower bone by -s along the axis widens the clearance by s.
    tibia_shift = np.array([0.0, 0.0, axial_clearance(tibfib, femur, axis=2) - gap])
    tibfib.apply_translation(tibia_shift)
    patella_shift = np.array([0.0, axial_clearance(patella, femur, axis=1) - patella_gap, 0.0])
    patella.apply_translation(patella_shift)
    if extra["tibia_transform"] is not None:
        tibfib.apply_transform(extra["tibia_transform"])
    if extra["patella_transform"] is not None:
        patella.apply_transform(extra["patella_transform"])
    bones = {"femur": femur, "tibfib": tibfib, "patella": patella}

    # Step 2: the grid: z cropped around the joint, x/y to the envelope.
    knee_bottom = float(femur.vertices[:, 2].min())
    z_range = (knee_bottom - below, knee_bottom + above)
    nz = int(np.ceil((z_range[1] - z_range[0]) / voxel[2]))
    slice_z = z_range[0] + (np.arange(nz) + 0.5) * voxel[2]
    centres, semi_axes = _envelope_profile(bones, slice_z, margin)
    low_xy = (centres - semi_axes).min(axis=0) - voxel[:2]
    high_xy = (centres + semi_axes).max(axis=0) + voxel[:2]
    nx, ny = (int(n) for n in np.ceil((high_xy - low_xy) / voxel[:2]))
    origin = np.array([low_xy[0] + voxel[0] / 2, low_xy[1] + voxel[1] / 2, slice_z[0]])
    grid = _Grid(origin, voxel, (nz, ny, nx))

    # Step 3: tissues, from the outside in.
    tissue_mu = {name: mu_water * (1.0 + hu / 1000.0) for name, hu in TISSUE_HOUNSFIELD.items()}
    values = np.zeros(grid.shape, dtype=np.float32)
    if "soft_tissue" in parts:
        x = origin[0] + voxel[0] * np.arange(nx)
        y = origin[1] + voxel[1] * np.arange(ny)
        for k in range(nz):
            inside = (((x[None, :] - centres[k, 0]) / semi_axes[k, 0]) ** 2
                      + ((y[:, None] - centres[k, 1]) / semi_axes[k, 1]) ** 2) <= 1.0
            values[k][inside] = tissue_mu["soft_tissue"]
    for bone in ("femur", "tibfib", "patella"):
        if bone not in parts:
            continue
        mesh = bones[bone]
        inner = trimesh.Trimesh(mesh.vertices - cortical * mesh.vertex_normals, mesh.faces, process=False)
        grid.paint(values, mesh, tissue_mu["cortical"])
        grid.paint(values, inner, tissue_mu["cancellous"])

    return KneePhantom(
        subject=subject, meshes=bones, volume=Volume.from_spacing(values, voxel, origin),
        tissue_mu=tissue_mu, tibia_shift_mm=tibia_shift, patella_shift_mm=patella_shift,
        tibia_axial_gap_mm=axial_clearance(tibfib, femur, axis=2),
        patella_axial_gap_mm=axial_clearance(patella, femur, axis=1),
        tibia_distance_mm=surface_distance(femur, tibfib),
        patella_distance_mm=surface_distance(femur, patella), parts=parts)


def surface_distance(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, sample_mm: float = 0.25) -> float:
    """Closest distance between two (non-intersecting) surfaces, mm.

    Each mesh's vertices are matched (k-d tree) to a dense deterministic
    sampling of the other's triangles (barycentric grid, point spacing at most
    ``sample_mm``), both ways, restricted to the parts that can hold the
    minimum (within the closest vertex-to-vertex distance plus the longest
    edge). The sampling overestimates the distance by about
    ``sample_mm**2 / (8 d)``: negligible for gaps of millimetres. The
    distance is unsigned: use :func:`axial_clearance` to prove that bones do
    not intersect.
    """
    pitch = positive("sample_mm", sample_mm)
    vertices_a, vertices_b = np.asarray(mesh_a.vertices), np.asarray(mesh_b.vertices)
    tree_a, tree_b = scipy.spatial.cKDTree(vertices_a), scipy.spatial.cKDTree(vertices_b)
    # Step 1: an upper bound, and the vertices that can be within it.
    to_b = tree_b.query(vertices_a)[0]
    to_a = tree_a.query(vertices_b)[0]
    longest_edge = max(float(mesh_a.edges_unique_length.max()), float(mesh_b.edges_unique_length.max()))
    reach = min(to_b.min(), to_a.min()) + longest_edge
    near_a, near_b = to_b <= reach, to_a <= reach
    # Step 2: vertices of one against samples of the other's nearby triangles.
    best = np.inf
    for points, mesh, near in ((vertices_a[near_a], mesh_b, near_b), (vertices_b[near_b], mesh_a, near_a)):
        faces = np.asarray(mesh.faces)
        samples = _surface_samples(np.asarray(mesh.vertices)[faces[near[faces].any(axis=1)]], pitch)
        best = min(best, float(scipy.spatial.cKDTree(samples).query(points)[0].min()))
    return best


def axial_clearance(lower: trimesh.Trimesh, upper: trimesh.Trimesh, axis: int) -> float:
    """Minimum gap along ``axis`` from the top of ``lower`` to the bottom of ``upper``, mm.

    Over lines parallel to ``axis`` (pitch :data:`_CLEARANCE_GRID_MM`) that
    pierce both meshes: lowest crossing of ``upper`` minus highest crossing of
    ``lower``. A positive value proves the solids are disjoint (a shared
    point would lie on such a line with ``lower`` reaching above ``upper``'s
    bottom), up to the line pitch; negative when they overlap along a line.

    Parameters
    ----------
    lower, upper : trimesh.Trimesh, mm
        Watertight meshes; ``lower`` at smaller coordinates along ``axis``.
    axis : {0, 1, 2}
        World axis (x, y, z).
    """
    if axis not in (0, 1, 2):
        raise ValueError(f"axis: expected 0, 1 or 2, got {axis!r}")
    plane_axes = [a for a in range(3) if a != axis]
    # Only lines through both bounding boxes can pierce both meshes.
    origin_2d = np.maximum(lower.bounds[0], upper.bounds[0])[plane_axes]
    extent = np.minimum(lower.bounds[1], upper.bounds[1])[plane_axes] - origin_2d
    if np.any(extent < 0):
        raise ValueError(f"lower, upper: expected meshes that overlap when seen along axis {axis}, got none")
    counts = tuple(int(n) + 1 for n in np.floor(extent / _CLEARANCE_GRID_MM))
    pitch = np.full(2, _CLEARANCE_GRID_MM)
    n_lines = counts[0] * counts[1]
    top_of_lower = np.full(n_lines, -np.inf)
    bottom_of_upper = np.full(n_lines, np.inf)
    columns, heights, _ = _column_crossings(lower, origin_2d, pitch, counts, axis)
    np.maximum.at(top_of_lower, columns, heights)
    columns, heights, _ = _column_crossings(upper, origin_2d, pitch, counts, axis)
    np.minimum.at(bottom_of_upper, columns, heights)
    both_hit = np.isfinite(top_of_lower) & np.isfinite(bottom_of_upper)
    if not np.any(both_hit):
        raise ValueError(f"lower, upper: expected meshes that overlap when seen along axis {axis}, got none")
    return float((bottom_of_upper - top_of_lower)[both_hit].min())


# -------------------------------------------------------------------- internals
def _rigid_matrix(name: str, value):
    if value is None:
        return None
    matrix = as_array(name, value, (4, 4))
    rotation = matrix[:3, :3]
    if (not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-9)
            or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) < 0):
        raise ValueError(f"{name}: expected a rigid 4x4 transform [[R, t], [0, 1]], got {matrix.tolist()}")
    return matrix


@dataclass(frozen=True)
class _Grid:
    """An axis-aligned voxel grid: centre of voxel ``(i, j, k)`` at ``origin + (i, j, k) * pitch``."""

    origin: np.ndarray
    pitch: np.ndarray
    shape: tuple  # (nz, ny, nx)

    def paint(self, values: np.ndarray, mesh: trimesh.Trimesh, value: float) -> None:
        """Set ``values`` (nz, ny, nx) to ``value`` at voxel centres inside ``mesh`` (winding > 0).

        Works on the sub-grid of the mesh's bounding box only, to save time
        and memory.
        """
        nz, ny, nx = self.shape
        low = np.maximum(np.ceil((mesh.bounds[0] - self.origin) / self.pitch).astype(int), 0)
        high = np.minimum(np.floor((mesh.bounds[1] - self.origin) / self.pitch).astype(int) + 1, [nx, ny, nz])
        if np.any(high <= low):
            return
        (i0, j0, k0), (i1, j1, k1) = low, high
        sub_nx, sub_ny, sub_nz = i1 - i0, j1 - j0, k1 - k0
        sub_origin = self.origin + low * self.pitch
        columns, heights, signs = _column_crossings(mesh, sub_origin[:2], self.pitch[:2],
                                                    (sub_nx, sub_ny), axis=2)
        # A crossing at height h changes the winding of every centre above h;
        # crossings below the sub-grid count from its first slice, those above
        # it land in the spare last slice.
        first_above = np.clip(np.floor((heights - sub_origin[2]) / self.pitch[2]).astype(np.int64) + 1,
                              0, sub_nz)
        toggles = np.zeros((sub_nz + 1) * sub_ny * sub_nx, dtype=np.int16)
        np.add.at(toggles, first_above * (sub_ny * sub_nx) + columns, signs.astype(np.int16))
        winding = np.cumsum(toggles.reshape(sub_nz + 1, sub_ny, sub_nx)[:sub_nz], axis=0, dtype=np.int16)
        values[k0:k1, j0:j1, i0:i1][winding > 0] = value


def _column_crossings(mesh: trimesh.Trimesh, origin_2d, pitch_2d, counts_2d, axis: int):
    """Where lines parallel to ``axis`` through a 2-D grid pierce ``mesh``.

    The grid spans the two other axes (in increasing order, e.g. ``(x, y)``
    for ``axis=2``): line ``(a, b)`` passes through
    ``origin_2d + (a, b) * pitch_2d``, ``0 <= a < counts_2d[0]``.

    Returns
    -------
    columns : (M,) int
        Flat line index ``b * counts_2d[0] + a``.
    heights : (M,) float, mm
        Coordinate along ``axis`` of each crossing.
    signs : (M,) int
        +1 where the surface faces towards ``-axis`` (the line enters the
        solid going towards ``+axis``), -1 where it faces ``+axis``.
    """
    plane_axes = [a for a in range(3) if a != axis]
    triangles = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    flat, height = triangles[:, :, plane_axes], triangles[:, :, axis]
    edge_ab, edge_ac = flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0]
    area2 = edge_ab[:, 0] * edge_ac[:, 1] - edge_ab[:, 1] * edge_ac[:, 0]
    # The normal's component along `axis` has the sign of the projected area
    # (for the cyclic plane axes); a right-handed (x, y, z) order needs a flip
    # for axis 1, whose plane axes (x, z) are in anti-cyclic order.
    facing = np.sign(area2) * (-1.0 if axis == 1 else 1.0)
    keep = area2 != 0
    flat, height, area2, facing = flat[keep], height[keep], area2[keep], facing[keep]
    # Grid lines within each triangle's 2-D bounding box.
    origin_2d, pitch_2d = np.asarray(origin_2d, float), np.asarray(pitch_2d, float)
    low = np.ceil((flat.min(axis=1) - origin_2d) / pitch_2d).astype(np.int64)
    high = np.floor((flat.max(axis=1) - origin_2d) / pitch_2d).astype(np.int64)
    low = np.maximum(low, 0)
    high = np.minimum(high, np.asarray(counts_2d) - 1)
    span = np.maximum(high - low + 1, 0)
    per_triangle = span[:, 0] * span[:, 1]
    triangle = np.repeat(np.arange(len(flat)), per_triangle)
    local = np.arange(len(triangle)) - np.repeat(np.cumsum(per_triangle) - per_triangle, per_triangle)
    a = low[triangle, 0] + local % span[triangle, 0]
    b = low[triangle, 1] + local // span[triangle, 0]
    points = origin_2d + np.column_stack([a, b]) * pitch_2d
    # Edge functions of a counter-clockwise copy of each triangle: inside where
    # all are > 0; on an edge, a top-left rule counts each line exactly once.
    corners = flat[triangle]
    clockwise = area2[triangle] < 0
    corners[clockwise] = corners[clockwise][:, [0, 2, 1]]
    heights_ccw = height[triangle]
    heights_ccw[clockwise] = heights_ccw[clockwise][:, [0, 2, 1]]
    weights = np.empty((len(triangle), 3))
    inside = np.ones(len(triangle), dtype=bool)
    for n in range(3):
        start, end = corners[:, (n + 1) % 3], corners[:, (n + 2) % 3]
        direction = end - start
        weights[:, n] = (direction[:, 0] * (points[:, 1] - start[:, 1])
                         - direction[:, 1] * (points[:, 0] - start[:, 0]))
        top_left = (direction[:, 1] < 0) | ((direction[:, 1] == 0) & (direction[:, 0] > 0))
        inside &= (weights[:, n] > 0) | ((weights[:, n] == 0) & top_left)
    weights, heights_ccw = weights[inside], heights_ccw[inside]
    crossing_height = np.einsum("ij,ij->i", weights, heights_ccw) / weights.sum(axis=1)
    columns = b[inside] * counts_2d[0] + a[inside]
    signs = -facing[triangle[inside]].astype(np.int64)
    return columns, crossing_height, signs


def _surface_samples(triangles: np.ndarray, pitch: float) -> np.ndarray:
    """Barycentric-grid points (M, 3) on ``triangles`` (T, 3, 3), spacing <= ``pitch``.

    Each triangle gets as many divisions as its longest edge needs.
    """
    longest_edges = np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=2).max(axis=1)
    divisions_per_triangle = np.maximum(1, np.ceil(longest_edges / pitch).astype(int))
    samples = []
    for divisions in np.unique(divisions_per_triangle):
        steps = np.arange(divisions + 1)
        first, second = np.meshgrid(steps, steps, indexing="ij")
        valid = first + second <= divisions
        weights = np.column_stack([first[valid], second[valid], divisions - first[valid] - second[valid]])
        group = triangles[divisions_per_triangle == divisions]
        samples.append(np.einsum("pc,tcd->tpd", weights / divisions, group).reshape(-1, 3))
    return np.concatenate(samples)


def _envelope_profile(bones: dict, slice_z: np.ndarray, margin: float):
    """Centre (nz, 2) and semi-axes (nz, 2) mm of the soft-tissue ellipse per slice."""
    # Step 1: each slice's bone bounding box, grown by the margin, from dense
    # surface samples (the raw vertices are too sparse along the shafts).
    samples = np.vstack([_surface_samples(np.asarray(mesh.vertices)[np.asarray(mesh.faces)], 1.0)
                         for mesh in bones.values()])
    pitch = float(slice_z[1] - slice_z[0]) if len(slice_z) > 1 else 1.0
    slab = np.floor((samples[:, 2] - slice_z[0]) / pitch + 0.5).astype(np.int64)
    in_range = (slab >= 0) & (slab < len(slice_z))
    slab, samples = slab[in_range], samples[in_range]
    low = np.full((len(slice_z), 2), np.inf)
    high = np.full((len(slice_z), 2), -np.inf)
    np.minimum.at(low, slab, samples[:, :2])
    np.maximum.at(high, slab, samples[:, :2])
    present = np.isfinite(low[:, 0])
    if not np.any(present):
        raise ValueError("meshes: expected bones within the cropped z range, got none")
    # Slices without samples (thinner than the sampling) borrow the nearest one.
    with_samples = np.flatnonzero(present)
    nearest = with_samples[np.abs(with_samples[None, :] - np.arange(len(slice_z))[:, None]).argmin(axis=1)]
    low, high = low[nearest] - margin, high[nearest] + margin
    # Step 2: a smooth ellipse per slice: centre and semi-axes (sqrt 2 times
    # the half-extent: the ellipse through the box corners) smoothed along z,
    # after a running maximum so that smoothing does not shave off bulges.
    sigma = _ENVELOPE_SMOOTHING_MM / pitch
    window = 2 * int(np.ceil(sigma)) + 1
    centres = scipy.ndimage.gaussian_filter1d((low + high) / 2.0, sigma, axis=0, mode="nearest")
    half_extent = scipy.ndimage.maximum_filter1d((high - low) / 2.0, window, axis=0, mode="nearest")
    semi_axes = scipy.ndimage.gaussian_filter1d(np.sqrt(2.0) * half_extent, sigma, axis=0, mode="nearest")
    # Step 3: scale each ellipse up where needed to contain its slice's box.
    corners = np.stack([np.column_stack([x[:, 0], y[:, 1]]) for x in (low, high) for y in (low, high)])
    reach = np.sqrt((((corners - centres) / semi_axes) ** 2).sum(axis=2)).max(axis=0)
    return centres, semi_axes * np.maximum(reach, 1.0)[:, None]
