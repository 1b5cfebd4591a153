"""The femoral component ``STLs/femur0.stl`` as a zero-mode tracker model, with its landmarks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive_int
from femtrack_core.transform import SimilarityTransform


#: Landmarks of the implant (:func:`implant_landmark_vertices`), in the STL's axes: x medio-lateral,
#: y antero-posterior, z proximal.
IMPLANT_LANDMARK_NAMES = ("distal_condyle_x_neg", "distal_condyle_x_pos", "posterior_condyle_x_neg",
                          "posterior_condyle_x_pos", "anterior_flange_tip", "side_x_neg", "side_x_pos")


@dataclass(frozen=True)
class Implant:
    """The femoral component as a tracker model.

    Attributes
    ----------
    model : ShapeModel
        Zero-mode model of the decimated STL; model frame = the STL's axes
        with the origin at :attr:`centroid`; landmarks
        :data:`IMPLANT_LANDMARK_NAMES`.
    centroid : (3,) float, mm
        STL-frame position of the model origin (the vertex centroid).
    """

    model: object
    centroid: np.ndarray

    @property
    def stl_vertices(self) -> np.ndarray:
        """Decimated vertices in the STL frame, (V, 3) mm."""
        return self.model.mean + self.centroid

    def stl_pose(self, pose: SimilarityTransform) -> SimilarityTransform:
        """A tracker pose (model frame to world) as the STL frame's pose (what JTML reports)."""
        return pose * SimilarityTransform(Rotation.identity(), -self.centroid, 1.0)

    def model_pose(self, stl_pose: SimilarityTransform) -> SimilarityTransform:
        """The inverse of :meth:`stl_pose`."""
        return stl_pose * SimilarityTransform(Rotation.identity(), self.centroid, 1.0)


def implant_landmark_vertices(vertices) -> np.ndarray:
    """Vertex ids of :data:`IMPLANT_LANDMARK_NAMES` on a femoral component in its STL axes.

    Distal condyles: lowest z on either side of x = 0; posterior condyles:
    extreme y (the side opposite the anterior flange) on either side; the
    anterior flange's tip: highest z; the sides: extreme x.

    Parameters
    ----------
    vertices : (V, 3) float, mm

    Returns
    -------
    ids : (7,) int
    """
    vertices = as_array("vertices", vertices, (None, 3))
    x, y, z = vertices.T
    flange = int(np.argmax(z))
    # The posterior direction is away from the flange along y.
    posterior = -np.sign(y[flange] - np.median(y))
    sides = (x < 0, x >= 0)
    ids = [np.flatnonzero(side)[np.argmin(z[side])] for side in sides]
    ids += [np.flatnonzero(side)[np.argmax(posterior * y[side])] for side in sides]
    ids += [flange, int(np.argmin(x)), int(np.argmax(x))]
    return np.array(ids, dtype=np.int64)


def load_implant(vertices, faces, n_faces: int) -> Implant:
    """The decimated implant model (:class:`Implant`).

    Parameters
    ----------
    vertices : (V, 3) float, mm
        The STL's vertices.
    faces : (F, 3) int
    n_faces : int
        Triangles of the decimated mesh (trimesh's quadric decimation, by
        ``fast-simplification``: 0.07 s for the 73k-triangle STL, so no cache).
    """
    from femtrack_core.ssm import ShapeModel

    vertices = as_array("vertices", vertices, (None, 3))
    faces = np.asarray(faces)
    n_faces = positive_int("n_faces", n_faces)
    reduced = trimesh.Trimesh(vertices, faces, process=False).simplify_quadric_decimation(face_count=n_faces)
    reduced_vertices, reduced_faces = np.asarray(reduced.vertices), np.asarray(reduced.faces)
    centroid = reduced_vertices.mean(axis=0)
    model = ShapeModel(reduced_vertices - centroid, np.zeros((0, len(reduced_vertices), 3)), np.zeros(0),
                       reduced_faces, IMPLANT_LANDMARK_NAMES, implant_landmark_vertices(reduced_vertices),
                       ("femur0",), {"source": "jtml-biplane-tka STLs/femur0.stl (BSD-3)",
                                     "decimation": f"trimesh quadric decimation to {n_faces} faces"})
    return Implant(model, centroid)
