"""Digitally reconstructed radiographs (DRRs) from CT-like volumes (paper 2.4.1).

A DRR pixel is the line integral of the linear attenuation coefficient along the
ray from the X-ray source to that pixel's centre on the detector,
``L = integral mu(x) dl`` (dimensionless: mm times 1/mm). :func:`render_drr`
computes it for any :class:`~femtrack_core.geometry.XRayView`;
:func:`to_radiograph` turns it into a displayable 8- or 16-bit image
(Beer–Lambert, optional quantum noise and detector blur).

Volume conventions
------------------
* ``Volume.values`` is indexed ``values[k, j, i]`` (slowest to fastest), i.e. a
  ``(nz, ny, nx)`` array; ``Volume.affine`` maps the voxel index
  ``(i, j, k, 1)`` (column order x, y, z) to world millimetres. Integer indices
  are voxel *centres*; the volume occupies ``[-0.5, n - 0.5]`` along each index
  axis and is zero outside.
* Between voxel centres attenuation is trilinear; in the outer half voxel it is
  constant (clamped to the edge voxel), so a uniform volume integrates to
  exactly its value times the chord length through its box.
* The readers return world coordinates in the patient frame **LPS** (x to the
  patient's left, y posterior, z superior; the DICOM convention). NIfTI (RAS)
  and NRRD data in other spaces are converted.

The ray marcher is compiled with numba (parallel over detector rows).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import scipy.ndimage

from femtrack_core._checks import as_array, positive
from femtrack_core.geometry import XRayView

#: Linear attenuation of water at an effective energy of ~70 keV, 1/mm.
MU_WATER_PER_MM = 0.02

#: NRRD ``space`` names whose axes are flipped relative to LPS (x, y, z).
_NRRD_SPACE_TO_LPS_SIGNS = {
    "left-posterior-superior": (1, 1, 1), "lps": (1, 1, 1),
    "right-anterior-superior": (-1, -1, 1), "ras": (-1, -1, 1),
    "left-anterior-superior": (1, -1, 1), "las": (1, -1, 1),
}


@dataclass(frozen=True)
class Volume:
    """A voxel volume of linear attenuation coefficients.

    Attributes
    ----------
    values : (nz, ny, nx) float32, 1/mm
        Attenuation ``mu >= 0`` at voxel centres, indexed ``values[k, j, i]``.
    affine : (4, 4) float
        Maps voxel index ``(i, j, k, 1)`` to world mm; last row ``[0, 0, 0, 1]``,
        invertible linear part (any rotation, axis flip or anisotropic spacing).
    """

    values: np.ndarray
    affine: np.ndarray

    def __post_init__(self):
        values = np.asarray(self.values)
        if values.ndim != 3 or min(values.shape) < 1:
            raise ValueError(f"values: expected a non-empty (nz, ny, nx) array, got shape {values.shape}")
        if values.dtype.kind not in "fiu":
            raise ValueError(f"values: expected a numeric array, got dtype {values.dtype}")
        values = np.ascontiguousarray(values, dtype=np.float32)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"values: expected finite attenuation, got "
                             f"{int(np.count_nonzero(~np.isfinite(values)))} NaN or infinite voxels")
        minimum = float(values.min())
        if minimum < 0:
            raise ValueError(f"values: expected attenuation >= 0 (convert HU with Volume.from_hounsfield), "
                             f"got minimum {minimum:.4g}")
        affine = as_array("affine", self.affine, (4, 4))
        if not np.allclose(affine[3], [0, 0, 0, 1], atol=1e-12):
            raise ValueError(f"affine: expected last row [0, 0, 0, 1], got {affine[3].tolist()}")
        linear = affine[:3, :3]
        if abs(np.linalg.det(linear)) < 1e-12 * max(np.linalg.norm(linear), 1e-300) ** 3:
            raise ValueError("affine: expected an invertible 3x3 linear part, got a singular one")
        # A read-only view: freezes the volume without freezing the caller's array.
        values = values.view()
        values.flags.writeable = False
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "affine", affine)

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_hounsfield(cls, hounsfield, affine, mu_water: float = MU_WATER_PER_MM) -> "Volume":
        """Build from CT numbers: ``mu = mu_water * (1 + HU / 1000)``, clipped at 0.

        Parameters
        ----------
        hounsfield : (nz, ny, nx) float, HU
            CT numbers indexed ``[k, j, i]`` (air -1000, water 0).
        affine : (4, 4) float
            Voxel index ``(i, j, k, 1)`` to world mm.
        mu_water : float, 1/mm
            Attenuation of water at the simulated effective energy.
        """
        mu_water = positive("mu_water", mu_water)
        hounsfield = np.asarray(hounsfield, dtype=np.float32)
        if hounsfield.ndim != 3:
            raise ValueError(f"hounsfield: expected an (nz, ny, nx) array, got shape {hounsfield.shape}")
        if not np.all(np.isfinite(hounsfield)):
            raise ValueError("hounsfield: expected finite CT numbers, got NaN or infinite voxels")
        mu = np.float32(mu_water) * (np.float32(1.0) + hounsfield / np.float32(1000.0))
        return cls(np.maximum(mu, np.float32(0.0), out=mu), affine)

    @classmethod
    def from_spacing(cls, values, spacing, origin=(0.0, 0.0, 0.0)) -> "Volume":
        """Axis-aligned volume: voxel ``(i, j, k)`` at ``origin + (i dx, j dy, k dz)``.

        Parameters
        ----------
        values : (nz, ny, nx) float, 1/mm
        spacing : (3,) float, mm
            ``(dx, dy, dz)``, in index order ``(i, j, k)``.
        origin : (3,) float, mm
            World position of the centre of voxel ``(0, 0, 0)``.
        """
        spacing = as_array("spacing", spacing, (3,))
        if np.any(spacing <= 0):
            raise ValueError(f"spacing: expected values > 0, got {spacing.tolist()}")
        affine = np.eye(4)
        affine[:3, :3] = np.diag(spacing)
        affine[:3, 3] = as_array("origin", origin, (3,))
        return cls(values, affine)

    # ------------------------------------------------------------------ readers
    @property
    def shape(self) -> tuple:
        """``(nz, ny, nx)``."""
        return self.values.shape

    @property
    def spacing(self) -> np.ndarray:
        """Voxel pitch ``(dx, dy, dz)`` along the index axes ``(i, j, k)``, mm."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def index_to_world(self, indices) -> np.ndarray:
        """World mm (N, 3) of fractional voxel indices ``(i, j, k)`` (N, 3)."""
        indices = as_array("indices", indices, (None, 3))
        return indices @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, points) -> np.ndarray:
        """Fractional voxel indices ``(i, j, k)`` (N, 3) of world points (N, 3) mm."""
        points = as_array("points", points, (None, 3))
        return np.linalg.solve(self.affine[:3, :3], (points - self.affine[:3, 3]).T).T

    def corners(self) -> np.ndarray:
        """World mm (8, 3) of the corners of the volume's box (voxel edges)."""
        nz, ny, nx = self.shape
        grid = np.array(np.meshgrid([-0.5, nx - 0.5], [-0.5, ny - 0.5], [-0.5, nz - 0.5],
                                    indexing="ij")).reshape(3, -1).T
        return self.index_to_world(grid)


