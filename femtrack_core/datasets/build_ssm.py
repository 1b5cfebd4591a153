"""Reproducible build of the distal-femur SSM from the LLP26 femurs.

Usage::

    python -m femtrack_core.datasets.build_ssm [--data DIR] [--exclude S01 S02 ...] [--output PATH]

Steps: (1) load every ``Sxx_femur.ply`` (vertex order kept: vertex i
corresponds across subjects); (2) rigid GPA of the whole femurs, and on their
mean the femoral head, shaft axis and medial/anterior directions
(:func:`~femtrack_core.anatomy.analyse_whole_femur`); (3) the distal crop
decided once on that mean (:func:`crop_distal`) and applied
to every subject; (4) GPA + PCA of the cropped shapes
(:meth:`~femtrack_core.ssm.ShapeModel.build`); (5) the whole-femur axes carried
into the model frame, the seven landmarks and the long axis
(:func:`~femtrack_core.anatomy.locate_landmarks`); (6) the femoral head
of an instance, regressed on the training shapes' weights
(:func:`femoral_head_modes`); (7) save. The build is
deterministic: the same data and options give a byte-identical file.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import trimesh

from femtrack_core._checks import as_array, as_faces, positive
from femtrack_core.anatomy import LANDMARK_NAMES, analyse_whole_femur, anatomical_frame, locate_landmarks
from femtrack_core.datasets.shared_data import lower_limb_dir
from femtrack_core.ssm import DEFAULT_MODEL_PATH, ShapeModel, procrustes_align
from femtrack_core.transform import register_similarity

_SUBJECT_FILE = re.compile(r"^(S\d+)_femur\.ply$")

#: Length (mm) of the distal femur kept by :func:`crop_distal`, measured along
#: the shaft axis from the most distal point. The condyles and the trochlea
#: span the distal ~60 mm of an adult femur and the epicondyles lie 20--35 mm
#: above the distal condyles; 100 mm adds ~40 mm of metaphysis and distal shaft,
#: which is what a knee fluoroscopy field of view shows above the joint and
#: what the paper's MRI knee volumes contain, and it gives the silhouette a
#: shaft direction to lock the flexion angle on.
DISTAL_LENGTH_MM = 100.0


def crop_distal(vertices, faces, *, axis, length_mm: float = DISTAL_LENGTH_MM):
    """Distal-femur crop rule that keeps correspondence.

    Decided once, on the mean of the whole femurs; the returned vertex ids are
    then taken from every subject, so the cropped shapes stay in correspondence.
    Rule: keep the vertices whose coordinate along ``axis`` lies within
    ``length_mm`` of the most distal vertex; keep the faces whose three vertices
    are all kept; keep the largest connected component of those faces; reindex.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        Whole-femur mean shape.
    faces : (F, 3) int
    axis : (3,) float
        Long (shaft) axis, pointing proximally; normalised here.
    length_mm : float
        Length kept above the most distal point (default :data:`DISTAL_LENGTH_MM`).

    Returns
    -------
    kept_vertex_ids : (V',) int
        Indices into ``vertices``, ascending.
    new_faces : (F', 3) int
        Triangles indexing the kept vertices (``vertices[kept_vertex_ids]``).
    """
    vertices = as_array("vertices", vertices, (None, 3))
    faces = as_faces("faces", faces, len(vertices))
    axis = as_array("axis", axis, (3,))
    if np.linalg.norm(axis) < 1e-12:
        raise ValueError(f"axis: expected a non-zero direction, got {axis.tolist()}")
    axis = axis / np.linalg.norm(axis)
    length_mm = positive("length_mm", length_mm)

    # Step 1: vertices within length_mm of the most distal point.
    height = vertices @ axis
    inside = height <= height.min() + length_mm
    # Step 2: faces entirely inside the slab.
    kept_faces = faces[np.all(inside[faces], axis=1)]
    if len(kept_faces) == 0:
        raise ValueError(f"length_mm: expected a length keeping at least one face, got {length_mm!r}")
    # Step 3: largest connected component (vertex graph of the kept faces).
    edges = np.concatenate([kept_faces[:, [0, 1]], kept_faces[:, [1, 2]], kept_faces[:, [2, 0]]])
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                                    shape=(len(vertices), len(vertices)))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    face_labels = labels[kept_faces[:, 0]]
    largest = np.bincount(face_labels).argmax()
    kept_faces = kept_faces[face_labels == largest]
    # Step 4: reindex.
    kept_vertex_ids = np.unique(kept_faces)
    new_index = np.full(len(vertices), -1, dtype=np.int64)
    new_index[kept_vertex_ids] = np.arange(len(kept_vertex_ids))
    return kept_vertex_ids, new_index[kept_faces]


def load_femurs(data_dir, *, exclude=()):
    """Whole femurs of the LLP26 subjects, in correspondence.

    Parameters
    ----------
    data_dir : path
        Folder holding ``Sxx_femur.ply``.
    exclude : sequence of str
        Subject ids to leave out (e.g. held-out test patients).

    Returns
    -------
    subjects : tuple of str
        Sorted ids.
    shapes : (O, V, 3) float, mm
    faces : (F, 3) int
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"data_dir: expected a folder of Sxx_femur.ply files, got {str(data_dir)!r}")
    available = sorted(match.group(1) for path in data_dir.iterdir() if (match := _SUBJECT_FILE.match(path.name)))
    unknown = sorted(set(exclude) - set(available))
    if unknown:
        raise ValueError(f"exclude: expected subject ids among {available}, got unknown {unknown}")
    subjects = tuple(subject for subject in available if subject not in set(exclude))
    if len(subjects) < 3:
        raise ValueError(f"exclude: expected at least 3 subjects left to build from, got {len(subjects)}")
    shapes, faces = [], None
    for subject in subjects:
        # process=False keeps the vertex order, which carries the correspondence.
        mesh = trimesh.load(data_dir / f"{subject}_femur.ply", process=False)
        if faces is None:
            faces = np.asarray(mesh.faces)
        elif not np.array_equal(mesh.faces, faces):
            raise ValueError(f"data_dir: expected identical topology for all subjects, {subject} differs")
        shapes.append(np.asarray(mesh.vertices, dtype=float))
    return subjects, np.stack(shapes), faces


def build_distal_femur_model(data_dir, *, exclude=(), length_mm: float = DISTAL_LENGTH_MM,
                             n_modes: int | None = None) -> ShapeModel:
    """Build the distal-femur SSM with landmarks and anatomical metadata (module steps 1--5)."""
    # (1) Load.
    subjects, whole_shapes, whole_faces = load_femurs(data_dir, exclude=exclude)

    # (2) Whole-femur GPA; head, shaft axis and sides on the whole mean.
    whole_aligned, _, whole_iterations = procrustes_align(whole_shapes)
    whole_mean = whole_aligned.mean(axis=0)
    whole_axes = analyse_whole_femur(whole_mean)

    # (3) Crop rule decided once on the whole mean, same vertex ids for all.
    kept_vertex_ids, faces = crop_distal(whole_mean, whole_faces, axis=whole_axes.shaft_axis, length_mm=length_mm)

    # (4) GPA + PCA of the cropped shapes.
    model = ShapeModel.build(whole_shapes[:, kept_vertex_ids], faces, n_modes=n_modes, subjects=subjects)

    # (5) Carry the whole-femur axes into the model frame (rigid fit of the
    # whole mean's distal part onto the cropped mean), then the landmarks.
    whole_to_model = register_similarity(whole_mean[kept_vertex_ids], model.mean, with_scale=False)
    head_centre = whole_to_model.apply(whole_axes.head_centre[None])[0]
    shaft_axis = whole_to_model.rotation.apply(whole_axes.shaft_axis)
    landmark_vertices, long_axis = locate_landmarks(
        model.mean, faces, head_centre=head_centre, long_axis=shaft_axis,
        medial=whole_to_model.rotation.apply(whole_axes.medial))
    frame = anatomical_frame(model.mean[landmark_vertices], long_axis)
    frame_axes = frame.rotation.as_matrix()

    # (6) The femoral head of an instance: each subject's head centre brought
    # into the model frame by its fit, regressed on its weights, so that an
    # instance's long axis is its own and not the mean's.
    head_modes = femoral_head_modes(model, whole_shapes, kept_vertex_ids)

    metadata = {
        "description": "Statistical shape model of the left distal femur (rigid GPA + PCA, paper Eq. 1-2).",
        "source": ("LLP26 lower-limb-and-pelvis principal component model, Auckland Bioengineering Institute; "
                   "PyPI package musculoskeletal-models 0.2.4; subjects rebuilt from their PCA scores"),
        "licence": "MPL-2.0 (see LICENSE-MPL-2.0 and NOTICE.md beside the model file)",
        "units": "mm",
        "model_frame": ("origin at the centroid of the mean shape; axes of the LLP26 data: "
                        "+x lateral, +y posterior, +z proximal (LPS)"),
        "build_command": "python -m femtrack_core.datasets.build_ssm" + (" --exclude " + " ".join(sorted(exclude)) if exclude else "")
                         + ("" if length_mm == DISTAL_LENGTH_MM else f" --length-mm {length_mm:g}"),
        "build": {"excluded_subjects": sorted(exclude), "n_modes": n_modes,
                  "whole_femur_gpa_iterations": whole_iterations},
        "crop": {
            "rule": ("on the rigid-GPA mean of the whole femurs: keep vertices within length_mm of the most "
                     "distal vertex along the shaft axis, faces with all three vertices kept, the largest "
                     "connected component; the same vertex ids for every subject"),
            "length_mm": length_mm,
            "whole_femur_vertex_count": int(len(whole_mean)),
            "kept_vertex_ids": kept_vertex_ids.tolist(),
        },
        "anatomy": {
            "side": "left",
            "convention": ("Grood & Suntay 1983 / ISB (Wu et al. 2002): origin mid-epicondylar, X lateral->medial "
                           "(subject's right), Y = Z x X anterior, Z epicondylar midpoint -> femoral-head centre"),
            "long_axis": long_axis.tolist(),
            "shaft_axis": shaft_axis.tolist(),
            "medial_axis": frame_axes[:, 0].tolist(),
            "anterior_axis": frame_axes[:, 1].tolist(),
            "femoral_head_centre_mm": head_centre.tolist(),
            "femoral_head_centre_modes_mm": head_modes.tolist(),
            "femoral_head_radius_mm": whole_axes.head_radius,
        },
    }
    return dataclasses.replace(model, landmark_names=LANDMARK_NAMES, landmark_vertices=landmark_vertices,
                               metadata={**model.metadata, **metadata})


def femoral_head_modes(model: ShapeModel, whole_shapes, kept_vertex_ids) -> np.ndarray:
    """The femoral-head centre's change per unit weight of each mode (module step 6).

    Each training femur's head centre (:func:`~femtrack_core.anatomy.analyse_whole_femur`)
    is brought into the model frame by the rigid pose of :meth:`ShapeModel.fit`
    of its distal crop, and the centres are regressed linearly on the fitted
    weights (least squares, with an intercept). The head of the instance of
    weights ``w`` is then ``femoral_head_centre_mm + w @ modes``. Measured
    leave-one-out on the 23 LLP26 femurs (each held out of the model, its
    crop fitted by :meth:`ShapeModel.fit`): the instance's anatomical frame
    is off the subject's own by median 0.24 / 0.40 deg about X / Y, at most
    1.35 / 1.37 deg; with the mean's long axis instead, median 0.84 / 0.57
    deg, at most 3.51 / 3.82 deg (S14). Z (about the long axis, set by the
    epicondyles) is unchanged. With random errors of 0.4 SD in every weight
    (an image fit's are not the projection's), median 0.47 / 0.52 deg. Not
    every subject gains: S05's frame moves from 0.24 / 0.41 to 1.35 / 1.21
    deg off: the regression places its head worse than the mean does.

    Parameters
    ----------
    model : ShapeModel
        Built from ``whole_shapes[:, kept_vertex_ids]``.
    whole_shapes : (O, W, 3) float, mm
        The whole training femurs.
    kept_vertex_ids : (V,) int

    Returns
    -------
    modes : (M, 3) float, mm per mm of weight
    """
    centres, weights = [], []
    for shape in whole_shapes:
        subject_weights, pose = model.fit(shape[kept_vertex_ids])
        centres.append(pose.inverse().apply(analyse_whole_femur(shape).head_centre[None])[0])
        weights.append(subject_weights)
    design = np.column_stack([np.ones(len(weights)), np.asarray(weights)])
    coefficients, *_ = np.linalg.lstsq(design, np.asarray(centres), rcond=None)
    return coefficients[1:]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_core.datasets.build_ssm", description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=lower_limb_dir(),
                        help="folder of the LLP26 Sxx_femur.ply files (default: ../shared/data/llp26-lower-limb)")
    parser.add_argument("--exclude", nargs="*", default=[], metavar="SUBJECT",
                        help="subject ids to hold out, e.g. S01 S02")
    parser.add_argument("--output", type=Path, default=DEFAULT_MODEL_PATH, help="model file (.npz) to write")
    parser.add_argument("--length-mm", type=float, default=DISTAL_LENGTH_MM,
                        help="distal length kept along the shaft axis (mm)")
    arguments = parser.parse_args(argv)
    if arguments.data is None:
        parser.error("--data: the LLP26 folder was not found; pass its path")

    model = build_distal_femur_model(arguments.data, exclude=arguments.exclude, length_mm=arguments.length_mm)
    path = model.save(arguments.output)
    explained = np.cumsum(model.explained_variance_ratio)
    print(f"subjects: {len(model.subjects)} (excluded: {' '.join(arguments.exclude) or 'none'})")
    print(f"vertices: {model.n_vertices}, faces: {len(model.faces)}, modes: {model.n_modes}")
    print("variance explained by modes 1-3: "
          + ", ".join(f"{100 * value:.1f}%" for value in explained[:3]) + " (cumulative)")
    print("sigma of modes 1-3: " + ", ".join(f"{value:.1f} mm" for value in model.standard_deviations[:3]))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
