"""Known-answer tests of the DRR renderer, the radiograph conversion and the CT readers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from femtrack_core.validation.drr import (MU_WATER_PER_MM, Volume, read_dicom_series, read_nifti, read_nrrd,
                               render_drr, to_radiograph)
from femtrack_core.geometry import XRayView

MU = 0.05  # 1/mm, sphere attenuation
RADIUS = 8.0  # mm
VOXEL = 0.25  # mm

# Source 400 mm in front of the origin, detector 200 mm behind it: magnification 1.5.
SOURCE_DISTANCE, DETECTOR_DISTANCE = 400.0, 600.0


def _view(size=97, pitch=0.5) -> XRayView:
    return XRayView.from_source_and_centre([0.0, -SOURCE_DISTANCE, 0.0],
                                           [0.0, DETECTOR_DISTANCE - SOURCE_DISTANCE, 0.0],
                                           [0.0, 0.0, 1.0], pitch, (size, size))


def _sphere_volume(centre, linear=None, shape=None) -> Volume:
    """A sphere of radius RADIUS with a one-voxel linear partial-volume edge."""
    centre = np.asarray(centre, dtype=float)
    linear = np.diag([VOXEL] * 3) if linear is None else np.asarray(linear)
    if shape is None:
        n = int(np.ceil(2 * (RADIUS + 2) / VOXEL))
        shape = (n, n, n)
    nz, ny, nx = shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    index = np.stack([i, j, k], axis=-1).reshape(-1, 3).astype(float)
    index_centre = (np.array([nx, ny, nz]) - 1) / 2.0
    offsets = (index - index_centre) @ linear.T
    fraction = np.clip(0.5 - (np.linalg.norm(offsets, axis=1) - RADIUS) / VOXEL, 0.0, 1.0)
    affine = np.eye(4)
    affine[:3, :3] = linear
    affine[:3, 3] = centre - linear @ index_centre
    return Volume((MU * fraction).reshape(shape).astype(np.float32), affine)


@pytest.fixture(scope="module")
def centred_sphere():
    view = _view()
    return view, render_drr(_sphere_volume([0.0, 0.0, 0.0]), view)


def test_line_integral_through_centre_is_diameter_times_mu(centred_sphere):
    view, image = centred_sphere
    # The central pixel (48, 48) of a 97 x 97 image lies on the ray through the centre.
    assert image[48, 48] == pytest.approx(2 * RADIUS * MU, rel=2e-3)


def test_off_centre_chords_match_two_sqrt_r2_minus_d2(centred_sphere):
    view, image = centred_sphere
    pixels = np.array([[48, 48], [60, 48], [48, 30], [58, 60], [36, 56], [48, 66], [67, 48]], dtype=float)
    distance = view.back_project(pixels).distance_to(np.zeros((len(pixels), 3)))
    assert np.all(distance < 0.85 * RADIUS)
    expected = 2 * np.sqrt(RADIUS ** 2 - distance ** 2) * MU
    measured = image[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    # Chord lengths to 0.05 mm (the partial-volume edge of the voxelised sphere).
    np.testing.assert_allclose(measured, expected, atol=0.05 * MU, rtol=2e-3)


def test_projected_disc_matches_the_analytic_outline(centred_sphere):
    view, image = centred_sphere
    height, width = image.shape
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    distance = view.back_project(pixels).distance_to(np.zeros((len(pixels), 3))).reshape(height, width)
    # A chord of 1 mm is 0.016 mm inside the outline: a threshold of 1 mm * mu
    # is the outline to well under a pixel (0.33 mm at the sphere).
    rendered = image > 1.0 * MU
    analytic = distance < RADIUS
    clear_of_edge = np.abs(distance - RADIUS) > 0.1
    assert np.array_equal(rendered[clear_of_edge], analytic[clear_of_edge])
    # Radius of the disc: the cone tangent to the sphere, cut by the detector.
    radius_px = DETECTOR_DISTANCE * np.tan(np.arcsin(RADIUS / SOURCE_DISTANCE)) / 0.5
    assert np.sqrt(rendered.sum() / np.pi) == pytest.approx(radius_px, abs=0.3)


def test_peak_is_at_the_projection_of_an_off_axis_sphere_centre():
    view = _view()
    pixel = np.array([[62.0, 31.0]])  # (u, v) = (column, row)
    centre = view.back_project(pixel).point_at(SOURCE_DISTANCE - 3.0)[0]
    image = render_drr(_sphere_volume(centre), view)
    np.testing.assert_allclose(view.project(centre[None]), pixel, atol=1e-9)
    assert np.unravel_index(np.argmax(image), image.shape) == (31, 62)
    assert image[31, 62] == pytest.approx(2 * RADIUS * MU, rel=2e-3)


def test_rotated_anisotropic_affine_renders_the_same_sphere(centred_sphere):
    view, reference = centred_sphere
    rotation = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    flip = np.diag([1.0, -1.0, 1.0])  # a left-handed index frame, as in many CTs
    linear = rotation @ flip @ np.diag([0.22, 0.3, 0.26])
    image = render_drr(_sphere_volume([0.0, 0.0, 0.0], linear, shape=(80, 70, 90)), view)
    assert np.abs(image - reference).max() < 0.02 * reference.max()


def test_uniform_box_integrates_to_exact_chord_lengths():
    spacing, shape = np.array([0.5, 0.4, 0.3]), (30, 40, 50)
    volume = Volume.from_spacing(np.full(shape, MU, np.float32), spacing, origin=[-10.0, -5.0, -4.0])
    view = XRayView.from_source_and_centre([10.0, -300.0, 15.0], [-5.0, 250.0, -10.0],
                                           [0.0, 0.0, 1.0], 1.0, (41, 37))
    image = render_drr(volume, view, step_mm=0.7)
    # Chord of each ray through the box [-0.5, n - 0.5] in index space.
    height, width = image.shape
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = view.back_project(np.column_stack([u.ravel(), v.ravel()]).astype(float))
    low, high = volume.corners().min(axis=0), volume.corners().max(axis=0)
    with np.errstate(divide="ignore"):
        t1 = (low - rays.origins) / rays.directions
        t2 = (high - rays.origins) / rays.directions
    t_enter = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
    chord = np.clip(np.maximum(t1, t2).min(axis=1) - t_enter, 0.0, None)
    np.testing.assert_allclose(image.ravel(), MU * chord, atol=1e-5)
    assert np.count_nonzero(chord == 0) > 0 and np.count_nonzero(chord > 0) > 0


def test_render_rejects_bad_arguments(centred_sphere):
    view, _ = centred_sphere
    volume = Volume.from_spacing(np.zeros((2, 2, 2)), [1, 1, 1])
    with pytest.raises(ValueError, match="step_mm"):
        render_drr(volume, view, step_mm=0.0)
    with pytest.raises(ValueError, match="volume"):
        render_drr(np.zeros((2, 2, 2)), view)
    with pytest.raises(ValueError, match="view"):
        render_drr(volume, "lateral")


def test_volume_validation():
    with pytest.raises(ValueError, match="values"):
        Volume(np.full((2, 2, 2), -0.1), np.eye(4))
    with pytest.raises(ValueError, match="values"):
        Volume(np.full((2, 2, 2), np.nan), np.eye(4))
    with pytest.raises(ValueError, match="values"):
        Volume(np.zeros((4, 4)), np.eye(4))
    with pytest.raises(ValueError, match="affine"):
        Volume(np.zeros((2, 2, 2)), np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="affine"):
        Volume(np.zeros((2, 2, 2)), np.ones((3, 4)))
    with pytest.raises(ValueError, match="spacing"):
        Volume.from_spacing(np.zeros((2, 2, 2)), [1.0, -1.0, 1.0])


def test_from_hounsfield_converts_and_clips():
    hounsfield = np.array([-1200.0, -1000.0, 0.0, 1000.0]).reshape(1, 1, 4)
    volume = Volume.from_hounsfield(hounsfield, np.eye(4), mu_water=0.02)
    np.testing.assert_allclose(volume.values.ravel(), [0.0, 0.0, 0.02, 0.04], atol=1e-7)
    assert volume.values.dtype == np.float32
    with pytest.raises(ValueError, match="mu_water"):
        Volume.from_hounsfield(hounsfield, np.eye(4), mu_water=-1.0)


# ------------------------------------------------------------------ radiograph
def test_radiograph_is_monotonic_windowed_and_bone_bright():
    line_integrals = np.linspace(0.0, 5.0, 200).reshape(10, 20)
    image = to_radiograph(line_integrals)
    assert image.dtype == np.uint8
    assert image.ravel()[0] == 0 and image.ravel()[-1] == 255
    assert np.all(np.diff(image.ravel().astype(int)) >= 0)
    deep = to_radiograph(line_integrals, bits=16)
    assert deep.dtype == np.uint16 and deep.max() == 65535
    dark_bone = to_radiograph(line_integrals, bones_bright=False)
    np.testing.assert_array_equal(dark_bone, 255 - image)
    windowed = to_radiograph(line_integrals, window=(1.0, 2.0))
    assert windowed[line_integrals <= 1.0].max() == 0 and windowed[line_integrals >= 2.0].min() == 255


def test_poisson_noise_has_the_expected_mean_and_variance():
    photons, level, window = 1e4, 1.0, (0.9, 1.1)
    line_integrals = np.full((256, 256), level)
    image = to_radiograph(line_integrals, photons_per_pixel=photons, bits=16, window=window,
                          rng=np.random.default_rng(7)).astype(float)
    scale = 65535 / (window[1] - window[0])
    expected_counts = photons * np.exp(-level)
    # Delta method: var(-ln(n / N0)) = 1 / E[n]; E[-ln] = L + 1 / (2 E[n]).
    assert image.var() == pytest.approx(scale ** 2 / expected_counts, rel=0.05)
    assert image.mean() == pytest.approx(scale * (level - window[0] + 0.5 / expected_counts), rel=2e-3)


def test_noise_is_seeded_and_blur_reduces_it():
    line_integrals = np.full((64, 64), 2.0)
    noisy = [to_radiograph(line_integrals, photons_per_pixel=1e3, window=(1.5, 2.5),
                           rng=np.random.default_rng(seed)) for seed in (3, 3, 4)]
    np.testing.assert_array_equal(noisy[0], noisy[1])
    assert not np.array_equal(noisy[0], noisy[2])
    blurred = to_radiograph(line_integrals, photons_per_pixel=1e3, window=(1.5, 2.5), blur_sigma_px=1.5,
                            rng=np.random.default_rng(3))
    assert blurred.astype(float).std() < 0.5 * noisy[0].astype(float).std()


def test_radiograph_rejects_bad_arguments():
    good = np.ones((4, 4))
    for kwargs, name in [({"bits": 12}, "bits"), ({"blur_sigma_px": -1}, "blur_sigma_px"),
                         ({"photons_per_pixel": 0}, "photons_per_pixel"), ({"window": (2, 1)}, "window"),
                         ({"rng": 5}, "rng")]:
        with pytest.raises(ValueError, match=name):
            to_radiograph(good, **kwargs)
    with pytest.raises(ValueError, match="line_integrals"):
        to_radiograph(-good)
    with pytest.raises(ValueError, match="line_integrals"):
        to_radiograph(np.ones(4))


# --------------------------------------------------------------------- readers
#: A small oblique, anisotropic CT: index (i, j, k) to LPS mm.
_LPS_AFFINE = np.eye(4)
_LPS_AFFINE[:3, :3] = (Rotation.from_euler("z", 30, degrees=True).as_matrix()
                       @ np.diag([0.7, 0.6, 1.5]))
_LPS_AFFINE[:3, 3] = [-20.0, 35.0, 110.0]
_HU = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6) * 20.0 - 1000.0  # [k, j, i]


def _assert_is_the_test_ct(volume):
    np.testing.assert_allclose(volume.affine, _LPS_AFFINE, atol=1e-5)
    np.testing.assert_allclose(volume.values, Volume.from_hounsfield(_HU, _LPS_AFFINE).values, atol=1e-6)


def test_read_nifti_converts_ras_to_lps(tmp_path):
    nibabel = pytest.importorskip("nibabel")
    ras_affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ _LPS_AFFINE
    image = nibabel.Nifti1Image(_HU.transpose(2, 1, 0).astype(np.int16), ras_affine)
    image.set_sform(ras_affine, code=1)
    nibabel.save(image, tmp_path / "ct.nii.gz")
    _assert_is_the_test_ct(read_nifti(tmp_path / "ct.nii.gz"))
    attenuation = Volume.from_hounsfield(_HU, _LPS_AFFINE).values
    nibabel.save(nibabel.Nifti1Image(attenuation.transpose(2, 1, 0), ras_affine), tmp_path / "mu.nii")
    np.testing.assert_allclose(read_nifti(tmp_path / "mu.nii", units="mu").values, attenuation)
    with pytest.raises(ValueError, match="units"):
        read_nifti(tmp_path / "ct.nii.gz", units="kelvin")
    with pytest.raises(ValueError, match="path"):
        read_nifti(tmp_path / "missing.nii")


@pytest.mark.parametrize("space", ["left-posterior-superior", "right-anterior-superior"])
@pytest.mark.parametrize("encoding", ["raw", "gzip"])
def test_read_nrrd_honours_space_directions(tmp_path, space, encoding):
    nrrd = pytest.importorskip("nrrd")
    to_space = np.diag([1.0, 1.0, 1.0]) if space.startswith("left") else np.diag([-1.0, -1.0, 1.0])
    header = {"space": space, "encoding": encoding,
              "space directions": (to_space @ _LPS_AFFINE[:3, :3]).T,
              "space origin": to_space @ _LPS_AFFINE[:3, 3]}
    nrrd.write(str(tmp_path / "ct.nrrd"), _HU.transpose(2, 1, 0).astype(np.int16), header, index_order="F")
    _assert_is_the_test_ct(read_nrrd(tmp_path / "ct.nrrd"))


def _write_dicom_series(folder, hounsfield, affine, slope=2.0, intercept=-1024.0):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    series_uid = generate_uid()
    along_row = affine[:3, 0] / np.linalg.norm(affine[:3, 0])
    along_column = affine[:3, 1] / np.linalg.norm(affine[:3, 1])
    # Files named in reverse slice order: the reader must sort by position.
    for k in range(hounsfield.shape[0]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        dataset = pydicom.Dataset()
        dataset.file_meta = meta
        dataset.SOPClassUID = meta.MediaStorageSOPClassUID
        dataset.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        dataset.SeriesInstanceUID = series_uid
        dataset.Modality = "CT"
        dataset.ImageOrientationPatient = [float(x) for x in np.concatenate([along_row, along_column])]
        dataset.ImagePositionPatient = [float(x) for x in affine[:3, 3] + k * affine[:3, 2]]
        dataset.PixelSpacing = [float(np.linalg.norm(affine[:3, 1])), float(np.linalg.norm(affine[:3, 0]))]
        dataset.Rows, dataset.Columns = hounsfield.shape[1], hounsfield.shape[2]
        dataset.SamplesPerPixel, dataset.PhotometricInterpretation = 1, "MONOCHROME2"
        dataset.BitsAllocated, dataset.BitsStored, dataset.HighBit, dataset.PixelRepresentation = 16, 16, 15, 1
        dataset.RescaleSlope, dataset.RescaleIntercept = slope, intercept
        stored = np.round((hounsfield[k] - intercept) / slope).astype(np.int16)
        dataset.PixelData = stored.tobytes()
        dataset.save_as(folder / f"slice_{hounsfield.shape[0] - k:03d}.dcm", enforce_file_format=True)


def test_read_dicom_series_sorts_slices_and_honours_orientation(tmp_path):
    _write_dicom_series(tmp_path, _HU, _LPS_AFFINE)
    (tmp_path / "notes.txt").write_text("not a DICOM file")
    _assert_is_the_test_ct(read_dicom_series(tmp_path))


def test_read_dicom_series_rejects_uneven_slices(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    _write_dicom_series(tmp_path, _HU, _LPS_AFFINE)
    last = sorted(tmp_path.iterdir())[0]
    dataset = pydicom.dcmread(last)
    dataset.ImagePositionPatient = [float(x) + 0.9 for x in dataset.ImagePositionPatient]
    dataset.save_as(last)
    with pytest.raises(ValueError, match="folder"):
        read_dicom_series(tmp_path)
    with pytest.raises(ValueError, match="folder"):
        read_dicom_series(tmp_path / "none")


def test_mu_water_default_is_physical():
    # Water at 60-80 keV: 0.018-0.021 /mm.
    assert 0.018 <= MU_WATER_PER_MM <= 0.021