# ----------------------------------------------------------------------- render
def render_drr(volume: Volume, view: XRayView, *, step_mm: float | None = None) -> np.ndarray:
    """Line integrals of attenuation from the source to every pixel centre.

    Each ray is clipped to the volume's box and sampled at the midpoints of
    equal steps (trilinear interpolation); the sum times the step is the line
    integral. Rays that miss the box integrate to 0.

    Parameters
    ----------
    volume : Volume
        Attenuation, 1/mm.
    view : XRayView
        Source and detector; the detector is assumed to lie beyond the volume
        (rays are integrated over the whole box, not stopped at the detector).
    step_mm : float, mm, optional
        Sampling step along each ray (shortened per ray so that an integer
        number of steps spans its chord). Default: the smallest voxel pitch
        (halving it changes phantom DRRs by < 1e-4 relative, at twice the time).

    Returns
    -------
    line_integrals : (height, width) float32, dimensionless
        ``image[v, u]`` = integral of mu along the ray to pixel ``(u, v)``.
    """
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a Volume, got {type(volume).__name__}")
    if not isinstance(view, XRayView):
        raise ValueError(f"view: expected an XRayView, got {type(view).__name__}")
    step = float(volume.spacing.min()) if step_mm is None else positive("step_mm", step_mm)
    world_to_index = np.linalg.inv(volume.affine)
    linear = np.ascontiguousarray(world_to_index[:3, :3])
    source_index = linear @ view.source + world_to_index[:3, 3]
    width, height = view.image_size
    image = np.zeros((height, width), dtype=np.float32)
    _march_rays(volume.values, linear, source_index, view.source,
                view.detector_origin, view.pixel_spacing[0] * view.detector_u,
                view.pixel_spacing[1] * view.detector_v, step, image)
    return image


