"""Radiographs as the tracker reads them: field of view, intensity window, polarity.

Real fluoroscopy differs from the DRRs a renderer makes in three ways that
matter to an edge-based tracker:

* **Field of view.** An image intensifier exposes a disc and leaves the
  corners unexposed (a constant grey); a collimator exposes a rectangle. The
  border of the exposed region is the strongest edge in the image and is
  never a bone edge. :func:`detect_field_of_view` finds it so that edges are
  only taken inside.
* **Intensity.** 8-bit, 16-bit or float data with any offset and gain, and
  outliers (hot or dead pixels, burnt-in text). :class:`IntensityWindow`
  maps the robust range of the pixels inside the field of view (percentiles,
  never the global minimum and maximum) to [0, 1], so the edge thresholds
  mean the same on every image.
* **Polarity.** The usual fluoroscopy display shows high attenuation *dark*
  (bone dark, air bright); DRRs are usually bone *bright*. The tracker works
  bone-bright; a bone-dark window inverts. :func:`outline_contrast` measures
  which way round an image is from the intensities just inside and just
  outside a model's projected outline: the automatic decision, and the
  per-frame check that a pose agrees with its image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from femtrack_core._checks import as_array, as_image, as_mask, positive

#: Image polarities: ``"bright"`` (bone bright, as DRRs), ``"dark"`` (bone dark, the usual fluoroscopy
#: display), ``"auto"`` (decided per view from the image at initialisation).
POLARITIES = ("auto", "bright", "dark")
#: Field-of-view rules: ``"auto"`` (detect the exposed disc or rectangle) or ``"none"`` (the whole image).
FIELD_OF_VIEW_RULES = ("auto", "none")

#: Percentiles of the pixels inside the field of view that the window maps to 0 and 1: the
#: extremes but for a few hundred pixels of a 1024^2 image (hot pixels, burnt-in text). Not
#: narrower: the brightest 0.5 % of a radiograph's pixels are where bones overlap, whose outlines
#: the tracker needs (:func:`~femtrack_core.contours.band_edges` keeps 25 % headroom either side).
WINDOW_PERCENTILES = (0.05, 99.95)
#: Long side of the downsampled image the field of view is detected on, px.
_DETECTION_SIZE = 256
#: Fraction of the image the unexposed collar must cover to count as a field-of-view border.
_MIN_COLLAR_FRACTION = 0.02


@dataclass(frozen=True)
class FieldOfView:
    """The exposed region of a radiograph.

    Attributes
    ----------
    mask : (H, W) bool
        Pixels whose edges may be used: the exposed region shrunk by a margin,
        so that its border never shows as an edge.
    kind : {"full", "circle", "rectangle", "given"}
        What was found: no border (the whole image), an image intensifier's
        disc, a collimated rectangle, or a mask the user gave.
    description : str
        One line for the operator, e.g. ``"circle, centre (512, 498) px, radius 471 px"``.
    """

    mask: np.ndarray
    kind: str
    description: str

    @classmethod
    def full(cls, shape) -> "FieldOfView":
        """The whole image (``field_of_view: none``, or nothing detected)."""
        height, width = (int(n) for n in shape)
        return cls(np.ones((height, width), dtype=bool), "full", f"the whole {width} x {height} image")

    @classmethod
    def from_mask(cls, mask) -> "FieldOfView":
        """A user's mask (True: exposed)."""
        mask = np.asarray(mask)
        if mask.ndim != 2 or not np.any(mask):
            raise ValueError(f"mask: expected a (H, W) mask with some pixels set, got shape {mask.shape}")
        mask = mask.astype(bool)
        return cls(mask, "given", f"given mask, {100 * mask.mean():.0f} % of the image")


