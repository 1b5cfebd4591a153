"""When a tracked pose cannot be trusted: the tests behind a LOST frame.

A pose with status OK is the product's promise, so it must be supported in
*both* views by image evidence a wrong pose does not have:

1. the posed model lies in each image (a bone leaving the field of view);
2. each view has a silhouette;
3. **support**: enough of the model's projected *outer* outline has an image
   edge close to it *with the right polarity*: an edge whose gradient points
   into the model (bone bright inside, dark outside, once the image is read
   bone-bright). A pose beside the bone, or on the wrong bone, finds edges
   of other structures near its outline, but they are as often of the other
   polarity, and rarely along most of the outline;
4. **region agreement**: along the outer outline the inside is brighter than
   the outside (bone-bright reading) at most points. This also re-checks the
   image polarity on every frame.

Tests 3 and 4 use the outer outline of the projection
(:func:`~femtrack_core.silhouette.outer_contour_edges`): every radiograph
shows it (where the femur overlaps another bone the total attenuation still
steps across it), whereas the folds inside the projection show on some
images (a bone's cortex) and not on others (solid metal, a silhouette), so
``min_support`` means the same for a bone and an implant;
5. the median point-to-ray distance of the final matches is small.

Both modes report a lost frame; the default mode then re-searches it
(:class:`~femtrack_core.tracker.FemurTracker`).

A pose can pass all five and still be wrong when the two views do not pin it
down: with views a few degrees apart, a move along the beams or a turn out of
the image planes barely changes either outline, so edges a fraction of a
pixel off (the model's shape, the edge detector's bias, the calibration)
shift the fit by millimetres and degrees, and a wrong pose keeps as much
support as a right one. :func:`check_determinacy` (default mode) asks the
local optimiser's information matrix how little the outline changes when
the pose is ``ok_max_error_mm`` / ``ok_max_error_deg`` off along its weakest
direction (the other degrees of freedom re-fitted); if that is below
``min_determinacy_mm`` (RMS over the contour pixels), the frame is lost,
"pose not determined by the views", though the tracker goes on from it (the
fit is not known to be wrong, only not known to be right).

At frame 0 an SSM's shape is fitted with the pose, and the two can absorb
each other's error (a femur turned about its long axis and condyles reshaped
to match): :func:`check_shape` refuses a fitted shape the model's own prior
calls implausible, and the tracker then trusts no later frame fitted with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from femtrack_core.imaging import bright_fraction, outline_contrast
from femtrack_core.kernels import nearest_neighbours
from femtrack_core.silhouette import outer_outline

#: Outline points compared by the region test below which it cannot judge a view (it then passes).
MIN_REGION_POINTS = 20
#: How :func:`check_determinacy`'s reason starts: the pose passed every other test.
NOT_DETERMINED = "pose not determined by the views"


@dataclass(frozen=True)
class ViewEvidence:
    """What one view's image says, for the image-based tests (3, 4).

    Attributes
    ----------
    image : (H, W) array
        The radiograph as received.
    field_of_view : (H, W) bool
        Where its pixels may be used.
    polarity : {"bright", "dark"}
        How ``image`` shows bone.
    directions : (K, 2) float or None
        Unit gradient of the bone-bright reading at each contour pixel (the
        direction of increasing bone-bright intensity), aligned with the
        observation's contour; ``None``: unknown (support then counts any edge).
    """

    image: np.ndarray
    field_of_view: np.ndarray
    polarity: str
    directions: np.ndarray | None = None


@dataclass(frozen=True)
class Determinacy:
    """How well two views determine a pose: :func:`pose_determinacy`.

    Attributes
    ----------
    rise_mm : float, mm
        RMS change of the weighted point-to-ray distances when the pose is
        moved by the tolerance along its weakest direction (the other
        degrees of freedom re-fitted); NaN: not measured (no local fit).
    kind : {"translation", "rotation", ""}
        Which of the two is weakest (``""``: not measured).
    axis : (3,) float
        The weakest move's direction (translation) or turn's axis
        (rotation), a unit world vector (NaN: not measured).
    """

    rise_mm: float
    kind: str
    axis: np.ndarray


#: A pose whose determinacy was not measured (no local fit: a frame lost before it, or paper mode's GA pose unjudged).
NOT_MEASURED = Determinacy(float("nan"), "", np.full(3, np.nan))


@dataclass(frozen=True)
class PoseCheck:
    """Outcome of :func:`check_pose`.

    Attributes
    ----------
    reason : str
        One sentence naming the first failed test and its numbers; ``""`` if the pose can be trusted.
    support : (2,) float
        Per view, the fraction of the outline with a polarity-consistent edge within ``support_px``
        (NaN where not measured).
    region_agreement : (2,) float
        Per view, the fraction of outline points whose inside/outside contrast has the polarity's
        sign (NaN where not measured or too few points).
    """

    reason: str
    support: tuple
    region_agreement: tuple

    @property
    def lost(self) -> bool:
        return bool(self.reason)


def check_pose(world_vertices, topology, views, observations, matches, median_distance: float, config,
               evidence=None, *, first_frame: bool = False) -> PoseCheck:
    """Test whether a frame's pose can be trusted (module docstring).

    Parameters
    ----------
    world_vertices : (V, 3) float, mm
        The model posed in the world.
    topology : MeshTopology
    views : (XRayView, XRayView)
    observations : sequence of ContourObservation
    matches : sequence of Correspondences or None
        The final matches per view (``None``: a view had no silhouette).
    median_distance : float, mm
        Median point-to-ray distance of the matches (``inf`` without matches).
    config : TrackerConfig
        ``min_inside_fraction``, ``min_support``, ``support_px``,
        ``edge_polarity_min_cosine``, ``min_region_agreement``, ``lost_residual_mm``.
    evidence : (ViewEvidence, ViewEvidence), optional
        The images; without them (contours given directly) tests 3 and 4
        only use what the contours show: support counts any edge and the
        region test is skipped.
    first_frame : bool
        Frame 0 (no history): support must reach ``config.frame0_retry_support``
        instead of ``config.min_support``.

    Returns
    -------
    PoseCheck
    """
    nan2 = (float("nan"), float("nan"))
    for view in views:
        visible = world_vertices[view.in_front(world_vertices)]
        inside = float(view.contains(view.project(visible)).mean()) if len(visible) else 0.0
        if inside < config.min_inside_fraction:
            return PoseCheck(f"the model leaves the image: {100 * (1 - inside):.0f} % of its projected vertices "
                             f"are outside the {view.image_size[0]} x {view.image_size[1]} view", nan2, nan2)
    if matches is None or not np.isfinite(median_distance):
        return PoseCheck("no silhouette in a view", nan2, nan2)
    evidence = (None, None) if evidence is None else tuple(evidence)
    outlines = [outer_outline(world_vertices, topology, view) for view in views]
    support = tuple(silhouette_support(pixels, normals, observation.contour,
                                       None if e is None else e.directions, config.support_px,
                                       config.edge_polarity_min_cosine or 0.0)
                    for (pixels, normals), observation, e in zip(outlines, observations, evidence))
    agreement = tuple(region_agreement(e.image, pixels, normals, e.field_of_view, e.polarity) if e is not None
                      else float("nan") for (pixels, normals), e in zip(outlines, evidence))
    # The region test first: when it fails, its message says more (e.g. the polarity is the other one).
    for name, value, e in zip("ab", agreement, evidence):
        if value < config.min_region_agreement:  # NaN (not measured) passes
            other = "dark" if e.polarity == "bright" else "bright"
            hint = (f"; the image looks bone-{other} here: check image_polarity (now {e.polarity})" if value < 0.3
                    else "; a wrong pose, or the wrong model")
            return PoseCheck(f"view {name}: only {100 * value:.0f} % of the model's outline has the inside "
                             f"{'brighter' if e.polarity == 'bright' else 'darker'} than the outside "
                             f"(min_region_agreement {config.min_region_agreement:g}){hint}", support, agreement)
    minimum, rule = ((config.frame0_retry_support, "frame0_retry_support") if first_frame
                     else (config.min_support, "min_support"))
    for name, value, e in zip("ab", support, evidence):
        if not value >= minimum:
            kind = "an image edge of the model's polarity" if e is not None and e.directions is not None \
                else "an image edge"
            return PoseCheck(f"view {name}: only {100 * value:.0f} % of the model's outline has {kind} within "
                             f"{config.support_px:g} px ({rule} {minimum:g})", support, agreement)
    if median_distance > config.lost_residual_mm:
        return PoseCheck(f"median silhouette-to-contour distance {median_distance:.2f} mm > lost_residual_mm "
                         f"{config.lost_residual_mm:g} mm after the global search", support, agreement)
    return PoseCheck("", support, agreement)


def pose_determinacy(information, max_error_mm: float, max_error_deg: float) -> Determinacy:
    """The least outline change of a pose ``max_error_mm`` or ``max_error_deg`` off: how well it is determined.

    With ``I`` the information per residual of the fit
    (:attr:`~femtrack_core.local_optimiser.Refinement.information`), a move
    ``d`` changes the weighted point-to-ray distances by ``sqrt(d' I d)``
    RMS (to first order). Among the moves whose translation along a unit
    vector ``a`` is ``max_error_mm`` (the rest free), the least change is
    ``max_error_mm / sqrt(a' C a)`` with ``C = I^-1``; over all ``a`` it is
    ``max_error_mm / sqrt(lambda_max(C_tt))``; likewise for the rotation.

    Parameters
    ----------
    information : (6, 6) float
        Translation (mm) then rotation (rad), per residual; all zeros: not measured.
    max_error_mm, max_error_deg : float, mm and deg

    Returns
    -------
    Determinacy
        The smaller of the translation's and the rotation's least change.
    """
    information = np.asarray(information, dtype=float)
    if information.shape != (6, 6):
        raise ValueError(f"information: expected a (6, 6) array, got shape {information.shape}")
    if not np.any(information):
        return NOT_MEASURED
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        return Determinacy(0.0, "translation", np.full(3, np.nan))
    weakest = NOT_MEASURED
    for kind, block, tolerance in (("translation", slice(0, 3), max_error_mm),
                                   ("rotation", slice(3, 6), np.radians(max_error_deg))):
        values, vectors = np.linalg.eigh(covariance[block, block])
        rise = tolerance / np.sqrt(values[-1]) if values[-1] > 0 else 0.0
        if not rise >= weakest.rise_mm:  # NaN (the first) is replaced
            weakest = Determinacy(float(rise), kind, vectors[:, -1])
    return weakest


def check_determinacy(determinacy: Determinacy, views, centre, config) -> str:
    """Why a pose is not determined by the views (``""``: it is, or it was not measured).

    Parameters
    ----------
    determinacy : Determinacy
        Of the pose (:func:`pose_determinacy`).
    views : (XRayView, XRayView)
    centre : (3,) float, mm
        The model's origin in the world (where the beams are measured).
    config : TrackerConfig
        ``min_determinacy_mm``, ``ok_max_error_mm``, ``ok_max_error_deg``.
    """
    if not determinacy.rise_mm < config.min_determinacy_mm:  # NaN (not measured) passes
        return ""
    beams = [(centre - view.source) / np.linalg.norm(centre - view.source) for view in views]
    apart = np.degrees(np.arccos(np.clip(abs(np.dot(*beams)), 0.0, 1.0)))
    if np.all(np.isfinite(determinacy.axis)):
        to_beams = [np.degrees(np.arccos(np.clip(abs(np.dot(determinacy.axis, beam)), 0.0, 1.0))) for beam in beams]
        line = (f"along a line at {to_beams[0]:.0f} / {to_beams[1]:.0f} deg to the beams of views a / b"
                if determinacy.kind == "translation" else
                f"about an axis at {to_beams[0]:.0f} / {to_beams[1]:.0f} deg to the beams of views a / b")
    else:
        line = "in some direction"
    move = (f"moving it {config.ok_max_error_mm:g} mm" if determinacy.kind == "translation"
            else f"turning it {config.ok_max_error_deg:g} deg")
    return (f"{NOT_DETERMINED} (their beams {apart:.0f} deg apart): {move} {line} changes the "
            f"model's outline by only {determinacy.rise_mm:.2f} mm RMS (min_determinacy_mm "
            f"{config.min_determinacy_mm:g}), so edge or calibration errors of that size could hide an error that "
            f"large")


def check_shape(weights, variances, config) -> str:
    """Why a fitted SSM shape is not trusted (``""``: it is): farther from the mean than nearly every shape.

    Under the model's Gaussian prior the squared Mahalanobis distance
    ``sum(w_m^2 / variance_m)`` of its shapes follows a chi-squared law of
    ``M`` degrees of freedom; a shape beyond all but ``min_shape_probability``
    of them is implausible. Fitted at frame 0 with the pose, it is what a pose
    and shape that absorbed each other's error look like (clicks far off
    turned the femur about its long axis and the shape followed), while the
    LLP26 subjects held out of the SSM measure 3.9-4.9 with 19-21 modes.

    Parameters
    ----------
    weights : (M,) float, mm
        The fitted shape's weights.
    variances : (M,) float, mm^2
        The model's mode variances.
    config : TrackerConfig
        ``min_shape_probability`` (0: no test).
    """
    weights = np.asarray(weights, dtype=float)
    variances = np.asarray(variances, dtype=float)
    if weights.shape != variances.shape:
        raise ValueError(f"weights: expected shape {variances.shape} (one per mode), got {weights.shape}")
    if config.min_shape_probability <= 0.0 or len(weights) == 0:
        return ""
    distance = float(np.sqrt(np.sum(weights ** 2 / variances)))
    limit = float(np.sqrt(chi2.isf(config.min_shape_probability, len(weights))))
    if distance <= limit:
        return ""
    return (f"the fitted shape is implausible for the shape model: Mahalanobis distance {distance:.2f} from the mean "
            f"shape, beyond all but {100 * config.min_shape_probability:g} % of its shapes ({limit:.2f}, "
            f"{len(weights)} modes; min_shape_probability); pose and shape may have absorbed each other's error "
            f"(clicks off?)")


def polarity_hint(world_vertices, topology, views, evidence) -> str:
    """``"; ... check image_polarity"`` if the image around the model's outline has the other polarity, else ``""``.

    For a frame lost before any pose test (e.g. no edge of the expected
    polarity near the prediction): says whether the polarity is the reason.
    """
    if evidence is None:
        return ""
    for name, view, e in zip("ab", views, evidence):
        pixels, normals = outer_outline(world_vertices, topology, view)
        if region_agreement(e.image, pixels, normals, e.field_of_view, e.polarity) < 0.3:
            other = "dark" if e.polarity == "bright" else "bright"
            return f"; view {name} looks bone-{other} around the model: check image_polarity (now {e.polarity})"
    return ""


def silhouette_support(outline_pixels, outline_normals, contour, directions, radius_px: float,
                       min_cosine: float = 0.0) -> float:
    """Fraction of outline points with a contour pixel within ``radius_px`` of the right polarity.

    Parameters
    ----------
    outline_pixels, outline_normals : (J, 2) float
        The model's projected outline and its unit outward normals.
    contour : (K, 2) float, px
        Image edge pixels.
    directions : (K, 2) float or None
        Their unit gradients (bone-bright reading); the nearest edge pixel of
        an outline point counts only if its gradient points into the model
        (``g . -n > min_cosine``). ``None``: any edge counts.
    radius_px : float, px
    min_cosine : float

    Returns
    -------
    fraction : float
        In [0, 1]; 0 without outline points or contour pixels.
    """
    if len(outline_pixels) == 0 or len(contour) == 0:
        return 0.0
    nearest = nearest_neighbours(contour, outline_pixels)
    near = np.linalg.norm(contour[nearest] - outline_pixels, axis=1) <= radius_px
    if directions is not None:
        near &= -np.einsum("ij,ij->i", directions[nearest], outline_normals) > min_cosine
    return float(np.mean(near))


def region_agreement(image, outline_pixels, outline_normals, field_of_view, polarity: str) -> float:
    """Fraction of outline points whose inside is brighter (``"bright"``) or darker (``"dark"``) than the outside.

    NaN if fewer than :data:`MIN_REGION_POINTS` points could be compared
    (:func:`~femtrack_core.imaging.outline_contrast`).
    """
    fraction, count = bright_fraction(outline_contrast(image, outline_pixels, outline_normals, mask=field_of_view))
    if count < MIN_REGION_POINTS:
        return float("nan")
    return fraction if polarity == "bright" else 1.0 - fraction
