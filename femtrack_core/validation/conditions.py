"""Imaging and input conditions of the benchmark, as data: one :class:`Condition` per report row.

A condition turns a protocol :class:`~femtrack_core.validation.protocol.Sequence`
(rendered once, cached as line integrals) into what a real rig would give
the tracker under it, with the truth unchanged or moved along:

* the display of the projections (:func:`~femtrack_core.validation.drr.to_radiograph`):
  bone dark (the usual fluoroscopy display), 16 bit with the content in
  1000--3040 and one hot pixel at 65535, Poisson noise and detector blur, an
  image intensifier's disc (black outside);
* the other leg (:meth:`~femtrack_core.validation.protocol.ProtocolRecording.mirrored`,
  applied to the recording before the sequence is taken: see :func:`needs_mirror`);
* calibration error: the images are those of the rendered geometry, the
  tracker is given a calibration whose source is 2 mm and whose detector is
  0.3 deg (about an axis through its centre) from it, per view, seeded;
* the clicks: Gaussian noise of another SD, one medial/lateral pair swapped
  (in both views, as a consistent mislabelling), one landmark mis-clicked by
  10 px in one view, only 4 of the 7 landmarks clicked, or clicked on a femur
  offset from the truth (a start 10 mm or 15 deg away);
* a view whose bone leaves the field (the detector panned by 60 % of its
  width from the middle frame on), or frames with nothing in either view
  (blank: the track is lost and must be found again);
* all of the display, leg, calibration and click changes at once (a rig gives them together);
* node parameters (``image_polarity``, ``side``): the negative set's wrong settings;
* the tracked shape (:mod:`~femtrack_core.validation.shapes`): a CT shape
  segmented from the phantom's voxels instead of its mesh, or a femur deformed
  out of the SSM's span (a recording of its own).

*Negative* conditions are those where a correct pose cannot be expected on
every frame (wrong settings, wrong clicks, the bone out of a view): what is
asked of them is no wrong pose with status OK. The others are *good*
sequences, on which the tracker must also keep its accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core.geometry import XRayView
from femtrack_core.transform import SimilarityTransform
from femtrack_core.validation.drr import to_radiograph
from femtrack_core.validation.protocol import Frame, Sequence

#: A 16-bit display's content range and its hot pixel (the real-fluoroscopy issue's example).
CONTENT_16_BIT = (1000, 3040)
HOT_PIXEL_VALUE = 65535

#: Radius of the image intensifier's disc, as a fraction of the image's smaller side.
DISC_RADIUS = 0.48

#: Fraction of the width a view is panned by when its bone leaves the field.
PAN_FRACTION = 0.6

#: The landmark a mis-click condition moves (in view a).
MISCLICKED_LANDMARK = "medial_epicondyle"


@dataclass(frozen=True)
class Condition:
    """One row of the conditions table.

    Attributes
    ----------
    name : str
        Short identifier (file names, the report).
    description : str
        What is changed, for the report.
    negative : bool
        A correct pose is not expected on every frame (module docstring).
    bones_bright : bool
        Display polarity of the images.
    bits : {8, 16}
        Image depth; 16 bit puts the content in :data:`CONTENT_16_BIT` and
        adds a hot pixel.
    photons_per_pixel : float or None
        Poisson noise (unattenuated photons per pixel).
    blur_sigma_px : float, px
        Detector blur.
    disc : bool
        Black outside an image intensifier's disc.
    right_knee : bool
        The other leg (mirrored recording).
    source_error_mm, detector_error_deg : float
        Calibration error of the views the tracker is given.
    click_noise_px : float or None
        Re-draw the clicks with this noise SD (``None``: the protocol's clicks).
    swap_clicks : tuple of str
        Two landmark names whose clicks are exchanged in both views.
    clicked_landmarks : tuple of str
        Only these landmarks are clicked (in both views; ``()``: all of them).
    misclick_px : float, px
        :data:`MISCLICKED_LANDMARK`'s click in view a moved this far in a
        random direction (0: not).
    start_offset_mm, start_offset_deg : float
        Clicks made on a femur moved by this much from the truth.
    pan_view_b : bool
        View b's bone leaves the field from the middle frame on.
    blank_frames : tuple of int
        Frames whose two images are blank (the display of an empty field):
        forced losses.
    parameters : dict
        Node parameters set for the run (name -> value).
    ct_shape : {"mesh", "voxels"}
        The CT shape tracked: the phantom's own mesh, or its surface segmented
        from its voxels (:func:`~femtrack_core.validation.shapes.ct_shape_from_voxels`).
    deformation_rms_mm : float, mm
        The femur deformed out of the SSM's span by this much before it is
        rendered (:func:`~femtrack_core.validation.shapes.deformed_patient`; 0: not).
    shapes : tuple of str
        The shapes (``"CT"``, ``"SSM"``) the condition is measured with.
    """

    name: str
    description: str
    negative: bool = False
    bones_bright: bool = True
    bits: int = 8
    photons_per_pixel: float | None = None
    blur_sigma_px: float = 0.0
    disc: bool = False
    right_knee: bool = False
    source_error_mm: float = 0.0
    detector_error_deg: float = 0.0
    click_noise_px: float | None = None
    swap_clicks: tuple = ()
    clicked_landmarks: tuple = ()
    misclick_px: float = 0.0
    start_offset_mm: float = 0.0
    start_offset_deg: float = 0.0
    pan_view_b: bool = False
    blank_frames: tuple = ()
    parameters: dict = field(default_factory=dict)
    ct_shape: str = "mesh"
    deformation_rms_mm: float = 0.0
    shapes: tuple = ("CT", "SSM")

    def __post_init__(self):
        if self.bits not in (8, 16):
            raise ValueError(f"bits: expected 8 or 16, got {self.bits!r}")
        if self.ct_shape not in ("mesh", "voxels"):
            raise ValueError(f"ct_shape: expected 'mesh' or 'voxels', got {self.ct_shape!r}")
        if not (np.isfinite(self.deformation_rms_mm) and self.deformation_rms_mm >= 0):
            raise ValueError(f"deformation_rms_mm: expected a finite number >= 0, got {self.deformation_rms_mm!r}")
        if not self.shapes or not set(self.shapes) <= {"CT", "SSM"}:
            raise ValueError(f"shapes: expected a non-empty subset of ('CT', 'SSM'), got {self.shapes!r}")
        if self.swap_clicks and len(self.swap_clicks) != 2:
            raise ValueError(f"swap_clicks: expected two landmark names, got {self.swap_clicks!r}")
        if not (np.isfinite(self.misclick_px) and self.misclick_px >= 0):
            raise ValueError(f"misclick_px: expected a finite number >= 0, got {self.misclick_px!r}")
        if self.clicked_landmarks and len(self.clicked_landmarks) < 4:
            raise ValueError(f"clicked_landmarks: expected 4 or more landmark names (or none: all), got "
                             f"{self.clicked_landmarks!r}")
        if not all(isinstance(index, int) and index > 0 for index in self.blank_frames):
            raise ValueError(f"blank_frames: expected frame indices > 0 (frame 0 is the clicks'), got "
                             f"{self.blank_frames!r}")

    @property
    def only_clicks(self) -> bool:
        """Whether the condition changes the clicks and nothing else (it says nothing of a run that sends none)."""
        plain = Condition(self.name, self.description, negative=self.negative, shapes=self.shapes)
        return self != plain and replace(self, **{name: getattr(plain, name) for name in _CLICK_FIELDS}) == plain


#: The fields of a Condition that change the clicks.
_CLICK_FIELDS = ("click_noise_px", "swap_clicks", "clicked_landmarks", "misclick_px", "start_offset_mm",
                 "start_offset_deg")


#: The benchmark's conditions; the first is the nominal one (the headline).
CONDITIONS = (
    Condition("nominal", "bone bright, 8 bit, noiseless, exact calibration, clicks with 2 px noise"),
    Condition("bone_dark", "bone dark (the usual fluoroscopy display)", bones_bright=False),
    Condition("16bit_hot_pixel", "16 bit, content in 1000-3040, one hot pixel at 65535", bits=16),
    Condition("noise_blur", "Poisson noise (1e4 photons per unattenuated pixel) and 1 px detector blur",
              photons_per_pixel=1e4, blur_sigma_px=1.0),
    Condition("fov_disc", "bone dark inside an image intensifier's disc (radius 0.48 of the side), black outside",
              bones_bright=False, disc=True),
    Condition("right_knee", "the right leg (the mirror image of the scene); side auto", right_knee=True),
    Condition("calibration_error", "the tracker's calibration off by 2 mm (source) and 0.3 deg (detector) per view",
              source_error_mm=2.0, detector_error_deg=0.3),
    Condition("clicks_5px", "clicks with 5 px noise", click_noise_px=5.0),
    Condition("misclick_10px", f"the {MISCLICKED_LANDMARK.replace('_', ' ')} clicked 10 px off in view a (a "
              "mis-click the ray gap cannot see: it must not cost the track)", misclick_px=10.0),
    Condition("four_landmarks", "only 4 of the 7 landmarks clicked: the epicondyles, the medial distal condyle and "
              "the trochlear groove", clicked_landmarks=("lateral_epicondyle", "medial_epicondyle",
                                                          "medial_condyle_distal", "trochlear_groove")),
    Condition("rig_combined", "all of a rig at once: bone dark, 16 bit with a hot pixel, Poisson noise and 1 px blur, "
              "an image intensifier's disc, the right knee, the calibration off by 2 mm / 0.3 deg, clicks with 5 px "
              "noise", bones_bright=False, bits=16, photons_per_pixel=1e4, blur_sigma_px=1.0, disc=True,
              right_knee=True, source_error_mm=2.0, detector_error_deg=0.3, click_noise_px=5.0),
    Condition("ct_from_voxels", "the CT shape segmented from the phantom's voxels (0.7 mm CT blur, 200 HU "
              "threshold, cropped), given as an STL + landmarks YAML", ct_shape="voxels", shapes=("CT",)),
    Condition("outside_ssm_span_0.75mm", "the femur deformed along its normals by smooth random bumps (RMS 0.75 mm, "
              "up to about 2 mm) before rendering: a femur outside the SSM's span", deformation_rms_mm=0.75,
              shapes=("SSM",)),
    Condition("outside_ssm_span_1.5mm", "the femur deformed along its normals by smooth random bumps (RMS 1.5 mm, "
              "up to about 4.5 mm) before rendering: further outside the SSM's span", deformation_rms_mm=1.5,
              shapes=("SSM",)),
    Condition("wrong_polarity", "bone-dark images, -p image_polarity:=bright", negative=True, bones_bright=False,
              parameters={"image_polarity": "bright"}),
    Condition("other_knee_model", "a right knee, -p side:=left (the other knee's model)", negative=True,
              right_knee=True, parameters={"side": "left"}),
    Condition("swapped_clicks", "medial and lateral epicondyle clicks swapped in both views", negative=True,
              swap_clicks=("lateral_epicondyle", "medial_epicondyle")),
    Condition("bone_out_of_view_b", "view b panned by 60 % of its width from the middle frame on (bone out of "
              "the field)", negative=True, pan_view_b=True),
    Condition("start_offset_10mm", "clicks on a femur 10 mm from the truth", negative=True, start_offset_mm=10.0),
    Condition("start_offset_15deg", "clicks on a femur turned 15 deg from the truth", negative=True,
              start_offset_deg=15.0),
    Condition("forced_losses", "frames 6, 7, 12 and 13 blank in both views (forced losses: the femur must be found "
              "again)", negative=True, blank_frames=(6, 7, 12, 13)),
)

BY_NAME = {condition.name: condition for condition in CONDITIONS}


def needs_mirror(condition: Condition) -> bool:
    """Whether the sequence must come from the mirrored recording (the right leg)."""
    return condition.right_knee


def apply_condition(sequence: Sequence, condition: Condition, landmark_names, *, click_noise_px: float = 2.0,
                    seed: int = 0) -> Sequence:
    """``sequence`` as the tracker receives it under ``condition`` (the truth unchanged).

    Parameters
    ----------
    sequence : Sequence
        A protocol sequence (of the mirrored recording if :func:`needs_mirror`).
    condition : Condition
    landmark_names : sequence of str
        The clicks' order (``ct_model.landmark_names``).
    click_noise_px : float, px
        The protocol's click noise (re-drawn clicks of an offset start use it).
    seed : int
        Seeds the calibration error and re-drawn clicks.

    Returns
    -------
    Sequence
    """
    if not isinstance(condition, Condition):
        raise ValueError(f"condition: expected Condition, got {type(condition).__name__}")
    if condition.right_knee != (sequence.patient.side == "right"):
        raise ValueError(f"sequence: expected a {'right' if condition.right_knee else 'left'} knee for condition "
                         f"{condition.name!r}, got a {sequence.patient.side} one (mirror the recording first)")
    rng = np.random.default_rng([seed, int(sequence.patient.subject.lstrip("S") or 0),
                                 sum(ord(c) for c in condition.name)])
    names = list(landmark_names)
    # Step 1: the tracker's calibrations (a systematic error per view, the same on every frame).
    errors = [_calibration_error(rng, condition) for _ in range(2)]
    # Step 2: the clicks of frame 0.
    first = sequence.frames[0]
    clicks = [np.array(pixels, dtype=float) for pixels in sequence.clicks]
    clicked_pose = first.true_pose
    if condition.start_offset_mm or condition.start_offset_deg:
        clicked_pose = _offset(rng, first.true_pose, condition.start_offset_mm, condition.start_offset_deg,
                               sequence.patient.ct_model.mean.mean(axis=0))
    noise = condition.click_noise_px
    if noise is not None or clicked_pose is not first.true_pose:
        points = clicked_pose.apply(sequence.patient.ct_model.landmarks())
        sd = click_noise_px if noise is None else noise
        clicks = [view.project(points) + rng.normal(0.0, sd, (len(points), 2)) for view in first.views]
    if condition.swap_clicks:
        a, b = (names.index(name) for name in condition.swap_clicks)
        for pixels in clicks:
            pixels[[a, b]] = pixels[[b, a]]
    if condition.misclick_px:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        clicks[0][names.index(MISCLICKED_LANDMARK)] += condition.misclick_px * np.array([np.cos(angle), np.sin(angle)])
    if condition.clicked_landmarks:
        unknown = sorted(set(condition.clicked_landmarks) - set(names))
        if unknown:
            raise ValueError(f"condition: clicked_landmarks {unknown} are not among landmark_names {names}")
        left_out = [index for index, name in enumerate(names) if name not in condition.clicked_landmarks]
        for pixels in clicks:
            pixels[left_out] = np.nan
    # Step 3: the frames.
    frames = []
    for frame in sequence.frames:
        projections = frame.line_integrals
        if frame.index in condition.blank_frames:
            # Nothing between the sources and the detectors: the display's background, flat.
            projections = tuple(np.zeros_like(projection) for projection in projections)
        images = tuple(display(projection, condition, rng) for projection in projections)
        if condition.pan_view_b and frame.index >= len(sequence.frames) // 2:
            images = (images[0], _panned(images[1]))
        views = tuple(_perturbed(view, error) for view, error in zip(frame.views, errors))
        frames.append(Frame(frame.index, frame.stamp, views, images, frame.true_pose, frame.line_integrals))
    return Sequence(sequence.patient, sequence.variant, sequence.setup, tuple(frames), tuple(clicks))


def display(line_integrals, condition: Condition, rng: np.random.Generator) -> np.ndarray:
    """The image of one projection under ``condition`` (polarity, depth, noise, blur, disc)."""
    image = to_radiograph(line_integrals, photons_per_pixel=condition.photons_per_pixel,
                          blur_sigma_px=condition.blur_sigma_px, bits=condition.bits,
                          bones_bright=condition.bones_bright, rng=rng)
    if condition.bits == 16:
        low, high = CONTENT_16_BIT
        image = (low + np.round(image.astype(np.float64) * (high - low) / 65535.0)).astype(np.uint16)
        image[image.shape[0] // 3, image.shape[1] // 5] = HOT_PIXEL_VALUE
    if condition.disc:
        rows, cols = np.ogrid[:image.shape[0], :image.shape[1]]
        radius = DISC_RADIUS * min(image.shape)
        outside = (cols - (image.shape[1] - 1) / 2) ** 2 + (rows - (image.shape[0] - 1) / 2) ** 2 > radius ** 2
        image[outside] = 0
    return image


def _panned(image: np.ndarray) -> np.ndarray:
    """The image of the detector moved sideways by :data:`PAN_FRACTION` of its width (air comes in)."""
    shift = int(round(PAN_FRACTION * image.shape[1]))
    air = image[:, 0].min() if image[0, 0] <= np.median(image) else image[:, 0].max()
    panned = np.full_like(image, air)
    panned[:, :image.shape[1] - shift] = image[:, shift:]
    return panned


def _calibration_error(rng, condition: Condition):
    """(source offset (3,) mm, detector rotation) drawn in random directions, of the condition's sizes."""
    direction = rng.normal(size=3)
    axis = rng.normal(size=3)
    return (condition.source_error_mm * direction / np.linalg.norm(direction),
            Rotation.from_rotvec(np.radians(condition.detector_error_deg) * axis / np.linalg.norm(axis)))


def _perturbed(view: XRayView, error) -> XRayView:
    """``view`` with its source moved and its detector turned about the detector's centre."""
    offset, rotation = error
    if not np.any(offset) and rotation.magnitude() == 0:
        return view
    centre = view.detector_origin + ((view.image_size[0] - 1) / 2 * view.pixel_spacing[0] * view.detector_u
                                     + (view.image_size[1] - 1) / 2 * view.pixel_spacing[1] * view.detector_v)
    origin = centre + rotation.apply(view.detector_origin - centre)
    return XRayView(view.source + offset, origin, rotation.apply(view.detector_u), rotation.apply(view.detector_v),
                    view.pixel_spacing, view.image_size)


def _offset(rng, pose: SimilarityTransform, offset_mm: float, offset_deg: float, centre) -> SimilarityTransform:
    """``pose`` moved by ``offset_mm`` (random direction) and turned by ``offset_deg`` about the model point ``centre``."""
    direction, axis = rng.normal(size=3), rng.normal(size=3)
    turn = Rotation.from_rotvec(np.radians(offset_deg) * axis / np.linalg.norm(axis))
    pivot = pose.apply(np.asarray(centre, dtype=float)[None])[0]
    rotation = turn * pose.rotation
    translation = turn.apply(pose.translation - pivot) + pivot + offset_mm * direction / np.linalg.norm(direction)
    return SimilarityTransform(rotation, translation, pose.scale)
