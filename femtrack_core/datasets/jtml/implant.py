"""The femoral component ``STLs/femur0.stl``: its landmarks, and the file that names them for the tracker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from femtrack_core._checks import as_array

#: Landmarks of the implant (:func:`implant_landmark_vertices`), in the STL's axes: x medio-lateral,
#: y antero-posterior, z proximal.
IMPLANT_LANDMARK_NAMES = ("distal_condyle_x_neg", "distal_condyle_x_pos", "posterior_condyle_x_neg",
                          "posterior_condyle_x_pos", "anterior_flange_tip", "side_x_neg", "side_x_pos")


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


def write_model_landmarks(stl_path, output) -> Path:
    """The ``model_landmarks`` YAML of the STL (``name: [x, y, z]`` mm in its coordinates, :func:`implant_landmark_vertices`)."""
    mesh = trimesh.load(stl_path, force="mesh", process=True)
    ids = implant_landmark_vertices(np.asarray(mesh.vertices))
    lines = [f"# Landmarks of {Path(stl_path).name} (JTML, BSD-3), mm in the STL's own coordinates (x medio-lateral,",
             "# y antero-posterior, z proximal): the vertices femtrack_core.datasets.jtml.implant.implant_landmark_vertices",
             "# picks (distal condyles: lowest z either side of x = 0; posterior condyles: extreme y away from the",
             "# flange; anterior flange tip: highest z; sides: extreme x). For model_path:=.../femur0.stl",
             "# model_landmarks:=docs/jtml/femur0_landmarks.yaml."]
    lines += [f"{name}: [{x:.3f}, {y:.3f}, {z:.3f}]" for name, (x, y, z) in
              zip(IMPLANT_LANDMARK_NAMES, np.asarray(mesh.vertices)[ids])]
    output = Path(output)
    output.write_text("\n".join(lines) + "\n")
    return output