@numba.njit(cache=True)
def _clip_to_slab(start, rate, upper, t_enter, t_exit):
    """Narrow ``[t_enter, t_exit]`` to where ``start + t rate`` is in ``[-0.5, upper]``."""
    if abs(rate) < 1e-15:
        if start < -0.5 or start > upper:
            return t_enter, -1.0
        return t_enter, t_exit
    t_low = (-0.5 - start) / rate
    t_high = (upper - start) / rate
    if t_low > t_high:
        t_low, t_high = t_high, t_low
    return max(t_enter, t_low), min(t_exit, t_high)


@numba.njit(parallel=True, cache=True)
def _march_rays(values, world_to_index, source_index, source, detector_origin,
                pixel_step_u, pixel_step_v, step, image):
    """Numba kernel of :func:`render_drr`: one ray per pixel, rows in parallel."""
    nz, ny, nx = values.shape
    height, width = image.shape
    m = world_to_index
    for v in numba.prange(height):
        for u in range(width):
            # Step 1: unit world direction to the pixel centre, and its image
            # in index space (index units per mm along the ray).
            wx = detector_origin[0] + u * pixel_step_u[0] + v * pixel_step_v[0] - source[0]
            wy = detector_origin[1] + u * pixel_step_u[1] + v * pixel_step_v[1] - source[1]
            wz = detector_origin[2] + u * pixel_step_u[2] + v * pixel_step_v[2] - source[2]
            length = np.sqrt(wx * wx + wy * wy + wz * wz)
            rate_i = (m[0, 0] * wx + m[0, 1] * wy + m[0, 2] * wz) / length
            rate_j = (m[1, 0] * wx + m[1, 1] * wy + m[1, 2] * wz) / length
            rate_k = (m[2, 0] * wx + m[2, 1] * wy + m[2, 2] * wz) / length
            # Step 2: slab clipping of the ray to the box [-0.5, n - 0.5]^3.
            t_enter, t_exit = _clip_to_slab(source_index[0], rate_i, nx - 0.5, 0.0, np.inf)
            t_enter, t_exit = _clip_to_slab(source_index[1], rate_j, ny - 0.5, t_enter, t_exit)
            t_enter, t_exit = _clip_to_slab(source_index[2], rate_k, nz - 0.5, t_enter, t_exit)
            if t_exit <= t_enter:
                continue
            # Step 3: midpoint rule with trilinear samples, clamped to the edge
            # voxels in the outer half voxel.
            n_steps = max(1, int(np.ceil((t_exit - t_enter) / step)))
            actual_step = (t_exit - t_enter) / n_steps
            total = 0.0
            for s in range(n_steps):
                t = t_enter + (s + 0.5) * actual_step
                x = min(max(source_index[0] + t * rate_i, 0.0), nx - 1.0)
                y = min(max(source_index[1] + t * rate_j, 0.0), ny - 1.0)
                z = min(max(source_index[2] + t * rate_k, 0.0), nz - 1.0)
                i0 = int(x)
                j0 = int(y)
                k0 = int(z)
                i1 = min(i0 + 1, nx - 1)
                j1 = min(j0 + 1, ny - 1)
                k1 = min(k0 + 1, nz - 1)
                fx = x - i0
                fy = y - j0
                fz = z - k0
                c00 = values[k0, j0, i0] + fx * (values[k0, j0, i1] - values[k0, j0, i0])
                c01 = values[k0, j1, i0] + fx * (values[k0, j1, i1] - values[k0, j1, i0])
                c10 = values[k1, j0, i0] + fx * (values[k1, j0, i1] - values[k1, j0, i0])
                c11 = values[k1, j1, i0] + fx * (values[k1, j1, i1] - values[k1, j1, i0])
                lower_plane = c00 + fy * (c01 - c00)
                upper_plane = c10 + fy * (c11 - c10)
                total += lower_plane + fz * (upper_plane - lower_plane)
            image[v, u] = total * actual_step


