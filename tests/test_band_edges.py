"""Known-answer and reference tests of :func:`femtrack_core.contours.band_edges`.

The reference is the existing scikit-image path, ``extract_edges(image, ...,
mask=silhouette_band(...))``: without the polarity test band_edges must return
the same pixel set. Tolerance: >= 98 % agreement (intersection over union of
the two pixel sets). band_edges computes in float32 where scikit-image uses
float64, so a pixel whose gradient magnitude ties with a threshold or with a
neighbour's (non-maximum suppression) to ~1e-7 may differ; the band itself is
exact (integer squared distances, the same test as the distance transform of
silhouette_band), so there is no systematic difference. In practice the sets
are identical on all the scenes below.
"""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from femtrack_core.contours import band_edges, extract_edges, mask_outline, silhouette_band
from femtrack_core.validation.drr import Volume, render_drr, to_radiograph
from femtrack_core.geometry import XRayView

SIZE = 256
CENTRE = np.array([128.3, 121.7])  # (u, v) of the synthetic bone
OUTER, INNER = 60.0, 45.0  # px, outline and inner edge of the cortical shell
OFFSET = np.array([3.0, -2.0])  # px, error of the predicted silhouette
CANNY = dict(sigma=2.0, low_threshold=0.02, high_threshold=0.05)


def _disk_image(rng, radii_values, background=0.2, noise=0.01):
    """Concentric anti-aliased disks (bright bone), blurred, with Gaussian noise."""
    v, u = np.mgrid[:SIZE, :SIZE]
    distance = np.hypot(u - CENTRE[0], v - CENTRE[1])
    image = np.full((SIZE, SIZE), background)
    for radius, value in radii_values:  # outermost first
        coverage = np.clip(0.5 - (distance - radius), 0.0, 1.0)
        image = image * (1.0 - coverage) + value * coverage
    return ndimage.gaussian_filter(image, 1.0) + rng.normal(0.0, noise, image.shape)


def _predicted_circle(radius, n=800):
    """A predicted silhouette OFFSET from the truth, with analytic outward normals."""
    angle = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    normals = np.column_stack([np.cos(angle), np.sin(angle)])
    return CENTRE + OFFSET + (radius + 1.0) * normals, normals


def _reference(image, silhouette, band_px=25.0, mask=None, **canny):
    band = silhouette_band(silhouette, image.shape, band_px)
    if mask is not None:
        band &= mask
    return extract_edges(image, mask=band, **(canny or CANNY))


def _agreement(a, b) -> float:
    a, b = set(map(tuple, np.asarray(a, dtype=int))), set(map(tuple, np.asarray(b, dtype=int)))
    return len(a & b) / max(len(a | b), 1)


def _radii(pixels):
    return np.hypot(pixels[:, 0] - CENTRE[0], pixels[:, 1] - CENTRE[1])


# ----------------------------------------------------------------- known answers
def test_bright_disk_edges_lie_on_the_true_outline_with_inward_directions():
    rng = np.random.default_rng(0)
    image = _disk_image(rng, [(OUTER, 0.8)])
    silhouette, normals = _predicted_circle(OUTER)
    for kwargs in ({}, {"min_cosine": 0.5}):
        pixels, directions = band_edges(image, silhouette, normals, **kwargs, **CANNY)
        assert pixels.shape == directions.shape and pixels.shape[1] == 2
        assert np.all(np.abs(_radii(pixels) - OUTER) <= 1.0)
        # The whole outline is found: every 5 degree sector has edge pixels.
        angles = np.arctan2(pixels[:, 1] - CENTRE[1], pixels[:, 0] - CENTRE[0])
        assert len(np.unique(np.floor((angles + np.pi) / np.radians(5.0)))) == 72
        # Unit gradients pointing into the bright disk.
        np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-9)
        inward = (CENTRE - pixels) / _radii(pixels)[:, None]
        assert np.min(np.einsum("ij,ij->i", directions, inward)) > 0.95