def detect_field_of_view(image, *, margin_px: float = 6.0) -> FieldOfView:
    """Find the exposed disc (image intensifier) or rectangle (collimator) of a radiograph.

    Steps (on the image downsampled to a long side of 256 px): (1) the
    **collar**: pixels connected to the image border whose value is that of
    the border itself (the unexposed or fully saturated surround: constant up
    to noise); (2) if it covers less than 2 % of the image, there is no
    border to avoid (a full-field image, like a DRR); (3) otherwise the
    exposed region is the largest region outside the collar, holes filled;
    (4) its outline is fitted by a circle, else by an axis-aligned rectangle;
    a fit is accepted when 90 % of the outline lies within 2 % of the image
    size of it. A surround of any other shape is not a border (it is the
    air around a limb, or the bone of a silhouette image): the whole image
    is used then, so that no bone outline is ever masked. Separately, (5) a straight
    collimator edge (a row or column near a side across which the intensity
    steps along 60 % of the image or more) narrows the region to a rectangle. The result is
    shrunk by ``margin_px`` at full resolution.

    Parameters
    ----------
    image : (H, W) array
        A radiograph, any real dtype and polarity.
    margin_px : float, px
        How far inside the exposed region's border edges may be used.

    Returns
    -------
    FieldOfView
    """
    image = as_image("image", image)
    if not margin_px >= 0:
        raise ValueError(f"margin_px: expected a number >= 0, got {margin_px!r}")
    height, width = image.shape
    factor = max(1, int(np.ceil(max(height, width) / _DETECTION_SIZE)))
    small = _block_mean(image.astype(np.float64), factor)
    exposed = _exposed_region(small)
    top, left, bottom, right = _collimator_edges(small)
    collimated = (top, left, bottom, right) != (0, 0) + small.shape
    if exposed is None and not collimated:
        return FieldOfView.full(image.shape)
    circle = _fit_circle(exposed) if exposed is not None else None
    rectangle = _fit_rectangle(exposed) if exposed is not None and circle is None else None
    if circle is None and rectangle is None and not collimated:
        # A surround of another shape is not a field-of-view border: it is the air around a limb,
        # or the bone itself on a silhouette image, whose outline must not be masked.
        return FieldOfView.full(image.shape)
    if circle is not None:
        (cu, cv), radius = circle
        cu, cv, radius = (cu + 0.5) * factor - 0.5, (cv + 0.5) * factor - 0.5, radius * factor
        kind, description = "circle", f"circle, centre ({cu:.0f}, {cv:.0f}) px, radius {radius:.0f} px"
        region = _disc(height, width, cu, cv, radius - margin_px)
    else:
        if rectangle is not None:
            top, left = max(top, rectangle[0]), max(left, rectangle[1])
            bottom, right = min(bottom, rectangle[2]), min(right, rectangle[3])
        kind, description = "rectangle", ""
        region = np.ones((height, width), dtype=bool)
    region = region & _rectangle(height, width, top * factor + margin_px, left * factor + margin_px,
                                 bottom * factor - margin_px, right * factor - margin_px)
    if not np.any(region):
        return FieldOfView.full(image.shape)
    if kind == "rectangle":
        rows, cols = np.nonzero(region)
        description = f"rectangle, rows {rows.min()}-{rows.max()}, columns {cols.min()}-{cols.max()} px"
    elif collimated:
        description += ", collimated"
    return FieldOfView(region, kind, description)


