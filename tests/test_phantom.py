"""Tests of the voxel knee phantom built from the llp26 meshes (need ../shared/data)."""

import numpy as np
import pytest
import trimesh
from skimage.draw import polygon

from femtrack_core.validation.drr import render_drr
from femtrack_core.geometry import XRayView
from femtrack_core.validation.phantom import (axial_clearance, build_knee_phantom, flexion_transform,
                                   load_subject_meshes, surface_distance)
from femtrack_core.datasets.shared_data import lower_limb_dir

pytestmark = pytest.mark.skipif(lower_limb_dir() is None,
                                reason="needs ../shared/data/llp26-lower-limb (see shared/data/README.md)")

COARSE = (1.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def meshes():
    return load_subject_meshes("S05")


@pytest.fixture(scope="module")
def phantom(meshes):
    return build_knee_phantom("S05", COARSE, meshes=meshes)


def test_femur_is_untouched_and_the_bones_are_placed_by_the_rule(phantom, meshes):
    np.testing.assert_array_equal(phantom.meshes["femur"].vertices, meshes["femur"].vertices)
    # Tibia+fibula: moved along z only, to a 4 mm joint space along z.
    assert phantom.tibia_shift_mm[:2].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(phantom.meshes["tibfib"].vertices,
                               meshes["tibfib"].vertices + phantom.tibia_shift_mm)
    assert phantom.tibia_axial_gap_mm == pytest.approx(4.0, abs=1e-6)
    # Patella: moved anteriorly (-y) to 2 mm clearance along y.
    assert phantom.patella_shift_mm[0] == 0.0 and phantom.patella_shift_mm[2] == 0.0
    assert phantom.patella_axial_gap_mm == pytest.approx(2.0, abs=1e-6)
    # The closest 3-D distances are a little smaller than the axial gaps.
    assert 3.0 <= phantom.tibia_distance_mm <= 4.0 + 1e-6
    assert 1.5 <= phantom.patella_distance_mm <= 2.0 + 1e-6


def test_interpenetrating_subject_is_separated():
    # S01's tibia reaches 39 mm above the femur's lowest point in the data.
    original = load_subject_meshes("S01")
    assert axial_clearance(original["tibfib"], original["femur"], axis=2) < -10.0
    phantom = build_knee_phantom("S01", (3.0, 3.0, 3.0), meshes=original, joint_gap_mm=3.0)
    assert phantom.tibia_shift_mm[2] < -13.0
    assert phantom.tibia_axial_gap_mm == pytest.approx(3.0, abs=1e-6)
    assert 2.0 <= phantom.tibia_distance_mm <= 3.0 + 1e-6
    assert surface_distance(phantom.meshes["tibfib"], phantom.meshes["patella"]) > 2.0


def test_volume_holds_the_tissues_at_their_attenuations(phantom):
    volume, mu = phantom.volume, phantom.tissue_mu
    assert volume.values.dtype == np.float32
    assert mu["cortical"] > mu["cancellous"] > mu["soft_tissue"] > 0
    present = set(np.unique(volume.values).tolist())
    assert present == {0.0} | {float(np.float32(value)) for value in mu.values()}
    # Crop: 150 mm above to 100 mm below the lowest femur point.
    knee_bottom = phantom.meshes["femur"].vertices[:, 2].min()
    z_low, z_high = volume.corners()[:, 2].min(), volume.corners()[:, 2].max()
    assert z_low == pytest.approx(knee_bottom - 100.0, abs=1e-6)
    assert z_high == pytest.approx(knee_bottom + 150.0, abs=1.0)


def test_voxelised_femur_volume_matches_the_mesh(meshes):
    # Whole femur in the crop, femur only: bone voxels times voxel volume.
    femur_only = build_knee_phantom("S05", (1.5, 1.5, 1.5), meshes=meshes, above_mm=450.0,
                                    parts=("femur",))
    bone_voxels = np.count_nonzero(femur_only.volume.values > 0)
    assert bone_voxels * 1.5 ** 3 == pytest.approx(meshes["femur"].volume, rel=0.01)
    cancellous = np.count_nonzero(femur_only.volume.values == np.float32(femur_only.tissue_mu["cancellous"]))
    # A 2.5 mm shell: the cancellous core is well inside, but not most of the bone.
    assert 0.2 < cancellous / bone_voxels < 0.8


def _silhouette(mesh: trimesh.Trimesh, view: XRayView) -> np.ndarray:
    """Mask (H, W) of pixels covered by the projected triangles of ``mesh``."""
    width, height = view.image_size
    mask = np.zeros((height, width), dtype=bool)
    projected = view.project(mesh.vertices)
    for triangle in projected[mesh.faces]:
        rows, cols = polygon(triangle[:, 1], triangle[:, 0], shape=mask.shape)
        mask[rows, cols] = True
    return mask


def test_femur_drr_outline_matches_the_projected_mesh_silhouette(meshes):
    femur_only = build_knee_phantom("S05", COARSE, meshes=meshes, parts=("femur",))
    centre = femur_only.meshes["femur"].vertices[:, 2].min() + np.array([0.0, 0.0, 60.0])
    centre[:2] = femur_only.volume.corners()[:, :2].mean(axis=0)
    # A lateral view along x, image 100 x 120 at 2 mm pitch: covers the distal
    # femur within the crop (the image, not the crop, cuts the shaft).
    view = XRayView.from_source_and_centre(centre - [700.0, 0.0, 0.0], centre + [300.0, 0.0, 0.0],
                                           [0.0, 0.0, 1.0], 2.0, (100, 120))
    line_integrals = render_drr(femur_only.volume, view)
    rendered = line_integrals > 0.5 * femur_only.tissue_mu["cortical"]
    expected = _silhouette(femur_only.meshes["femur"], view)
    # Ignore rows whose rays leave the crop at the top.
    top_row = int(np.ceil(view.project([[centre[0], centre[1], femur_only.volume.corners()[:, 2].max()]])[0, 1])) + 2
    rendered, expected = rendered[max(top_row, 0):], expected[max(top_row, 0):]
    iou = np.count_nonzero(rendered & expected) / np.count_nonzero(rendered | expected)
    assert iou > 0.9


def test_flexion_transform_rotates_the_tibia_posteriorly(meshes):
    transform = flexion_transform(meshes["femur"], 30.0)
    rotation = transform[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    ankle = np.array([80.0, 60.0, 500.0, 1.0])
    assert (transform @ ankle)[1] > ankle[1] + 100.0  # the distal tibia swings to +y
    flexed = build_knee_phantom("S05", (3.0, 3.0, 3.0), meshes=meshes, tibia_transform=transform)
    placed = build_knee_phantom("S05", (3.0, 3.0, 3.0), meshes=meshes)
    np.testing.assert_allclose(flexed.meshes["tibfib"].vertices,
                               trimesh.transform_points(placed.meshes["tibfib"].vertices, transform),
                               atol=1e-9)


def test_bad_input_raises(meshes):
    with pytest.raises(ValueError, match="voxel_mm"):
        build_knee_phantom("S05", (1.0, -1.0, 1.0), meshes=meshes)
    with pytest.raises(ValueError, match="parts"):
        build_knee_phantom("S05", COARSE, meshes=meshes, parts=("femur", "meniscus"))
    with pytest.raises(ValueError, match="joint_gap_mm"):
        build_knee_phantom("S05", COARSE, meshes=meshes, joint_gap_mm=0.0)
    with pytest.raises(ValueError, match="tibia_transform"):
        build_knee_phantom("S05", COARSE, meshes=meshes, tibia_transform=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="meshes"):
        build_knee_phantom("S05", COARSE, meshes={"femur": meshes["femur"]})
    with pytest.raises(ValueError, match="subject"):
        load_subject_meshes("S99")
    with pytest.raises(ValueError, match="angle_deg"):
        flexion_transform(meshes["femur"], float("nan"))
    with pytest.raises(ValueError, match="axis"):
        axial_clearance(meshes["tibfib"], meshes["femur"], axis=3)