# ------------------------------------------------------------------- radiograph
def to_radiograph(line_integrals, *, photons_per_pixel: float | None = None,
                  blur_sigma_px: float = 0.0, bits: int = 8, window=None,
                  bones_bright: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
    """Convert line integrals to a displayable X-ray image.

    Steps: Beer–Lambert transmission ``I / I0 = exp(-L)``; optional quantum
    noise (counts ~ Poisson(N0 exp(-L)) with ``N0 = photons_per_pixel``);
    optional Gaussian detector blur of the counts; log transform back to an
    attenuation estimate ``L' = -ln(I / I0)`` (counts of 0 are taken as 0.5
    photon so the log stays finite); linear window of ``L'`` to the full
    unsigned range.

    Display convention: with ``bones_bright=True`` (default, as on a
    fluoroscope monitor and in radiographs) grey level increases with
    attenuation: air dark, bone bright. ``bones_bright=False`` gives the raw
    detector polarity (grey level increasing with transmitted intensity,
    i.e. the same window reversed).

    Parameters
    ----------
    line_integrals : (H, W) float, dimensionless
        Output of :func:`render_drr`; must be >= 0.
    photons_per_pixel : float, optional
        Unattenuated photon count per pixel ``N0`` (sets the noise level);
        ``None`` for a noiseless image.
    blur_sigma_px : float, pixels
        Standard deviation of the Gaussian detector blur; 0 for none.
    bits : {8, 16}
        Output depth: uint8 or uint16.
    window : (2,) float, optional
        ``(low, high)`` range of ``L'`` mapped to ``[0, 2**bits - 1]``
        (clipped outside). Default: ``(min, max)`` of ``line_integrals``, so
        that noise does not shift the window.
    bones_bright : bool
        Display polarity (see above).
    rng : numpy.random.Generator, optional
        Noise source; required for reproducible noise (default: a fresh
        unseeded generator).

    Returns
    -------
    image : (H, W) uint8 or uint16
    """
    line_integrals = np.asarray(line_integrals, dtype=np.float64)
    if line_integrals.ndim != 2:
        raise ValueError(f"line_integrals: expected an (H, W) array, got shape {line_integrals.shape}")
    if not np.all(np.isfinite(line_integrals)):
        raise ValueError("line_integrals: expected finite values, got NaN or infinite pixels")
    if line_integrals.min() < 0:
        raise ValueError(f"line_integrals: expected values >= 0, got minimum {line_integrals.min():.4g}")
    if bits not in (8, 16):
        raise ValueError(f"bits: expected 8 or 16, got {bits!r}")
    blur = float(blur_sigma_px)
    if not np.isfinite(blur) or blur < 0:
        raise ValueError(f"blur_sigma_px: expected a finite number >= 0, got {blur_sigma_px!r}")
    if window is None:
        low, high = float(line_integrals.min()), float(line_integrals.max())
    else:
        low, high = as_array("window", window, (2,))
        if high <= low:
            raise ValueError(f"window: expected low < high, got ({low}, {high})")
    if high <= low:
        # A constant image: any window maps it to one grey level; widen it.
        high = low + 1.0
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")

    # Step 1: Beer–Lambert transmission (relative to I0), with quantum noise.
    transmission = np.exp(-line_integrals)
    if photons_per_pixel is not None:
        photons = positive("photons_per_pixel", photons_per_pixel)
        generator = rng if rng is not None else np.random.default_rng()
        transmission = generator.poisson(photons * transmission) / photons
        transmission = np.maximum(transmission, 0.5 / photons)
    # Step 2: detector blur acts on the detected intensity.
    if blur > 0:
        transmission = scipy.ndimage.gaussian_filter(transmission, blur, mode="nearest")
    # Step 3: log transform and window to the output range.
    attenuation = -np.log(transmission)
    maximum = 2 ** bits - 1
    scaled = np.clip((attenuation - low) / (high - low), 0.0, 1.0)
    if not bones_bright:
        scaled = 1.0 - scaled
    return np.round(scaled * maximum).astype(np.uint8 if bits == 8 else np.uint16)


# ---------------------------------------------------------------------- readers
def _volume_from_file_values(values_kji, affine_lps, units: str, mu_water: float) -> Volume:
    """Volume from raw file values (HU or mu) already in ``[k, j, i]`` order."""
    if units == "hu":
        return Volume.from_hounsfield(values_kji, affine_lps, mu_water)
    if units == "mu":
        return Volume(values_kji, affine_lps)
    raise ValueError(f"units: expected 'hu' or 'mu', got {units!r}")


def _existing_path(name: str, path) -> Path:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{name}: expected an existing path, got {str(path)!r}")
    return path


def read_nifti(path, *, units: str = "hu", mu_water: float = MU_WATER_PER_MM) -> Volume:
    """Read a NIfTI-1/2 CT (``.nii`` or ``.nii.gz``) with nibabel.

    The file's best affine (sform, else qform) maps ``(i, j, k)`` to RAS mm;
    it is converted to LPS. Scale slope/intercept are applied.

    Parameters
    ----------
    path : str or Path
    units : {'hu', 'mu'}
        Whether the stored values are CT numbers (converted with
        :meth:`Volume.from_hounsfield`) or attenuation in 1/mm.
    mu_water : float, 1/mm
        Used for ``units='hu'``.
    """
    import nibabel

    image = nibabel.load(str(_existing_path("path", path)))
    data = np.asarray(image.get_fdata(dtype=np.float32))
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"path: expected a 3-D NIfTI volume, got shape {data.shape}")
    ras_to_lps = np.diag([-1.0, -1.0, 1.0, 1.0])
    return _volume_from_file_values(np.ascontiguousarray(data.transpose(2, 1, 0)),
                                    ras_to_lps @ image.affine, units, mu_water)