@dataclass(frozen=True)
class IntensityWindow:
    """The grey levels mapped to 0 and 1 before edge detection, with the polarity.

    ``scaled = (value - low) / (high - low)`` for a bone-bright image; a
    bone-dark one is inverted (``1 - scaled``), so that the tracker always
    sees bone bright. The edge detector clips it to [-0.25, 1.25].

    Attributes
    ----------
    low, high : float
        Grey levels of the robust range (``low < high``), in the image's units.
    polarity : {"bright", "dark"}
    """

    low: float
    high: float
    polarity: str = "bright"

    def __post_init__(self):
        if not (np.isfinite(self.low) and np.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"low, high: expected finite low < high, got {self.low!r}, {self.high!r}")
        if self.polarity not in ("bright", "dark"):
            raise ValueError(f"polarity: expected 'bright' or 'dark', got {self.polarity!r}")

    @classmethod
    def from_image(cls, image, mask=None, *, polarity: str = "bright",
                   percentiles=None) -> "IntensityWindow":
        """The robust range of ``image`` inside ``mask`` (percentiles of a subsample of about 65k pixels).

        A flat region gets a window one grey level wide (it has no edges either way).

        Raises
        ------
        ValueError
            If the mask leaves no pixel.
        """
        image = as_image("image", image)
        low_pct, high_pct = (float(p) for p in (WINDOW_PERCENTILES if percentiles is None else percentiles))
        if not 0.0 <= low_pct < high_pct <= 100.0:
            raise ValueError(f"percentiles: expected 0 <= low < high <= 100, got {percentiles!r}")
        stride = max(1, int(np.sqrt(image.size / 65536)))
        sample = image[::stride, ::stride]
        if mask is not None:
            sample = sample[as_mask("mask", mask, image.shape)[::stride, ::stride]]
        if sample.size == 0:
            raise ValueError("mask: expected some pixels inside the field of view, got none")
        low, high = (float(v) for v in np.percentile(sample, [low_pct, high_pct]))
        if not high > low:
            # A flat field (e.g. no exposure): nothing to detect, and a unit window keeps it flat.
            high = low + 1.0
        return cls(low, high, polarity)

    def with_polarity(self, polarity: str) -> "IntensityWindow":
        return IntensityWindow(self.low, self.high, polarity)

    def as_endpoints(self) -> tuple[float, float]:
        """``(value mapped to 0, value mapped to 1)``: ``(low, high)`` bright, ``(high, low)`` dark."""
        return (self.low, self.high) if self.polarity == "bright" else (self.high, self.low)

    def apply(self, image) -> np.ndarray:
        """The scaled, bone-bright image clipped to [0, 1], (H, W) float32 (for display)."""
        zero, one = self.as_endpoints()
        scaled = (np.asarray(image, dtype=np.float32) - np.float32(zero)) / np.float32(one - zero)
        return np.clip(scaled, 0.0, 1.0)


def outline_contrast(image, pixels, normals, *, mask=None, depths_px=(2.0, 4.0, 6.0, 8.0)) -> np.ndarray:
    """Inside minus outside grey level across a projected outline, per outline point.

    For outline point ``p`` with outward normal ``n`` the image is sampled
    (nearest pixel) at ``p - d n`` (inside) and ``p + d n`` (outside) for each
    depth ``d``; the contrast is the mean inside minus the mean outside. On
    a bone-bright image a model outline on its bone has mostly positive
    contrast, on a bone-dark one mostly negative; an outline beside the bone
    has either sign about equally often.

    Parameters
    ----------
    image : (H, W) array
    pixels : (J, 2) float, px
        Outline points ``(u, v)`` (e.g. :func:`~femtrack_core.silhouette.contour_outline`).
    normals : (J, 2) float
        Unit outward normals.
    mask : (H, W) bool, optional
        Samples outside it (and outside the image) are not used.
    depths_px : sequence of float, px

    Returns
    -------
    contrast : (J,) float
        In the image's grey levels; NaN where a side had no usable sample.
    """
    image = as_image("image", image)
    pixels = as_array("pixels", pixels, (None, 2))
    normals = as_array("normals", normals, (len(pixels), 2))
    depths = np.asarray([positive("depths_px", d) for d in depths_px])
    usable = np.ones(image.shape, dtype=bool) if mask is None else as_mask("mask", mask, image.shape)
    height, width = image.shape

    def side_mean(sign):
        points = pixels[:, None, :] + sign * depths[None, :, None] * normals[:, None, :]   # (J, D, 2)
        cols, rows = np.rint(points[..., 0]).astype(np.int64), np.rint(points[..., 1]).astype(np.int64)
        inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        cols, rows = np.clip(cols, 0, width - 1), np.clip(rows, 0, height - 1)
        valid = inside & usable[rows, cols]
        values = np.where(valid, image[rows, cols].astype(np.float64), 0.0)
        counts = valid.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts > 0, values.sum(axis=1) / counts, np.nan)

    return side_mean(-1.0) - side_mean(1.0)


