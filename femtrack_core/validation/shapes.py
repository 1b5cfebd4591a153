"""Shapes of the benchmark that are not the phantom's own mesh (issue 13, item 3).

Two ways in which a real study's femur differs from what the DRR benchmark
otherwise gives the tracker:

* :func:`ct_shape_from_voxels`: the *CT shape* a lab would have, a surface
  segmented from the CT rather than the mesh that made the phantom. The
  phantom's femur in its soft tissue is voxelised as the phantom is (same
  pitch, same rules), blurred by a CT's point-spread function and segmented
  at a usual bone threshold (:data:`SEGMENTATION_THRESHOLD_HU`) by marching
  cubes (scikit-image): the threshold is below the middle of the soft
  tissue-to-cortex step, so the surface lies a few tenths of a millimetre
  outside the true one, as a thresholded CT's does. It is cropped to the distal
  femur and written as an STL with a landmarks YAML: the files a user gives
  ``femtrack`` (``-p model_path:=... -p model_landmarks:=...``), which then
  reduces the mesh as it does any CAD or segmentation surface.
* :func:`deformed_patient`: a femur outside the SSM's span. Every llp26
  subject is a reconstruction from one PCA model, so a held-out subject lies
  almost inside what the benchmark SSM learnt; real femurs do not. The
  patient's whole femur is moved along its normals by a smooth random field
  (a sum of Gaussian bumps; RMS displacement ``rms_mm`` over the distal
  femur), and the phantom, the truth and the CT shape are all of the
  deformed femur.

Neither touches the renderer (:mod:`~femtrack_core.validation.drr`,
:mod:`~femtrack_core.validation.phantom`, :mod:`~femtrack_core.validation.protocol`),
so the image cache of the other conditions stays valid.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import scipy.ndimage
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive
from femtrack_core.anatomy import model_anatomical_frame
from femtrack_core.ssm import ShapeModel
from femtrack_core.transform import SimilarityTransform
from femtrack_core.validation.drr import MU_WATER_PER_MM
from femtrack_core.validation.phantom import build_knee_phantom
from femtrack_core.validation.protocol import Patient

#: Full width at half maximum of the CT's point-spread function the segmentation is blurred by, mm
#: (a clinical CT reconstructed with a standard kernel: about 0.6-0.8 mm in-plane).
CT_PSF_FWHM_MM = 0.7

#: CT number the segmentation thresholds at, HU (bone thresholds of knee CT segmentations: 150-250 HU).
SEGMENTATION_THRESHOLD_HU = 200.0

#: Width of the Gaussian bumps of :func:`deformed_patient` (SD), mm: smooth over a condyle, not a ripple.
BUMP_WIDTH_MM = 10.0

#: Bumps of :func:`deformed_patient`, centred on random vertices of the distal femur.
BUMP_COUNT = 80


def ct_shape_from_voxels(patient: Patient, voxel_mm, folder) -> tuple[Path, Path]:
    """The patient's distal femur segmented from its voxels: an STL and its landmarks YAML.

    Parameters
    ----------
    patient : Patient
        A left knee's patient (:func:`~femtrack_core.validation.protocol.load_patient`).
    voxel_mm : (3,) float, mm
        The phantom's voxel pitch ``(dx, dy, dz)``.
    folder : path
        Where the two files are written (created if needed).

    Returns
    -------
    mesh_path, landmarks_path : Path
        ``<subject>_ct_from_voxels.stl`` (mm, world = data frame at the rest
        pose, as the phantom) and ``<subject>_ct_from_voxels_landmarks.yaml``
        (``name: [x, y, z]`` mm, the true landmarks: where the CT's landmarks
        would be picked; :meth:`~femtrack_core.ssm.ShapeModel.from_mesh` takes
        the nearest vertex).
    """
    if not isinstance(patient, Patient):
        raise ValueError(f"patient: expected Patient, got {type(patient).__name__}")
    voxel = as_array("voxel_mm", voxel_mm, (3,))
    if np.any(voxel <= 0):
        raise ValueError(f"voxel_mm: expected values > 0, got {voxel.tolist()}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # Step 1: the femur in its soft tissue (no other bone), voxelised by the phantom's own rules.
    phantom = build_knee_phantom(patient.subject, tuple(voxel), parts=("femur", "soft_tissue"), meshes=patient.meshes)
    values = np.asarray(phantom.volume.values, dtype=np.float32)
    # Step 2: a CT's blur (per axis in voxels; the volume is indexed [k, j, i] = [z, y, x]).
    sigma_mm = CT_PSF_FWHM_MM / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    blurred = scipy.ndimage.gaussian_filter(values, sigma=sigma_mm / voxel[::-1])
    # Step 3: the iso-surface at the bone threshold, in a zero-padded volume
    # so that the surface closes where the volume's crop cuts the shaft.
    from skimage.measure import marching_cubes

    level = MU_WATER_PER_MM * (1.0 + SEGMENTATION_THRESHOLD_HU / 1000.0)
    padded = np.pad(blurred, 1)
    vertices_kji, faces, _, _ = marching_cubes(padded, level=level, spacing=tuple(voxel[::-1]))
    origin = phantom.volume.affine[:3, 3]
    vertices = vertices_kji[:, ::-1] - voxel + origin  # undo the padding's one-voxel shift
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.fix_normals()  # outward normals: the tracker's silhouette needs a consistent winding
    # Step 4: cropped as the CT shape is (its highest point along the long axis).
    long_axis = np.asarray(patient.ct_model.metadata["anatomy"]["long_axis"], dtype=float)
    ct_world = patient.ct_model.mean + patient.ct_centroid
    top = ct_world[np.argmax(ct_world @ long_axis)]
    # Whole triangles below the crop plane (as the CT shape keeps whole triangles of its vertex crop).
    below = np.all((mesh.vertices[mesh.faces] - top) @ long_axis <= 0.0, axis=1)
    mesh = mesh.submesh([np.flatnonzero(below)], append=True)
    mesh_path = folder / f"{patient.subject}_ct_from_voxels.stl"
    mesh.export(mesh_path)
    landmarks = patient.ct_model.landmarks() + patient.ct_centroid
    landmarks_path = folder / f"{patient.subject}_ct_from_voxels_landmarks.yaml"
    lines = [f"# Landmarks of {mesh_path.name} (mm, the mesh's frame): the true landmarks of {patient.subject}'s "
             "femur, where they would be picked on its CT."]
    lines += [f"{name}: [{x:.4f}, {y:.4f}, {z:.4f}]"
              for name, (x, y, z) in zip(patient.ct_model.landmark_names, landmarks)]
    landmarks_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return mesh_path, landmarks_path


def mesh_model_anatomical_frame(model: ShapeModel, patient: Patient) -> SimilarityTransform:
    """The true anatomical frame of ``patient`` in the frame of a mesh model loaded from :func:`ct_shape_from_voxels`.

    :meth:`~femtrack_core.ssm.ShapeModel.from_mesh` centres the mesh on its
    vertex centroid (``metadata["source_offset_mm"]``, in the file's
    coordinates, which are the world's at the rest pose); the CT shape's frame
    is the world's shifted by ``patient.ct_centroid``. The errors of a track
    of the mesh model are then measured in the same anatomical frame as those
    of the CT shape, not in one re-derived from the mesh's landmark vertices.
    """
    offset = as_array("model.metadata['source_offset_mm']", model.metadata.get("source_offset_mm"), (3,))
    shift = SimilarityTransform(Rotation.identity(), patient.ct_centroid - offset)
    return shift * patient.anatomical_frame


def deformed_patient(patient: Patient, rms_mm: float, *, seed: int = 0) -> Patient:
    """``patient`` with a femur moved along its normals by a smooth random field (outside the SSM's span).

    Parameters
    ----------
    patient : Patient
        A left knee's patient.
    rms_mm : float, mm
        RMS displacement over the distal femur (the CT shape's vertices).
    seed : int

    Returns
    -------
    Patient
        The same subject, rig centre and knee centre, with the deformed femur
        as its whole femur, phantom mesh and CT shape, and the anatomical
        frame of the deformed CT shape.
    """
    if not isinstance(patient, Patient):
        raise ValueError(f"patient: expected Patient, got {type(patient).__name__}")
    rms = positive("rms_mm", rms_mm)
    rng = np.random.default_rng([seed, int(patient.subject.lstrip("S") or 0), 13])
    femur = patient.whole_femur
    vertices = np.asarray(femur.vertices, dtype=float)
    distal = patient.ct_model.mean + patient.ct_centroid
    # Step 1: a scalar field of Gaussian bumps of random sign, centred on the distal femur.
    centres = distal[rng.choice(len(distal), BUMP_COUNT, replace=False)]
    weights = rng.normal(size=BUMP_COUNT)

    def field(points):
        squared = ((points[:, None, :] - centres[None]) ** 2).sum(axis=2)
        return np.exp(-squared / (2.0 * BUMP_WIDTH_MM ** 2)) @ weights

    # Step 2: scaled to the RMS over the distal femur, applied along the normals.
    scale = rms / np.sqrt(np.mean(field(distal) ** 2))
    moved = vertices + (scale * field(vertices))[:, None] * np.asarray(femur.vertex_normals, dtype=float)
    deformed = trimesh.Trimesh(moved, femur.faces, process=False)
    # Step 3: the CT shape (same vertex ids as the crop) and its anatomical frame.
    kept = np.asarray(patient.ct_model.metadata["crop"]["kept_vertex_ids"], dtype=np.int64)
    metadata = dict(patient.ct_model.metadata,
                    description=f"{patient.ct_model.metadata.get('description', '')}; deformed along its normals "
                                f"by a smooth random field of RMS {rms:g} mm (seed {seed})")
    ct_model = dataclasses.replace(patient.ct_model, mean=moved[kept] - patient.ct_centroid, metadata=metadata)
    meshes = dict(patient.meshes, femur=deformed)
    return dataclasses.replace(patient, ct_model=ct_model, whole_femur=deformed, meshes=meshes,
                               anatomical_frame=model_anatomical_frame(ct_model))


def displacement_summary(patient: Patient, deformed: Patient) -> dict:
    """RMS and largest displacement of the distal femur (mm) between ``patient`` and ``deformed``."""
    distances = np.linalg.norm(deformed.ct_model.mean - patient.ct_model.mean, axis=1)
    return {"rms_mm": float(np.sqrt(np.mean(distances ** 2))), "max_mm": float(distances.max())}