def read_nrrd(path, *, units: str = "hu", mu_water: float = MU_WATER_PER_MM) -> Volume:
    """Read an NRRD CT (``.nrrd``/``.nhdr``, raw or gzip) with pynrrd.

    Uses ``space directions`` and ``space origin`` (``space`` LPS, RAS or LAS,
    converted to LPS); without them the voxels are unit-spaced with ``spacings``
    if given.

    Parameters
    ----------
    path : str or Path
    units : {'hu', 'mu'}
    mu_water : float, 1/mm
    """
    import nrrd

    data, header = nrrd.read(str(_existing_path("path", path)), index_order="F")
    if data.ndim != 3:
        raise ValueError(f"path: expected a 3-D NRRD volume, got {data.ndim} dimensions")
    affine = np.eye(4)
    if "space directions" in header:
        directions = np.asarray(header["space directions"], dtype=float)
        if directions.shape != (3, 3) or not np.all(np.isfinite(directions)):
            raise ValueError(f"path: expected 3 finite 'space directions', got {directions.tolist()}")
        # Row a of 'space directions' is the world step of index axis a.
        affine[:3, :3] = directions.T
        affine[:3, 3] = np.asarray(header.get("space origin", np.zeros(3)), dtype=float)
        space = str(header.get("space", "left-posterior-superior")).lower()
        if space not in _NRRD_SPACE_TO_LPS_SIGNS:
            raise ValueError(f"path: expected an LPS, RAS or LAS 'space', got {space!r}")
        affine = np.diag(list(_NRRD_SPACE_TO_LPS_SIGNS[space]) + [1.0]) @ affine
    elif "spacings" in header:
        affine[:3, :3] = np.diag(np.asarray(header["spacings"], dtype=float))
    values = np.ascontiguousarray(np.asarray(data, dtype=np.float32).transpose(2, 1, 0))
    return _volume_from_file_values(values, affine, units, mu_water)