def bright_fraction(contrast) -> tuple[float, int]:
    """Fraction of outline points whose inside is brighter than their outside, and how many were usable.

    Parameters
    ----------
    contrast : (J,) float
        :func:`outline_contrast` (NaN entries are not counted).

    Returns
    -------
    fraction : float
        In [0, 1] (0.5 where no point was usable).
    count : int
    """
    contrast = np.asarray(contrast, dtype=float)
    usable = np.isfinite(contrast) & (contrast != 0.0)
    count = int(usable.sum())
    return (float(np.mean(contrast[usable] > 0)) if count else 0.5), count


# ----------------------------------------------------------------- internals
def _block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over ``factor`` x ``factor`` blocks (the ragged last row/column of blocks is averaged too)."""
    if factor == 1:
        return image
    height, width = image.shape
    padded_h, padded_w = -(-height // factor) * factor, -(-width // factor) * factor
    padded = np.pad(image, ((0, padded_h - height), (0, padded_w - width)), mode="edge")
    return padded.reshape(padded_h // factor, factor, padded_w // factor, factor).mean(axis=(1, 3))


def _exposed_region(small: np.ndarray) -> np.ndarray | None:
    """The exposed region inside an unexposed collar, or ``None`` if there is no collar."""
    ring = np.concatenate([small[0], small[-1], small[1:-1, 0], small[1:-1, -1]])
    level = float(np.median(ring))
    spread = float(np.percentile(small, 99) - np.percentile(small, 1))
    if spread <= 0:
        return None
    # The collar is constant up to noise: its pixels lie within a few percent of the range of its level.
    noise = float(np.median(np.abs(ring - level)))
    tolerance = max(0.03 * spread, 4.0 * 1.4826 * noise)
    near_level = np.abs(small - level) <= tolerance
    labels, count = ndimage.label(near_level)
    touching = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    touching = touching[touching > 0]
    collar = np.isin(labels, touching)
    if collar.mean() < _MIN_COLLAR_FRACTION or collar.mean() > 0.9:
        return None
    labels, count = ndimage.label(~collar)
    if count == 0:
        return None
    sizes = ndimage.sum_labels(np.ones_like(labels), labels, index=np.arange(1, count + 1))
    exposed = ndimage.binary_fill_holes(labels == 1 + int(np.argmax(sizes)))
    return exposed if exposed.mean() > 0.05 else None


def _outline_points(region: np.ndarray) -> np.ndarray:
    """``(u, v)`` of the region's outline pixels that are not on the image border."""
    outline = region & ~ndimage.binary_erosion(region)
    outline[0, :] = outline[-1, :] = outline[:, 0] = outline[:, -1] = False
    rows, cols = np.nonzero(outline)
    return np.column_stack([cols, rows]).astype(float)


def _fit_circle(region: np.ndarray):
    """``((u, v), radius)`` of a circle the region's outline follows, or ``None``."""
    points = _outline_points(region)
    if len(points) < 20:
        return None
    # Algebraic (Kasa) fit: u^2 + v^2 + D u + E v + F = 0.
    design = np.column_stack([points, np.ones(len(points))])
    rhs = -(points ** 2).sum(axis=1)
    (d, e, f), *_ = np.linalg.lstsq(design, rhs, rcond=None)
    centre = np.array([-d / 2.0, -e / 2.0])
    squared = centre @ centre - f
    if not squared > 0:
        return None
    radius = float(np.sqrt(squared))
    residual = np.abs(np.linalg.norm(points - centre, axis=1) - radius)
    tolerance = 0.02 * max(region.shape)
    return (tuple(centre), radius) if np.mean(residual <= tolerance) >= 0.9 else None


