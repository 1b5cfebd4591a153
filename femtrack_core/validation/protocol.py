"""The paper's validation protocol as data: DRR sequences with known femur poses.

Paper Sect. 2.4 (Fig. 5--6): a CT of each patient is imaged by three virtual
views, L0 (lateral), L10 (L0 rotated 10 deg) and F (frontal, 90 deg); over
``t = 0..10`` the sources and detectors rotate 8 deg per step about the femur,
i.e. 80 deg of simulated flexion; the set-ups L0--L10 and L0--F share L0.

Here the CT is a :func:`~femtrack_core.validation.phantom.build_knee_phantom` of a
subject held out of the SSM, and three variants are generated:

``"static"`` (as published)
    The phantom is built once and stays put (the femur where the data has
    it); at step ``t`` every view is rotated by ``8 t`` deg about the femur's
    medio-lateral axis (the true anatomical X axis, transepicondylar, see
    :mod:`femtrack_core.anatomy`) through the knee centre (the centre of the
    bounding box of the femur's distal 30 mm, the point
    :func:`~femtrack_core.validation.phantom.flexion_transform` rotates about). The
    rotation sign makes the femur, seen from the rig, flex (its shaft tilts
    posteriorly). The tracker is given the rotated views as its calibrations,
    so the true femur pose is the same at every step.
``"flexion"``
    A static rig; at step ``t`` the tibia+fibula flexes by ``8 t`` deg about
    the knee axis (:func:`~femtrack_core.validation.phantom.flexion_transform`; the
    patella stays with the femur) and the phantom is re-voxelised, so the
    overlap of the bones changes from frame to frame; on top, the whole knee
    moves a little out of plane: a seeded rigid motion ``K_t`` of all bones
    about the knee centre (rotations N(0, 1.5 deg) about each world axis,
    translations N(0, 1.5 mm), drawn independently per frame). Moving the
    knee by ``K_t`` in front of a view ``V`` gives the same image as
    imaging the unmoved knee with ``V`` moved by ``K_t^-1`` (the ray
    integrals are the same), which is how the images are rendered, without
    resampling the volume; the tracker gets the static rig ``V`` and the
    truth is ``K_t`` applied to the femur.
``"squat"`` (the benchmark's headline: a femur that really moves)
    A static rig and the whole leg moving as in a squat: from frame to frame
    the femur turns by 3--5 deg (``squat_step_deg``; about an axis within
    about 10 deg of the medio-lateral axis, so that it flexes) and its knee
    centre moves by 2--5 mm (``squat_step_mm``; down and forwards, with some
    medio-lateral drift), descending for the first half of the frames and
    rising again for the rest; the tibia+fibula flexes relative to the femur
    by twice the femur's accumulated tilt (the shank tilts the other way, the
    foot stays put), so the phantom is re-voxelised every frame. Rendered as
    the flexion variant (views moved by ``K_t^-1``); the tracker gets the
    static rig.

Ground truth and shapes: the *CT shape* of a patient is its femur cropped
with the benchmark SSM's kept vertex ids (a zero-mode :class:`ShapeModel`
sharing the SSM's faces and landmark ids, model frame = data frame shifted to
the crop's centroid). Its anatomical frame uses those landmarks and the long
axis from the epicondylar midpoint to the femoral-head centre of the
subject's *whole* femur (the SSM's own rule, :mod:`femtrack_core.datasets.build_ssm`),
stored as ``metadata["anatomy"]["long_axis"]`` so that
:func:`~femtrack_core.anatomy.model_anatomical_frame` works on it as on an
SSM instance (whose head the SSM places from its weights). True poses map the CT shape's model frame to the world.

Landmark clicks at ``t = 0`` are the true landmarks' projections plus
Gaussian pixel noise (sigma 2 px), seeded; L0's clicks are shared by both
set-ups. Images are 8-bit DRRs (bone bright) with optional Poisson noise and
detector blur (the paper's DRRs are noiseless: the default). The line
integrals are cached as ``.npz`` under ``out/protocol`` (keyed by every
setting that changes them and by the source of the renderer, the phantom and
this module), so reruns skip the rendering, and other displays of the same
projections (:mod:`femtrack_core.validation.conditions`) cost no rendering.
:meth:`ProtocolRecording.mirrored` turns a recording into the same scene with
a right leg (the mirror image), again without rendering.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive, positive_int
from femtrack_core.anatomy import analyse_whole_femur, model_anatomical_frame
from femtrack_core.validation.drr import render_drr, to_radiograph
from femtrack_core.geometry import XRayView
from femtrack_core.validation.phantom import build_knee_phantom, flexion_transform, knee_centre, load_subject_meshes
from femtrack_core.datasets.build_ssm import build_distal_femur_model
from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.validation.simulate import rig_view
from femtrack_core.ssm import ShapeModel
from femtrack_core.transform import SimilarityTransform

#: The paper's three views and their angle from L0 about the world z axis, deg.
VIEW_ANGLES_DEG = {"L0": 0.0, "L10": 10.0, "F": 90.0}

#: The paper's two set-ups (pairs of views).
SETUPS = {"L0-L10": ("L0", "L10"), "L0-F": ("L0", "F")}

VARIANTS = ("static", "flexion", "squat")

#: Subjects held out of the benchmark SSM: the three "patients".
DEFAULT_PATIENTS = ("S05", "S13", "S21")

#: The world reflection of the mirrored (right-leg) recordings: x negated.
_REFLECT = np.array([-1.0, 1.0, 1.0])

#: Where rendered sequences are cached by default: under the current directory.
DEFAULT_CACHE_DIR = Path("out") / "protocol"


@dataclass(frozen=True)
class ProtocolConfig:
    """Settings of a protocol sequence (all of them change the images).

    Attributes
    ----------
    n_frames : int
        Time steps ``t = 0 .. n_frames - 1`` (the paper: 11).
    step_deg : float, deg
        Rotation (static) or tibia flexion (flexion variant) per step.
    image_size : int, px
        Square detector side (the paper and the issue: 1024).
    field_mm : float, mm
        Detector side in mm (pixel spacing = ``field_mm / image_size``).
    voxel_mm : (3,) float, mm
        Phantom voxel pitch (about the paper's CT: 0.35 x 0.35 x 0.5).
    photons_per_pixel : float or None
        Poisson noise level of :func:`~femtrack_core.validation.drr.to_radiograph`
        (``None``: noiseless, as the paper's DRRs).
    blur_sigma_px : float, px
        Detector blur (0: none).
    click_noise_px : float, px
        SD of the Gaussian noise of the landmark clicks.
    knee_motion_deg, knee_motion_mm : float
        Flexion variant: SD of the per-frame rigid knee motion (deg per
        axis, mm per axis).
    squat_step_deg, squat_step_mm : (2,) float
        Squat variant: range of the femur's rotation (deg) and of its knee
        centre's displacement (mm) from one frame to the next (uniform).
    frame_interval_s : float, s
        Time between frames (the stamps).
    seed : int
        Seeds the clicks, the knee motion and the image noise.
    """

    n_frames: int = 11
    step_deg: float = 8.0
    image_size: int = 1024
    field_mm: float = 307.2
    voxel_mm: tuple = (0.35, 0.35, 0.5)
    photons_per_pixel: float | None = None
    blur_sigma_px: float = 0.0
    click_noise_px: float = 2.0
    knee_motion_deg: float = 1.5
    knee_motion_mm: float = 1.5
    squat_step_deg: tuple = (3.0, 5.0)
    squat_step_mm: tuple = (2.0, 5.0)
    frame_interval_s: float = 0.1
    seed: int = 0

    def __post_init__(self):
        positive_int("n_frames", self.n_frames)
        positive_int("image_size", self.image_size)
        positive("field_mm", self.field_mm)
        voxel = as_array("voxel_mm", self.voxel_mm, (3,))
        if np.any(voxel <= 0):
            raise ValueError(f"voxel_mm: expected values > 0, got {voxel.tolist()}")
        object.__setattr__(self, "voxel_mm", tuple(float(v) for v in voxel))
        if self.photons_per_pixel is not None:
            positive("photons_per_pixel", self.photons_per_pixel)
        if not self.blur_sigma_px >= 0:
            raise ValueError(f"blur_sigma_px: expected a number >= 0, got {self.blur_sigma_px!r}")
        positive("click_noise_px", self.click_noise_px)
        for name in ("step_deg", "knee_motion_deg", "knee_motion_mm"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a finite number >= 0, got {getattr(self, name)!r}")
        for name in ("squat_step_deg", "squat_step_mm"):
            low, high = as_array(name, getattr(self, name), (2,))
            if not 0 <= low <= high:
                raise ValueError(f"{name}: expected (low, high) with 0 <= low <= high, got {getattr(self, name)!r}")
            object.__setattr__(self, name, (float(low), float(high)))
        positive("frame_interval_s", self.frame_interval_s)

    def digest(self) -> str:
        """Short hash of all the settings (names caches of results that depend on them)."""
        return hashlib.sha256(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def cache_key(self, subject: str, variant: str) -> str:
        """File stem naming everything a patient variant's projections depend on (the renderer's code too)."""
        return f"{subject}_{variant}_{self.image_size}px_{self.digest()}_{renderer_digest()}"


def renderer_digest() -> str:
    """Short hash of the code that renders the protocol's projections (drr, phantom, this module).

    The image cache is keyed by it rather than by the repository's revision,
    so that a change elsewhere does not force hours of rendering again.
    """
    return _source_digest("validation/drr.py", "validation/phantom.py", "validation/protocol.py")


@dataclass(frozen=True)
class Patient:
    """A held-out subject: its CT shape, true surface and anatomical frame.

    Attributes
    ----------
    subject : str
    ct_model : ShapeModel
        Zero-mode model of the subject's cropped femur (the CT shape).
    ct_centroid : (3,) float, mm
        World (data-frame) position of the CT shape's model origin.
    whole_femur : trimesh.Trimesh, mm
        The subject's whole femur in the data frame (the true surface).
    meshes : dict of str to trimesh.Trimesh
        :func:`~femtrack_core.validation.phantom.load_subject_meshes` output.
    knee_centre : (3,) float, mm
        Centre of rotation of the protocol (module docstring).
    anatomical_frame : SimilarityTransform
        Anatomical frame -> CT model frame.
    """

    subject: str
    ct_model: ShapeModel
    ct_centroid: np.ndarray
    whole_femur: object
    meshes: dict
    knee_centre: np.ndarray
    anatomical_frame: SimilarityTransform

    @property
    def rest_pose(self) -> SimilarityTransform:
        """CT model frame -> world with the femur where the data has it."""
        return SimilarityTransform(Rotation.identity(), self.ct_centroid, 1.0)

    @property
    def side(self) -> str:
        """``"left"`` or ``"right"``: the knee (the data are left legs; :meth:`mirrored` makes a right one)."""
        return self.ct_model.side

    def mirrored(self) -> "Patient":
        """The same subject as the other leg: everything reflected across the world's ``x = 0`` plane.

        The CT shape is :meth:`ShapeModel.mirrored` (model ``x`` negated);
        with ``M`` the world reflection, a true pose ``T`` of this patient is
        ``M T M`` of the mirrored one (:func:`mirror_pose`).
        """
        # trimesh re-orients the faces of a reflected mesh itself (outward normals stay outward).
        whole = self.whole_femur.copy().apply_transform(np.diag([-1.0, 1.0, 1.0, 1.0]))
        meshes = {name: mesh.copy().apply_transform(np.diag([-1.0, 1.0, 1.0, 1.0]))
                  for name, mesh in self.meshes.items()}
        ct_model = self.ct_model.mirrored()
        return Patient(self.subject, ct_model, self.ct_centroid * _REFLECT, whole, meshes,
                       self.knee_centre * _REFLECT, model_anatomical_frame(ct_model))


@dataclass(frozen=True)
class Frame:
    """One time step of a two-view set-up (the node's input plus the truth).

    Attributes
    ----------
    index : int
    stamp : float, s
    views : (XRayView, XRayView)
        Calibrations the tracker is given.
    images : ((H, W) uint8, (H, W) uint8)
    true_pose : SimilarityTransform
        CT model frame -> world.
    line_integrals : ((H, W) float32, (H, W) float32)
        The projections the images display (:func:`~femtrack_core.validation.drr.render_drr`).
    """

    index: int
    stamp: float
    views: tuple
    images: tuple
    true_pose: SimilarityTransform
    line_integrals: tuple


@dataclass(frozen=True)
class Sequence:
    """A set-up's sequence: frames plus the landmark clicks of frame 0.

    Attributes
    ----------
    patient : Patient
    variant : {"static", "flexion", "squat"}
    setup : {"L0-L10", "L0-F"}
    frames : tuple of Frame
    clicks : ((7, 2) float, (7, 2) float), px
        Landmark clicks ``(u, v)`` in each view of frame 0, in
        ``ct_model.landmark_names`` order.
    """

    patient: Patient
    variant: str
    setup: str
    frames: tuple
    clicks: tuple


@dataclass(frozen=True)
class ProtocolRecording:
    """All three views of a patient's variant: what is rendered and cached.

    Attributes
    ----------
    patient : Patient
    variant : str
    views : dict of str to tuple of XRayView
        Per view name, the calibration given to the tracker at each step.
    images : dict of str to (T, H, W) uint8
    true_poses : tuple of SimilarityTransform
        Per step, CT model frame -> world.
    clicks : dict of str to (7, 2) float
        Per view name, the clicks at ``t = 0``.
    stamps : (T,) float, s
    line_integrals : dict of str to (T, H, W) float32
        The projections ``images`` display.
    """

    patient: Patient
    variant: str
    views: dict
    images: dict
    true_poses: tuple
    clicks: dict
    stamps: np.ndarray
    line_integrals: dict

    def mirrored(self) -> "ProtocolRecording":
        """The same recording with the patient's other leg: the mirror image of the scene, rig included.

        With ``M`` the reflection ``x -> -x``, the mirrored leg seen by the
        mirrored view ``M V`` gives this recording's image; ``M V`` is
        left-handed, and re-indexing its columns from the other side makes it
        a proper (right-handed) calibration whose image is this image with
        its columns reversed. The clicks' ``u`` flip the same way and the true
        poses become ``M T M`` (:func:`mirror_pose`): no rendering.
        """
        flip = {name: tuple(_mirrored_view(view) for view in views) for name, views in self.views.items()}
        clicks = {}
        for name, pixels in self.clicks.items():
            width = self.views[name][0].image_size[0]
            clicks[name] = np.column_stack([width - 1 - pixels[:, 0], pixels[:, 1]])
        return ProtocolRecording(self.patient.mirrored(), self.variant, flip,
                                 {name: stack[:, :, ::-1] for name, stack in self.images.items()},
                                 tuple(mirror_pose(pose) for pose in self.true_poses), clicks, self.stamps,
                                 {name: stack[:, :, ::-1] for name, stack in self.line_integrals.items()})

    def sequence(self, setup: str) -> Sequence:
        """The two-view :class:`Sequence` of ``setup`` (``"L0-L10"`` or ``"L0-F"``)."""
        if setup not in SETUPS:
            raise ValueError(f"setup: expected one of {tuple(SETUPS)}, got {setup!r}")
        names = SETUPS[setup]
        frames = tuple(Frame(index, float(self.stamps[index]), tuple(self.views[n][index] for n in names),
                             tuple(self.images[n][index] for n in names), self.true_poses[index],
                             tuple(self.line_integrals[n][index] for n in names))
                       for index in range(len(self.true_poses)))
        return Sequence(self.patient, self.variant, setup, frames, tuple(self.clicks[n] for n in names))


def ssm_build_digest() -> str:
    """Short hash of the code that builds an SSM (``build_ssm``, ``anatomy``, ``ssm``)."""
    return _source_digest("datasets/build_ssm.py", "anatomy.py", "ssm.py")


def _source_digest(*modules: str) -> str:
    """12 hex digits of the SHA-256 of ``femtrack_core`` source files (paths relative to the package)."""
    digest = hashlib.sha256()
    package = Path(__file__).parent.parent
    for module in modules:
        digest.update((package / module).read_bytes())
    return digest.hexdigest()[:12]


def benchmark_ssm(patients, work_dir) -> ShapeModel:
    """The SSM built without ``patients`` (built once, then cached in ``work_dir``).

    The cached file is named by :func:`ssm_build_digest`, so that a model
    built by older code is not used again.

    Raises
    ------
    ValueError
        If it is not cached and the LLP26 data are absent.
    """
    path = Path(work_dir) / f"ssm_excluding_{'_'.join(sorted(patients))}_{ssm_build_digest()}.npz"
    if not path.is_file():
        if lower_limb_dir() is None:
            raise ValueError("patients: the llp26 data (../shared/data/llp26-lower-limb) is needed to build the SSM")
        path.parent.mkdir(parents=True, exist_ok=True)
        build_distal_femur_model(lower_limb_dir(), exclude=sorted(patients)).save(path)
    return ShapeModel.load(path)


def load_patient(subject: str, ssm: ShapeModel, data_dir=None) -> Patient:
    """The CT shape and truth of ``subject`` (see the module docstring).

    Parameters
    ----------
    subject : str
        A subject held out of ``ssm`` (``"S01"`` .. ``"S23"``).
    ssm : ShapeModel
        The benchmark SSM (its crop ids, faces and landmark ids are reused).
    data_dir : path, optional
        llp26 folder (default: :func:`~femtrack_core.datasets.shared_data.lower_limb_dir`).

    Returns
    -------
    Patient
    """
    if subject in tuple(ssm.subjects):
        raise ValueError(f"subject: expected a subject held out of the SSM, got {subject!r} (in its training set)")
    try:
        kept_ids = np.asarray(ssm.metadata["crop"]["kept_vertex_ids"], dtype=np.int64)
    except (KeyError, TypeError):
        raise ValueError("ssm: expected metadata['crop']['kept_vertex_ids'] (built by femtrack_core.datasets.build_ssm)") \
            from None
    meshes = load_subject_meshes(subject, data_dir)
    whole = np.asarray(meshes["femur"].vertices, dtype=float)
    cropped = whole[kept_ids]
    centroid = cropped.mean(axis=0)
    head_centre = analyse_whole_femur(whole).head_centre
    landmarks = cropped[ssm.landmark_vertices]
    names = list(ssm.landmark_names)
    epicondyle_midpoint = 0.5 * (landmarks[names.index("lateral_epicondyle")]
                                 + landmarks[names.index("medial_epicondyle")])
    long_axis = head_centre - epicondyle_midpoint
    long_axis /= np.linalg.norm(long_axis)
    metadata = {"description": f"CT shape of {subject}: its femur cropped with the benchmark SSM's kept ids",
                "crop": ssm.metadata["crop"],
                # The llp26 femurs are left femurs; the side lets the tracker mirror the shape for a right knee.
                "anatomy": {"side": "left", "long_axis": long_axis.tolist(),
                            "femoral_head_centre_mm": (head_centre - centroid).tolist()}}
    ct_model = ShapeModel(cropped - centroid, np.zeros((0, len(cropped), 3)), np.zeros(0), ssm.faces,
                          ssm.landmark_names, ssm.landmark_vertices, (subject,), metadata)
    return Patient(subject, ct_model, centroid, meshes["femur"], meshes, knee_centre(whole),
                   model_anatomical_frame(ct_model))


def record(patient: Patient, variant: str, config: ProtocolConfig = ProtocolConfig(), *,
           cache_dir=DEFAULT_CACHE_DIR, progress=None) -> ProtocolRecording:
    """Render (or load from the cache) one variant of the protocol for a patient.

    Parameters
    ----------
    patient : Patient
    variant : {"static", "flexion", "squat"}
    config : ProtocolConfig
    cache_dir : path or None
        Folder of the image cache (``None``: no cache).
    progress : callable, optional
        Called with a short message before each rendered step.

    Returns
    -------
    ProtocolRecording
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    if not isinstance(config, ProtocolConfig):
        raise ValueError(f"config: expected ProtocolConfig, got {type(config).__name__}")
    rng = np.random.default_rng([config.seed, int(patient.subject.lstrip("S") or 0), VARIANTS.index(variant)])
    spacing = config.field_mm / config.image_size
    # The rig looks through the centroid of the distal femur (the CT shape's origin).
    rig = {name: rig_view(angle, centre=patient.ct_centroid, image_size=(config.image_size,) * 2,
                          pixel_spacing_mm=spacing)
           for name, angle in VIEW_ANGLES_DEG.items()}
    steps = np.arange(config.n_frames)
    if variant == "static":
        # The anatomical X axis (transepicondylar) points lateral -> medial;
        # turned to world +x (lateral, the axis of flexion_transform) so that
        # the rig turning by +theta about it means the femur turning by
        # -theta relative to the rig: its shaft tilts posteriorly (flexion).
        ml_axis = patient.anatomical_frame.rotation.apply([1.0, 0.0, 0.0])
        ml_axis = ml_axis * np.sign(ml_axis[0])
        motions = [SimilarityTransform(Rotation.from_rotvec(np.radians(config.step_deg * t) * ml_axis),
                                       np.zeros(3)) for t in steps]
        # The views turn, the femur does not.
        calibrations = {name: tuple(_moved_view(view, motion, patient.knee_centre) for motion in motions)
                        for name, view in rig.items()}
        true_poses = tuple(patient.rest_pose for _ in steps)
        render_views = calibrations
    else:
        if variant == "flexion":
            knee_motions = [_knee_motion(rng, config) for _ in steps]
            tibia_flexion = config.step_deg * steps
        else:
            knee_motions, tibia_flexion = _squat_motion(rng, config)
        calibrations = {name: tuple(view for _ in steps) for name, view in rig.items()}
        true_poses = tuple(_about(motion, patient.knee_centre) * patient.rest_pose for motion in knee_motions)
        render_views = {name: tuple(_moved_view(view, motion.inverse(), patient.knee_centre)
                                    for motion in knee_motions) for name, view in rig.items()}
    landmarks = true_poses[0].apply(patient.ct_model.landmarks())
    clicks = {name: calibrations[name][0].project(landmarks)
              + rng.normal(0.0, config.click_noise_px, (len(landmarks), 2)) for name in VIEW_ANGLES_DEG}
    tibia = None if variant == "static" else tibia_flexion
    line_integrals = _cached_line_integrals(patient, variant, config, render_views, tibia, cache_dir, progress)
    # The noise stream is separate from the clicks' so that cached and fresh runs agree.
    noise_rng = np.random.default_rng([config.seed, int(patient.subject.lstrip("S") or 0), 99])
    images = {name: np.stack([to_radiograph(projection, photons_per_pixel=config.photons_per_pixel,
                                            blur_sigma_px=config.blur_sigma_px, bits=8, rng=noise_rng)
                              for projection in stack]) for name, stack in line_integrals.items()}
    return ProtocolRecording(patient, variant, calibrations, images, true_poses, clicks,
                             steps * config.frame_interval_s, line_integrals)


def mirror_pose(pose: SimilarityTransform) -> SimilarityTransform:
    """``M T M`` with ``M`` the reflection ``x -> -x``: a pose of a left model as the pose of its mirror image.

    Maps the mirrored model's frame (model ``x`` negated,
    :meth:`~femtrack_core.ssm.ShapeModel.mirrored`) to the mirrored world.
    """
    reflection = np.diag(_REFLECT)
    rotation = Rotation.from_matrix(reflection @ pose.rotation.as_matrix() @ reflection)
    return SimilarityTransform(rotation, pose.translation * _REFLECT, pose.scale)


def _mirrored_view(view: XRayView) -> XRayView:
    """``M view`` re-indexed right-handed: its pixel ``(u, v)`` sees what ``view``'s ``(W - 1 - u, v)`` sees, mirrored."""
    width = view.image_size[0]
    axis_u = view.detector_u * _REFLECT
    origin = view.detector_origin * _REFLECT + (width - 1) * view.pixel_spacing[0] * axis_u
    return XRayView(view.source * _REFLECT, origin, -axis_u, view.detector_v * _REFLECT, view.pixel_spacing,
                    view.image_size)


def _cached_line_integrals(patient, variant, config, render_views, tibia_flexion, cache_dir, progress) -> dict:
    """Each view's (T, H, W) float32 projections, rendered or from the cache.

    ``tibia_flexion`` (T,) deg: the tibia's flexion at each step (the
    phantom is re-voxelised for each); ``None``: one phantom for all steps.
    """
    path = None if cache_dir is None else Path(cache_dir) / f"{config.cache_key(patient.subject, variant)}.npz"
    if path is not None and path.is_file():
        with np.load(path) as archive:
            return {name: archive[name] for name in VIEW_ANGLES_DEG}
    projections = {name: [] for name in VIEW_ANGLES_DEG}
    phantom = None
    for step in range(config.n_frames):
        if progress is not None:
            progress(f"{patient.subject} {variant}: rendering step {step}")
        if tibia_flexion is not None or phantom is None:
            tibia = None if tibia_flexion is None else flexion_transform(patient.meshes["femur"], tibia_flexion[step])
            phantom = build_knee_phantom(patient.subject, config.voxel_mm, tibia_transform=tibia,
                                         meshes=patient.meshes)
        for name in VIEW_ANGLES_DEG:
            projections[name].append(render_drr(phantom.volume, render_views[name][step]).astype(np.float32))
    projections = {name: np.stack(stack) for name, stack in projections.items()}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **projections)
    return projections


def _knee_motion(rng, config) -> SimilarityTransform:
    """A small rigid motion (about the origin; :func:`_about` moves it to the knee centre)."""
    angles = rng.normal(0.0, config.knee_motion_deg, 3)
    return SimilarityTransform(Rotation.from_euler("xyz", angles, degrees=True),
                               rng.normal(0.0, config.knee_motion_mm, 3))


def _squat_motion(rng, config):
    """The squat variant's femur motions (about the origin, for :func:`_about`) and tibia flexions (deg).

    Step ``t`` composes a rotation of ``|w|`` in ``squat_step_deg`` (its
    axis within about 10 deg of world ``x``, the medio-lateral axis) after
    the previous rotation, and moves the knee centre by ``squat_step_mm``
    (down, forwards and a little sideways); the first half descends (the
    femur tilts: its shaft's proximal end goes posteriorly), the rest rises.
    The tibia flexes by twice the accumulated tilt, never below 0.
    """
    rotation, translation, tilt = Rotation.identity(), np.zeros(3), 0.0
    motions, flexions = [], []
    for step in range(config.n_frames):
        if step > 0:
            sign = 1.0 if step <= config.n_frames // 2 else -1.0
            angle = rng.uniform(*config.squat_step_deg)
            axis = np.array([-1.0, *rng.normal(0.0, 0.15, 2)])
            rotation = Rotation.from_rotvec(np.radians(angle) * sign * axis / np.linalg.norm(axis)) * rotation
            tilt += sign * angle * abs(axis[0]) / np.linalg.norm(axis)
            direction = np.array([rng.normal(0.0, 0.3), -0.5, -1.0])
            translation = translation + sign * rng.uniform(*config.squat_step_mm) * direction / np.linalg.norm(direction)
        motions.append(SimilarityTransform(rotation, translation))
        flexions.append(max(2.0 * tilt, 0.0))
    return motions, np.array(flexions)


def _about(motion: SimilarityTransform, centre) -> SimilarityTransform:
    """``motion``'s rotation about ``centre`` instead of the origin, then its translation."""
    shift = SimilarityTransform(Rotation.identity(), np.asarray(centre, dtype=float))
    return SimilarityTransform(Rotation.identity(), motion.translation) * shift \
        * SimilarityTransform(motion.rotation, np.zeros(3)) * shift.inverse()


def _moved_view(view: XRayView, motion: SimilarityTransform, centre) -> XRayView:
    """``view`` moved rigidly by ``motion`` taken about ``centre`` (:func:`_about`)."""
    rigid = _about(motion, centre)
    moved = view.transformed(rigid.rotation.as_matrix(), (0.0, 0.0, 0.0))
    return XRayView(moved.source + rigid.translation, moved.detector_origin + rigid.translation,
                    moved.detector_u, moved.detector_v, moved.pixel_spacing, moved.image_size)