def read_dicom_series(folder, *, mu_water: float = MU_WATER_PER_MM) -> Volume:
    """Read a CT DICOM series (one folder, one series) with pydicom.

    Slices are ordered along the slice normal (row x column direction
    cosines) by ``ImagePositionPatient``; the slice step must be uniform
    (within 1 %). Pixel values are rescaled to HU with ``RescaleSlope`` and
    ``RescaleIntercept`` and converted to attenuation. DICOM is LPS already.

    Parameters
    ----------
    folder : str or Path
        Folder whose files (any name) hold the slices; non-image files and
        files without ``ImagePositionPatient`` are ignored.
    mu_water : float, 1/mm
    """
    import pydicom

    folder = _existing_path("folder", folder)
    if not folder.is_dir():
        raise ValueError(f"folder: expected a directory, got file {str(folder)!r}")
    slices = []
    for file in sorted(p for p in folder.iterdir() if p.is_file()):
        try:
            dataset = pydicom.dcmread(file)
        except pydicom.errors.InvalidDicomError:
            continue
        if "PixelData" in dataset and "ImagePositionPatient" in dataset:
            slices.append(dataset)
    if len(slices) < 2:
        raise ValueError(f"folder: expected at least 2 DICOM image slices, got {len(slices)}")
    series = {str(s.get("SeriesInstanceUID", "")) for s in slices}
    if len(series) != 1:
        raise ValueError(f"folder: expected one series, got {len(series)} SeriesInstanceUIDs")
    orientation = np.asarray(slices[0].ImageOrientationPatient, dtype=float)
    along_row, along_column = orientation[:3], orientation[3:]
    normal = np.cross(along_row, along_column)
    positions = np.array([np.asarray(s.ImagePositionPatient, dtype=float) for s in slices])
    order = np.argsort(positions @ normal)
    slices, positions = [slices[n] for n in order], positions[order]
    steps = np.diff(positions, axis=0)
    step_lengths = np.linalg.norm(steps, axis=1)
    if step_lengths.min() < 1e-6 or np.ptp(step_lengths) > 0.01 * step_lengths.mean():
        raise ValueError(f"folder: expected uniformly spaced distinct slices, got steps "
                         f"{step_lengths.min():.4g} to {step_lengths.max():.4g} mm")
    # PixelSpacing is (row pitch, column pitch); index i runs along a row.
    row_pitch, column_pitch = (float(x) for x in slices[0].PixelSpacing)
    affine = np.eye(4)
    affine[:3, 0] = along_row * column_pitch
    affine[:3, 1] = along_column * row_pitch
    affine[:3, 2] = steps.mean(axis=0)
    affine[:3, 3] = positions[0]
    hounsfield = np.stack([s.pixel_array.astype(np.float32) * float(s.get("RescaleSlope", 1.0))
                           + float(s.get("RescaleIntercept", 0.0)) for s in slices])
    return Volume.from_hounsfield(hounsfield, affine, mu_water)