def _fit_rectangle(region: np.ndarray):
    """``(top, left, bottom, right)`` (bottom/right exclusive) of an axis-aligned rectangular region, or ``None``."""
    rows, cols = np.nonzero(region)
    top, bottom, left, right = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    box = (bottom - top) * (right - left)
    return (int(top), int(left), int(bottom), int(right)) if region.sum() >= 0.95 * box else None


def _collimator_edges(small: np.ndarray) -> tuple[int, int, int, int]:
    """``(top, left, bottom, right)`` of the region inside straight collimator edges (the image if none).

    A collimator blade's shadow ends along a straight line parallel to an
    image side: across it the intensity steps, with the same sign, along most
    of the line; anatomy's edges are local. The strongest such line within
    the outer 35 % of each side is taken if its step has one sign along 60 %
    of its length, is large against the image's contrast there, and is the
    steepest step within 4 px along 80 % of that length (a straight line).
    """
    height, width = small.shape
    spread = float(np.percentile(small, 99) - np.percentile(small, 1))
    bounds = [0, 0, height, width]
    if spread <= 0:
        return tuple(bounds)
    smooth = ndimage.uniform_filter(small, 3)
    for axis in (0, 1):
        lines = smooth if axis == 0 else smooth.T
        n = lines.shape[0]
        steps = lines[2:] - lines[:-2]                     # step across line i + 1
        rising, falling = steps > 0.05 * spread, steps < -0.05 * spread
        consistent = np.maximum(rising.mean(axis=1), falling.mean(axis=1))
        # The step's size where it has the line's dominant sign (a blade spans the exposed width only).
        dominant = np.where((rising.sum(axis=1) >= falling.sum(axis=1))[:, None], rising, falling)
        strength = np.array([np.median(np.abs(row[keep])) if keep.any() else 0.0
                             for row, keep in zip(steps, dominant)])
        # Where along each column (for axis 0) the step is steepest: a blade's edge is a straight line,
        # an anatomical edge meanders.
        steepest = np.abs(steps)
        reach = int(0.35 * n)
        for side in (0, 1):
            candidates = range(0, reach) if side == 0 else range(n - 2 - reach, n - 2)
            best, best_strength = None, 0.15 * spread
            for i in candidates:
                if not (consistent[i] >= 0.6 and strength[i] > best_strength):
                    continue
                window = steepest[max(0, i - 4):i + 5]
                on_line = np.abs(np.argmax(window, axis=0) - (i - max(0, i - 4))) <= 1
                if on_line[dominant[i]].mean() >= 0.8:
                    best, best_strength = i, strength[i]
            if best is None:
                continue
            # The blade is on the border's side of its edge; the exposed region is inwards.
            line = best + 1
            if side == 0:
                bounds[axis] = max(bounds[axis], line + 1)
            else:
                bounds[axis + 2] = min(bounds[axis + 2], line)
    return tuple(bounds)


def _disc(height, width, cu, cv, radius) -> np.ndarray:
    rows, cols = np.ogrid[:height, :width]
    return (cols - cu) ** 2 + (rows - cv) ** 2 <= max(radius, 0.0) ** 2


def _rectangle(height, width, top, left, bottom, right) -> np.ndarray:
    rows, cols = np.ogrid[:height, :width]
    return (rows >= top) & (rows < bottom) & (cols >= left) & (cols < right)


@dataclass(frozen=True)
class PreparedView:
    """How one view's image of a frame is read (:meth:`ImagePreparation.prepare`).

    Attributes
    ----------
    field_of_view : FieldOfView
    window : IntensityWindow
        This frame's window, with the view's polarity.
    polarity_note : str
        How the polarity was set, e.g. ``"dark (auto: 9 % of the model outline brighter inside)"``.
    """

    field_of_view: FieldOfView
    window: IntensityWindow
    polarity_note: str