def test_polarity_drops_the_inner_edge_of_a_cortical_shell():
    rng = np.random.default_rng(1)
    # Bright cortical annulus (0.8) around a darker cancellous core (0.45).
    image = _disk_image(rng, [(OUTER, 0.8), (INNER, 0.45)])
    silhouette, normals = _predicted_circle(OUTER)
    all_edges, _ = band_edges(image, silhouette, normals, **CANNY)
    outer_only, directions = band_edges(image, silhouette, normals, min_cosine=0.5, **CANNY)
    near_inner = np.abs(_radii(all_edges) - INNER) <= 1.5
    assert np.count_nonzero(near_inner) > 200  # the inner edge is within the band and found...
    assert not np.any(np.abs(_radii(outer_only) - INNER) <= 1.5)  # ...and dropped by polarity
    assert np.all(np.abs(_radii(outer_only) - OUTER) <= 1.0)
    # The test only removes pixels, and keeps the whole outer outline.
    assert set(map(tuple, outer_only)) <= set(map(tuple, all_edges))
    assert set(map(tuple, all_edges[np.abs(_radii(all_edges) - OUTER) <= 1.0])) == set(map(tuple, outer_only))


def test_polarity_follows_the_nearest_normal_rule():
    """g . (-n) > min_cosine |g|, n of the nearest rounded silhouette pixel (numpy/scipy reference)."""
    rng = np.random.default_rng(2)
    image = _disk_image(rng, [(OUTER, 0.8), (INNER, 0.45)], noise=0.03)
    silhouette, normals = _predicted_circle(OUTER, n=500)
    # A wavy normal field, so that the nearest pixel's normal matters.
    angle = np.arctan2(normals[:, 1], normals[:, 0]) + 0.6 * np.sin(5 * np.arctan2(normals[:, 1], normals[:, 0]))
    normals = np.column_stack([np.cos(angle), np.sin(angle)])
    edges, directions = band_edges(image, silhouette, normals, **CANNY)
    kept, _ = band_edges(image, silhouette, normals, min_cosine=0.3, **CANNY)
    rounded = np.round(silhouette)
    _, first = np.unique(rounded[:, 1] * SIZE + rounded[:, 0], return_index=True)
    first = np.sort(first)
    _, nearest = cKDTree(rounded[first]).query(edges)
    expected = -np.einsum("ij,ij->i", directions, normals[first][nearest]) > 0.3
    assert _agreement(kept, edges[expected]) >= 0.99  # ties of equidistant pixels may differ
    assert 0 < len(kept) < len(edges)


