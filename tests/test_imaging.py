"""Reading radiographs (femtrack_core.imaging): field of view, intensity window, polarity."""

import numpy as np
import pytest

from femtrack_core.imaging import (FieldOfView, ImagePreparation, IntensityWindow, bright_fraction,
                                   detect_field_of_view, outline_contrast)

SIZE = 512


def _leg(rng, size=SIZE):
    """A bone-bright test radiograph: dark air around a soft-tissue band with a brighter bone, noise."""
    rows, cols = np.mgrid[:size, :size].astype(float)
    image = np.full((size, size), 20.0)
    skin = size * (0.27 + 0.05 * np.sin(rows / size * 5.0))                  # a limb's outline is not straight
    image[np.abs(cols - size / 2) < skin] = 90.0                             # soft tissue
    image[(cols - size / 2) ** 2 / 60 ** 2 + (rows - size / 2) ** 2 / 150 ** 2 < 1] = 200.0   # bone
    return np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)


def _disc(size=SIZE, radius=0.45):
    rows, cols = np.mgrid[:size, :size]
    return (cols - size / 2) ** 2 + (rows - size / 2) ** 2 <= (radius * size) ** 2


def test_a_full_field_image_has_no_border():
    image = _leg(np.random.default_rng(0))
    field = detect_field_of_view(image)
    assert field.kind == "full" and field.mask.all()


def test_a_silhouette_image_is_not_masked():
    """A constant surround of another shape (air, a binary silhouette) is not a field-of-view border."""
    silhouette = np.zeros((SIZE, SIZE), np.uint8)
    silhouette[100:400, 200:300] = 1
    silhouette[150:200, 150:350] = 1
    assert detect_field_of_view(silhouette).kind == "full"


@pytest.mark.parametrize("collar", [0, 255])
def test_an_image_intensifier_disc_is_found_in_either_polarity(collar):
    image = 255 - _leg(np.random.default_rng(1))  # bone dark, air bright
    image = np.where(_disc(), image, collar).astype(np.uint8)
    field = detect_field_of_view(image, margin_px=6.0)
    assert field.kind == "circle"
    inside = _disc(radius=0.45 - 8 / SIZE)
    outside = ~_disc(radius=0.45 - 4 / SIZE)
    assert field.mask[inside].mean() > 0.99 and not field.mask[outside].any()


def test_collimator_blades_narrow_the_field():
    image = _leg(np.random.default_rng(2)).astype(int)
    blade = np.ones((SIZE, SIZE), bool)
    blade[60:450, 80:430] = False
    image = np.clip(image + 70 * blade, 0, 255).astype(np.uint8)  # the blades attenuate: brighter, bone bright
    field = detect_field_of_view(image)
    assert field.kind == "rectangle"
    rows, cols = np.nonzero(field.mask)
    assert 60 <= rows.min() <= 75 and 435 <= rows.max() < 450 and 80 <= cols.min() <= 95 and 415 <= cols.max() < 430


def test_the_window_ignores_a_hot_pixel_and_reads_16_bit():
    image = (_leg(np.random.default_rng(3)).astype(np.uint16) * 8 + 1000)
    image[10, 10] = 65535
    window = IntensityWindow.from_image(image)
    assert 1000 <= window.low < 1300 and 2500 < window.high < 3100
    scaled = window.apply(image)
    assert scaled.dtype == np.float32 and scaled.min() >= 0 and scaled.max() <= 1
    dark = window.with_polarity("dark")
    np.testing.assert_allclose(dark.apply(image), 1.0 - scaled, atol=1e-6)


def test_a_flat_image_gets_a_unit_window_and_bad_input_is_named():
    window = IntensityWindow.from_image(np.full((8, 8), 7, np.uint8))
    assert (window.low, window.high) == (7.0, 8.0)
    with pytest.raises(ValueError, match="low, high"):
        IntensityWindow(3.0, 3.0)
    with pytest.raises(ValueError, match="polarity"):
        IntensityWindow(0.0, 1.0, "grey")
    with pytest.raises(ValueError, match="mask"):
        IntensityWindow.from_image(np.ones((8, 8)), np.zeros((8, 8), bool))
    with pytest.raises(ValueError, match="image: expected finite"):
        IntensityWindow.from_image(np.full((8, 8), np.nan))
    with pytest.raises(ValueError, match="image_polarity"):
        ImagePreparation(polarity="grey")


def _ellipse_outline(n=200):
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pixels = np.column_stack([SIZE / 2 + 60 * np.cos(angles), SIZE / 2 + 150 * np.sin(angles)])
    normals = np.column_stack([np.cos(angles) / 60, np.sin(angles) / 150])
    return pixels, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_outline_contrast_tells_the_polarity_and_a_misplaced_outline():
    image = _leg(np.random.default_rng(4))
    pixels, normals = _ellipse_outline()
    assert bright_fraction(outline_contrast(image, pixels, normals))[0] > 0.95
    assert bright_fraction(outline_contrast(255 - image, pixels, normals))[0] < 0.05
    beside = pixels + [120.0, 0.0]  # the outline next to the bone
    fraction, count = bright_fraction(outline_contrast(image, beside, normals))
    assert count > 100 and 0.2 < fraction < 0.8


def test_preparation_decides_the_polarity_once_per_sequence():
    image = 255 - _leg(np.random.default_rng(5))
    preparation = ImagePreparation("auto", "auto")
    assert preparation.polarity(0) is None
    pixels, normals = _ellipse_outline()
    field = preparation.field_of_view(0, image)
    preparation.decide_polarity(0, image, pixels, normals, field)
    prepared = preparation.prepare(0, image)
    assert prepared.window.polarity == "dark" and prepared.polarity_note.startswith("dark (auto:")
    preparation.decide_polarity(0, 255 - image, pixels, normals, field)  # decided: kept
    assert preparation.polarity(0) == "dark"
    preparation.reset()
    assert preparation.polarity(0) is None
    fixed = ImagePreparation("bright", "none")
    assert fixed.prepare(1, image).window.polarity == "bright"
    given = fixed.field_of_view(1, image, _disc())
    assert isinstance(given, FieldOfView) and given.kind == "given"