class ImagePreparation:
    """Per-view field of view and polarity of a tracked sequence, and each frame's window.

    The field of view is detected once per view (and again if the image
    size changes or after :meth:`reset`); the polarity is the parameter, or
    with ``"auto"`` decided by :meth:`decide_polarity` at initialisation
    from the image and the initial pose; the window is re-estimated on every
    frame (exposure changes).

    Parameters
    ----------
    polarity : {"auto", "bright", "dark"}
    field_of_view : {"auto", "none"}
    fov_margin_px : float, px
        :func:`detect_field_of_view`'s margin.
    """

    def __init__(self, polarity: str = "auto", field_of_view: str = "auto", *, fov_margin_px: float = 6.0):
        if polarity not in POLARITIES:
            raise ValueError(f"image_polarity: expected one of {POLARITIES}, got {polarity!r}")
        if field_of_view not in FIELD_OF_VIEW_RULES:
            raise ValueError(f"field_of_view: expected one of {FIELD_OF_VIEW_RULES}, got {field_of_view!r}")
        self._polarity_rule = polarity
        self._fov_rule = field_of_view
        self._margin = float(fov_margin_px)
        self.reset()

    def reset(self) -> None:
        """Forget the fields of view and the polarity decisions (a new sequence)."""
        self._fields: list = [None, None]
        if self._polarity_rule == "auto":
            self._polarities = [None, None]
            self._notes = ["bright (auto, not yet decided)"] * 2
        else:
            self._polarities = [self._polarity_rule] * 2
            self._notes = [f"{self._polarity_rule} (image_polarity parameter)"] * 2

    @property
    def polarity_rule(self) -> str:
        return self._polarity_rule

    def polarity(self, view: int) -> str | None:
        """The view's polarity, ``None`` while ``"auto"`` has not decided it."""
        return self._polarities[view]

    def field_of_view(self, view: int, image, user_mask=None) -> FieldOfView:
        """The view's field of view (a given mask wins; detected once and cached otherwise)."""
        if user_mask is not None:
            return FieldOfView.from_mask(as_mask("masks", user_mask, np.shape(image)))
        cached = self._fields[view]
        if cached is None or cached.mask.shape != np.shape(image):
            cached = (detect_field_of_view(image, margin_px=self._margin) if self._fov_rule == "auto"
                      else FieldOfView.full(np.shape(image)))
            self._fields[view] = cached
        return cached

    def prepare(self, view: int, image, user_mask=None) -> PreparedView:
        """The field of view, this frame's window and the polarity of one view's image."""
        field_of_view = self.field_of_view(view, image, user_mask)
        polarity = self._polarities[view] or "bright"
        window = IntensityWindow.from_image(image, field_of_view.mask, polarity=polarity)
        return PreparedView(field_of_view, window, self._notes[view])

    def decide_polarity(self, view: int, image, outline_pixels, outline_normals, field_of_view: FieldOfView,
                        *, min_points: int = 20) -> None:
        """Decide an ``"auto"`` view's polarity from the image around a model outline (once per sequence).

        The outline is the projected model at the initial pose: on its bone
        the inside is brighter than the outside along most of the outline on
        a bone-bright image and darker on a bone-dark one
        (:func:`outline_contrast`). Nothing happens if the polarity is a
        parameter or already decided.
        """
        if self._polarities[view] is not None:
            return
        fraction, count = bright_fraction(outline_contrast(image, outline_pixels, outline_normals,
                                                           mask=field_of_view.mask))
        polarity = "bright" if fraction >= 0.5 else "dark"
        self._polarities[view] = polarity
        basis = (f"{100 * fraction:.0f} % of {count} outline points brighter inside than outside"
                 if count >= min_points else f"only {count} outline points could be compared")
        self._notes[view] = f"{polarity} (auto: {basis})"