# ------------------------------------------------------- agreement with skimage
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.uint8, np.uint16])
def test_same_pixels_as_scikit_image_in_the_band(dtype):
    rng = np.random.default_rng(3)
    v, u = np.mgrid[:SIZE, :SIZE]
    image = _disk_image(rng, [(OUTER, 0.8), (INNER, 0.45)], noise=0.05)
    image += 0.3 * (np.hypot(u - 30.0, v - 200.0) < 50)  # another bone crossing the band
    image += ndimage.gaussian_filter(rng.normal(0.0, 0.4, image.shape), 2.0)  # texture: weak edges
    if np.issubdtype(dtype, np.integer):
        image = np.round((image - image.min()) / np.ptp(image) * np.iinfo(dtype).max)
    image = image.astype(dtype)
    silhouette, normals = _predicted_circle(OUTER)
    field_of_view = np.hypot(u - 120.0, v - 130.0) < 110.0  # cuts through the band
    for mask in (None, field_of_view):
        pixels, directions = band_edges(image, silhouette, normals, mask=mask, **CANNY)
        reference = _reference(image, silhouette, mask=mask)
        assert len(reference) > 500
        assert _agreement(pixels, reference) >= 0.98
        # Directions: the reference Sobel of the image smoothed as scikit-image does.
        scaled = (image - image.min()) / float(np.ptp(image))
        band = silhouette_band(silhouette, image.shape, 25.0) & (True if mask is None else mask)
        smoothed = ndimage.gaussian_filter(scaled * band, 2.0, mode="constant") / (
            ndimage.gaussian_filter(band.astype(float), 2.0, mode="constant") + np.finfo(float).eps)
        gradient = np.stack([ndimage.sobel(smoothed, axis=1), ndimage.sobel(smoothed, axis=0)], axis=-1)
        g = gradient[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
        np.testing.assert_allclose(directions, g / np.linalg.norm(g, axis=1)[:, None], atol=1e-4)


def test_same_pixels_as_scikit_image_at_the_image_border_and_for_other_parameters():
    rng = np.random.default_rng(4)
    v, u = np.mgrid[:200, :300]
    image = np.zeros((200, 300))
    for _ in range(5):
        centre, radius = rng.uniform([0, 0], [300, 200]), rng.uniform(20, 80)
        image += rng.uniform(0.2, 1.0) * (np.hypot(u - centre[0], v - centre[1]) < radius)
    image = ndimage.gaussian_filter(image, 1.0) + ndimage.gaussian_filter(rng.normal(0, 0.3, image.shape), 1.5)
    angle = np.linspace(0.0, 2.0 * np.pi, 1000, endpoint=False)
    # Partly outside the image: the band is clipped at the border.
    silhouette = np.column_stack([20.0 + 90.0 * np.cos(angle), 150.0 + 70.0 * np.sin(angle)])
    for band_px, sigma, low, high in [(25.0, 2.0, 0.02, 0.05), (7.5, 1.0, 0.01, 0.08), (40.0, 3.3, 0.0, 0.03),
                                      (3.0, 0.7, 0.02, 0.02)]:
        canny = dict(sigma=sigma, low_threshold=low, high_threshold=high)
        pixels, _ = band_edges(image, silhouette, band_px=band_px, **canny)
        reference = _reference(image, silhouette, band_px=band_px, **canny)
        assert len(reference) > 0
        assert _agreement(pixels, reference) >= 0.98, (band_px, sigma, low, high)


def _bone_drr(rng):
    """A phantom-free synthetic scene: the 8-bit DRR of an ellipsoidal bone with a
    cortical shell in a soft-tissue cylinder; the bone's projected mask, its
    outline and outward normals (from the noiseless bone-only line integrals)."""
    view = XRayView.from_source_and_centre([0.0, -400.0, 0.0], [0.0, 200.0, 0.0], [0.0, 0.0, 1.0], 0.5,
                                           (192, 192))
    spacing, n = 0.75, 80
    k, j, i = np.meshgrid(*(np.arange(n),) * 3, indexing="ij")
    x, y, z = ((index - (n - 1) / 2.0) * spacing for index in (i, j, k))
    rho = np.sqrt((x / 15.0) ** 2 + (y / 12.0) ** 2 + (z / 22.0) ** 2)
    outer = np.clip((1.0 - rho) * 15.0 / spacing + 0.5, 0.0, 1.0)  # ~ one-voxel partial volume
    inner = np.clip((0.85 - rho) * 15.0 / spacing + 0.5, 0.0, 1.0)
    bone = 0.05 * outer - 0.035 * inner  # cortex 0.05 /mm, cancellous 0.015 /mm
    tissue = 0.02 * (np.hypot(x, y) < 28.0) * (1.0 - outer)

    def drr(values):
        origin = (-(n - 1) / 2.0 * spacing,) * 3
        return render_drr(Volume.from_spacing(values.astype(np.float32), (spacing,) * 3, origin), view)

    image = to_radiograph(drr(bone + tissue), photons_per_pixel=2e4, blur_sigma_px=0.7, bits=8, rng=rng)
    mask = drr(outer) > 1.0  # chord through the bone > 1 mm
    outline = mask_outline(mask)
    coverage = ndimage.gaussian_filter(mask.astype(float), 2.0)
    rows_cols = outline[:, ::-1].T
    normals = -np.column_stack([ndimage.map_coordinates(ndimage.sobel(coverage, axis=1), rows_cols, order=1),
                                ndimage.map_coordinates(ndimage.sobel(coverage, axis=0), rows_cols, order=1)])
    return image, mask, outline, normals / np.linalg.norm(normals, axis=1)[:, None]


def test_same_pixels_as_scikit_image_on_a_synthetic_drr():
    rng = np.random.default_rng(5)
    image, mask, outline, normals = _bone_drr(rng)
    assert image.dtype == np.uint8
    predicted = outline + np.array([2.0, -3.0])
    everything, _ = band_edges(image, predicted, normals, band_px=20.0, **CANNY)
    reference = _reference(image, predicted, band_px=20.0)
    assert len(reference) > 300
    assert _agreement(everything, reference) >= 0.98
    # Polarity keeps the bone's outline and drops the inner edge of its cortical shell.
    kept, _ = band_edges(image, predicted, normals, band_px=20.0, min_cosine=0.5, **CANNY)
    assert set(map(tuple, kept)) <= set(map(tuple, everything))
    distance = cKDTree(outline).query(everything)[0]
    inside = mask[everything[:, 1].astype(int), everything[:, 0].astype(int)]
    # The strongest gradient of the blurred rim is 1.5-3 px inside the mask's
    # outline; the inner edge of the shell 5-14 px inside (thickness 15 % of the radii).
    on_outline = {tuple(p) for p in everything[distance <= 3.5]}
    inner_edge = {tuple(p) for p in everything[inside & (distance >= 5.0) & (distance <= 14.0)]}
    kept = set(map(tuple, kept))
    assert len(on_outline) > 300 and len(on_outline & kept) >= 0.95 * len(on_outline)
    assert len(inner_edge) > 200 and len(inner_edge & kept) <= 0.05 * len(inner_edge)


# ------------------------------------------------------------------ edge cases
def test_empty_band_and_flat_image_give_no_edges():
    rng = np.random.default_rng(6)
    image = _disk_image(rng, [(OUTER, 0.8)])
    outside = np.column_stack([np.linspace(-100.0, -40.0, 50), np.linspace(10.0, 200.0, 50)])
    for pixels, directions in (band_edges(image, outside), band_edges(image, np.zeros((0, 2))),
                               band_edges(np.full((50, 60), 7.0), [[20.0, 20.0]]),
                               band_edges(np.zeros((50, 60), dtype=np.uint8), [[20.0, 20.0]])):
        assert pixels.shape == (0, 2) and directions.shape == (0, 2)
    # A field of view excluding the whole band.
    pixels, _ = band_edges(image, _predicted_circle(OUTER)[0], mask=np.zeros(image.shape, dtype=bool))
    assert pixels.shape == (0, 2)


def test_bad_input_raises_value_error_naming_the_argument():
    image = np.zeros((40, 50))
    image[10:30, 10:30] = 1.0
    silhouette = np.array([[10.0, 10.0], [20.0, 10.0], [30.0, 20.0]])
    normals = np.array([[0.0, -1.0], [0.0, -1.0], [1.0, 0.0]])
    cases = [
        (dict(image=np.zeros((4, 5, 3))), r"image: expected a non-empty \(H, W\) array, got shape \(4, 5, 3\)"),
        (dict(image=np.zeros((0, 5))), r"image: expected a non-empty"),
        (dict(image=np.full((40, 50), 1 + 1j)), r"image: expected a real numeric array, got dtype complex128"),
        (dict(image=np.where(image > 0, np.nan, 0.0)), r"image: expected finite values, got 400 NaN"),
        (dict(image=np.where(image > 0, np.inf, 0.0)), r"image: expected finite values"),
        (dict(silhouette_pixels=np.zeros((3, 3))), r"silhouette_pixels: expected shape \(N, 2\), got \(3, 3\)"),
        (dict(silhouette_pixels=[[np.nan, 1.0]]), r"silhouette_pixels: expected finite values"),
        (dict(silhouette_normals=normals[:2]), r"silhouette_normals: expected shape \(3, 2\), got \(2, 2\)"),
        (dict(silhouette_normals=np.zeros((3, 2))), r"silhouette_normals: expected non-zero normals, got 3"),
        (dict(band_px=0.0), r"band_px: expected a finite number > 0, got 0.0"),
        (dict(band_px=np.nan), r"band_px: expected a finite number > 0"),
        (dict(sigma=-1.0), r"sigma: expected a finite number > 0, got -1.0"),
        (dict(low_threshold=0.1, high_threshold=0.05), r"low_threshold, high_threshold: expected finite "
                                                         r"0 <= low <= high, got low 0.1, high 0.05"),
        (dict(low_threshold=-0.01), r"low_threshold, high_threshold: expected finite 0 <= low <= high"),
        (dict(high_threshold=np.inf), r"low_threshold, high_threshold: expected finite"),
        (dict(min_cosine=1.0), r"min_cosine: expected a number in \(-1, 1\) or None, got 1.0"),
        (dict(min_cosine=-1.5), r"min_cosine: expected a number in \(-1, 1\)"),
        (dict(min_cosine=np.nan), r"min_cosine: expected a number in \(-1, 1\)"),
        (dict(min_cosine=0.5, silhouette_normals=None), r"min_cosine: the polarity test needs silhouette_normals"),
        (dict(mask=np.ones((50, 40), dtype=bool)), r"mask: expected shape \(40, 50\) \(the image's\), got \(50, 40\)"),
    ]
    for change, message in cases:
        arguments = dict(image=image, silhouette_pixels=silhouette, silhouette_normals=normals)
        arguments.update(change)
        positional = [arguments.pop(name) for name in ("image", "silhouette_pixels", "silhouette_normals")]
        with pytest.raises(ValueError, match=message):
            band_edges(*positional, **arguments)
