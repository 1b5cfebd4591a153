"""Anatomical landmarks and the anatomical frame of a left distal femur.

Landmarks
---------
The seven initialisation landmarks of the paper (section 2.2: points an
operator can click on both fluoroscopic views) are defined on the mean model
by geometric rules, in the axes of the femur (see :func:`find_landmarks`).
"Distal region" is the part within :data:`DISTAL_REGION_MM` of the most distal
vertex; the medial and lateral halves are split at the midpoint of the two
epicondyles along the medio-lateral axis.

``lateral_epicondyle``, ``medial_epicondyle``
    Most lateral / most medial vertex of the distal region (the prominences
    of the clinical transepicondylar axis).
``lateral_condyle_distal``, ``medial_condyle_distal``
    Most distal vertex (lowest along the long axis) of the lateral / medial half.
``lateral_condyle_posterior``, ``medial_condyle_posterior``
    Most posterior vertex of the distal region in the lateral / medial half.
``trochlear_groove``
    Deepest point of the trochlea: in the transverse slab within
    :data:`TROCHLEA_SLAB_MM` of the epicondylar midpoint's height, among the
    anterior-facing vertices (outward normal within 60 deg of anterior) no
    farther than :data:`TROCHLEA_HALF_WIDTH_MM` from the medio-lateral midpoint,
    the most posterior one (the floor of the sulcus between the facets).

Anatomical frame
----------------
After Grood & Suntay (1983, J Biomech Eng 105:136), with the axis definitions
of the ISB recommendation for the femur (Wu et al. 2002, J Biomech 35:543):

* origin: midpoint of the two epicondyles;
* ``Z``: the long (mechanical) axis, from the origin to the femoral-head
  centre, pointing proximally;
* ``X``: the transepicondylar axis made orthogonal to ``Z``, pointing to the
  subject's right, which for this LEFT femur is lateral -> medial;
* ``Y = Z x X``: anterior.

The frame is right-handed (right, anterior, superior). A cropped distal femur
has no head, so the head centre is computed on the whole femurs at build time
and stored in the model metadata (``metadata["anatomy"]``): the mean's, its
change with each mode's weight (so that an instance has its own long axis,
see :func:`model_anatomical_frame`) and the mean's long-axis direction.

Orientation of the LLP26 data (found by :func:`analyse_whole_femur`):
``+x`` lateral, ``+y`` posterior, ``+z`` proximal, i.e. LPS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive_int
from femtrack_core.transform import SimilarityTransform

#: The initialisation landmarks, in the order of :attr:`ShapeModel.landmark_names`.
LANDMARK_NAMES = (
    "lateral_epicondyle",
    "medial_epicondyle",
    "lateral_condyle_distal",
    "medial_condyle_distal",
    "lateral_condyle_posterior",
    "medial_condyle_posterior",
    "trochlear_groove",
)

#: The epicondyles and posterior condyles lie within this height (mm) above the most distal point.
DISTAL_REGION_MM = 50.0
#: Half-height (mm) of the transverse slab searched for the trochlear groove.
TROCHLEA_SLAB_MM = 5.0
#: Half-width (mm) about the medio-lateral midpoint searched for the trochlear groove.
TROCHLEA_HALF_WIDTH_MM = 15.0
#: Anterior-facing: outward normal within 60 deg of the anterior axis.
_ANTERIOR_FACING_COSINE = 0.5

#: A distal femur's shaft axis is measured between these heights (mm) above its most distal point.
SHAFT_HEIGHTS_MM = (50.0, 100.0)
# ... over at least this length (mm) of shaft.
_MIN_SHAFT_MM = 30.0
#: A measured shaft axis crosses the transepicondylar axis at this angle (deg) or more.
MIN_SHAFT_TO_EPICONDYLES_DEG = 60.0
# The ends compared for width (which one is distal) are this thick (mm).
_END_SLAB_MM = 15.0
# Vertices within this distance (mm) of a bone end are tested for a sphere (the femoral head).
_END_CAP_MM = 30.0
# Shaft axis: centroids of transverse slabs over this fraction range of the bone's length.
_SHAFT_RANGE = (0.25, 0.75)
_SHAFT_SLAB_MM = 10.0
# Head vertices: within this distance (mm) of the fitted sphere.
_HEAD_SHELL_MM = 2.0


@dataclass(frozen=True)
class WholeFemurAxes:
    """Axes and femoral head of a whole femur, in the frame of its vertices.

    Attributes
    ----------
    head_centre : (3,) float, mm
        Centre of the sphere fitted to the femoral head.
    head_radius : float, mm
    shaft_axis : (3,) float, unit
        Line fit through the centroids of the mid-shaft cross-sections, pointing proximally.
    medial : (3,) float, unit
        Perpendicular to ``shaft_axis``, towards the femoral head's offset from the shaft.
    anterior : (3,) float, unit
        ``shaft_axis x medial`` (a left femur); the condyles lie posterior.
    """

    head_centre: np.ndarray
    head_radius: float
    shaft_axis: np.ndarray
    medial: np.ndarray
    anterior: np.ndarray


def analyse_whole_femur(vertices) -> WholeFemurAxes:
    """Find the long axis, the femoral head and the medial/anterior directions.

    Rules: (1) the bone's first principal axis gives its two ends; the end whose
    tip region is best fitted by a sphere (smallest RMS residual relative to
    the radius) is the femoral head, hence proximal. (2) The shaft axis is the
    line through the centroids of 10 mm transverse slabs over the middle half
    of the bone. (3) The head lies medial to the shaft (the femoral offset), so
    ``medial`` is the head centre's offset from the shaft axis, made orthogonal
    to it. (4) For a left femur ``anterior = shaft_axis x medial``; this is
    checked against the posterior position of the condyles.

    Parameters
    ----------
    vertices : (V, 3) float, mm
        A whole left femur.

    Returns
    -------
    WholeFemurAxes

    Raises
    ------
    ValueError
        If no end looks like a femoral head or the condyles are not posterior
        (not a whole left femur).
    """
    vertices, centroid, axis = _principal_axis(vertices, "a whole femur")

    # (1) The spherical end is the head; orient the axis towards it.
    fits = []
    for tip in (vertices[np.argmax(vertices @ axis)], vertices[np.argmin(vertices @ axis)]):
        cap = vertices[np.linalg.norm(vertices - tip, axis=1) < _END_CAP_MM]
        centre, radius, rms = _fit_sphere(cap)
        fits.append((rms / radius, centre, radius))
    if fits[1][0] < fits[0][0]:
        axis = -axis
        fits.reverse()
    # Refine the head on all the vertices lying on the first sphere.
    _, head_centre, radius = fits[0]
    shell = np.abs(np.linalg.norm(vertices - head_centre, axis=1) - radius) < _HEAD_SHELL_MM
    if np.count_nonzero(shell) < 10:
        raise ValueError("vertices: expected a whole femur with a spherical femoral head, found none")
    head_centre, radius, _ = _fit_sphere(vertices[shell])

    # (2) Shaft axis through the mid-shaft slab centroids.
    height = (vertices - centroid) @ axis
    low, high = height.min(), height.max()
    starts = np.arange(low + _SHAFT_RANGE[0] * (high - low), low + _SHAFT_RANGE[1] * (high - low), _SHAFT_SLAB_MM)
    centres = np.array([vertices[(height >= start) & (height < start + _SHAFT_SLAB_MM)].mean(axis=0)
                        for start in starts if np.any((height >= start) & (height < start + _SHAFT_SLAB_MM))])
    shaft_point = centres.mean(axis=0)
    _, _, slab_axes = np.linalg.svd(centres - shaft_point, full_matrices=False)
    shaft_axis = slab_axes[0] * np.sign(slab_axes[0] @ axis)

    # (3) Medial: the head's offset from the shaft axis.
    offset = head_centre - shaft_point
    medial = offset - (offset @ shaft_axis) * shaft_axis
    medial /= np.linalg.norm(medial)

    # (4) Anterior by handedness of a left femur; the condyles must be posterior.
    anterior = np.cross(shaft_axis, medial)
    distal_height = (vertices - shaft_point) @ shaft_axis
    condyles = vertices[distal_height < distal_height.min() + _END_CAP_MM].mean(axis=0)
    if (condyles - shaft_point) @ anterior >= 0:
        raise ValueError("vertices: expected a left femur (condyles posterior for anterior = long axis x medial), "
                         "got condyles anterior to the shaft; is it a right femur?")
    return WholeFemurAxes(head_centre=head_centre, head_radius=float(radius), shaft_axis=shaft_axis,
                          medial=medial, anterior=anterior)


def find_landmarks(vertices, faces, *, long_axis, medial) -> np.ndarray:
    """Vertex index of each of the :data:`LANDMARK_NAMES` (rules in the module docstring).

    Parameters
    ----------
    vertices : (V, 3) float, mm
        A distal (or whole) left femur, e.g. the mean model.
    faces : (F, 3) int
        Its outward-oriented triangles (for the vertex normals).
    long_axis : (3,) float
        Long axis in the vertices' frame, pointing proximally.
    medial : (3,) float
        Medial direction; only its part orthogonal to ``long_axis`` is used.

    Returns
    -------
    vertex_ids : (7,) int
        In :data:`LANDMARK_NAMES` order.
    """
    vertices = as_array("vertices", vertices, (None, 3))
    faces = as_array("faces", faces, (None, 3), dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"faces: expected indices in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
    z_axis, x_medial = _orthonormal_pair(long_axis, medial, "long_axis", "medial")
    y_anterior = np.cross(z_axis, x_medial)
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals

    medial_coordinate = vertices @ x_medial
    anterior_coordinate = vertices @ y_anterior
    height = vertices @ z_axis
    distal = height <= height.min() + DISTAL_REGION_MM

    def extreme(values, candidates, largest):
        masked = np.where(candidates, values, -np.inf if largest else np.inf)
        return int(np.argmax(masked) if largest else np.argmin(masked))

    medial_epicondyle = extreme(medial_coordinate, distal, largest=True)
    lateral_epicondyle = extreme(medial_coordinate, distal, largest=False)
    midline = 0.5 * (medial_coordinate[medial_epicondyle] + medial_coordinate[lateral_epicondyle])
    medial_half = distal & (medial_coordinate > midline)
    lateral_half = distal & (medial_coordinate <= midline)

    epicondyle_height = 0.5 * (height[medial_epicondyle] + height[lateral_epicondyle])
    trochlea = ((np.abs(height - epicondyle_height) <= TROCHLEA_SLAB_MM)
                & (np.abs(medial_coordinate - midline) <= TROCHLEA_HALF_WIDTH_MM)
                & (normals @ y_anterior >= _ANTERIOR_FACING_COSINE))
    if not np.any(trochlea):
        raise ValueError("vertices: expected an anterior trochlear surface at the epicondylar height, found none")

    return np.array([
        lateral_epicondyle,
        medial_epicondyle,
        extreme(height, lateral_half, largest=False),
        extreme(height, medial_half, largest=False),
        extreme(anterior_coordinate, lateral_half, largest=False),
        extreme(anterior_coordinate, medial_half, largest=False),
        extreme(anterior_coordinate, trochlea, largest=False),
    ])


def locate_landmarks(vertices, faces, *, head_centre, long_axis, medial, max_iterations: int = 20):
    """Landmarks and long axis of a distal femur, refined to a self-consistent frame.

    :func:`find_landmarks` depends on the axes and the axes on the landmarks,
    so this alternates: landmarks in the current axes, then the long axis from
    the epicondylar midpoint to ``head_centre`` (the mechanical axis of the
    anatomical frame) and the medial axis along the transepicondylar axis,
    until the landmark vertices no longer change.

    Parameters
    ----------
    vertices : (V, 3) float, mm
    faces : (F, 3) int
    head_centre : (3,) float, mm
        Femoral-head centre in the vertices' frame (from the whole femur).
    long_axis, medial : (3,) float
        Initial axes, e.g. :class:`WholeFemurAxes` ``shaft_axis`` and ``medial``.
    max_iterations : int

    Returns
    -------
    vertex_ids : (7,) int
        In :data:`LANDMARK_NAMES` order.
    long_axis : (3,) float, unit
        Epicondylar midpoint -> head centre.
    """
    vertices = as_array("vertices", vertices, (None, 3))
    head_centre = as_array("head_centre", head_centre, (3,))
    max_iterations = positive_int("max_iterations", max_iterations)
    lateral, medial_index = LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")
    vertex_ids = None
    for _ in range(max_iterations):
        new_ids = find_landmarks(vertices, faces, long_axis=long_axis, medial=medial)
        epicondyles = vertices[new_ids[[lateral, medial_index]]]
        long_axis = head_centre - epicondyles.mean(axis=0)
        long_axis = long_axis / np.linalg.norm(long_axis)
        medial = epicondyles[1] - epicondyles[0]
        if vertex_ids is not None and np.array_equal(new_ids, vertex_ids):
            break
        vertex_ids = new_ids
    return new_ids, long_axis


def anatomical_frame(landmarks, long_axis, side: str = "left") -> SimilarityTransform:
    """Rigid transform from the femur's anatomical frame to the landmarks' frame.

    Parameters
    ----------
    landmarks : (7, 3) float, mm
        Positions in :data:`LANDMARK_NAMES` order (model or world frame).
    long_axis : (3,) float
        Long axis in the same frame, pointing proximally (e.g.
        ``metadata["anatomy"]["long_axis"]`` for the model frame).
    side : {"left", "right"}
        The knee. X points to the subject's right on both: lateral -> medial
        on a left femur, medial -> lateral on a right one, so that Y = Z x X
        is anterior on both.

    Returns
    -------
    SimilarityTransform
        Scale 1; maps anatomical coordinates (X to the subject's right, Y
        anterior, Z proximal; origin mid-epicondylar) to the landmarks' frame.
        Its rotation's columns are X, Y, Z.
    """
    landmarks = as_array("landmarks", landmarks, (len(LANDMARK_NAMES), 3))
    if side not in ("left", "right"):
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
    lateral = landmarks[LANDMARK_NAMES.index("lateral_epicondyle")]
    medial = landmarks[LANDMARK_NAMES.index("medial_epicondyle")]
    across = medial - lateral if side == "left" else lateral - medial
    z_axis, x_axis = _orthonormal_pair(long_axis, across, "long_axis", "landmarks")
    rotation_matrix = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    return SimilarityTransform(Rotation.from_matrix(rotation_matrix), 0.5 * (lateral + medial), 1.0)


def has_anatomical_frame(model) -> bool:
    """Whether :func:`model_anatomical_frame` can read ``model``'s anatomical frame (an implant mesh's it cannot)."""
    return tuple(model.landmark_names) == LANDMARK_NAMES and _anatomy_of(model) is not None


def _anatomy_of(model) -> dict | None:
    """``model.metadata["anatomy"]`` if it holds a long axis (built by ``build_ssm``), else ``None``."""
    anatomy = model.metadata.get("anatomy") if isinstance(model.metadata, dict) else None
    return anatomy if isinstance(anatomy, dict) and "long_axis" in anatomy else None


def model_anatomical_frame(model, weights=None) -> SimilarityTransform:
    """:func:`anatomical_frame` of a :class:`~femtrack_core.ssm.ShapeModel` instance, in the model frame.

    Uses the instance's landmarks, its long axis and the model's side (a
    model of unknown side is taken as a left one). The long axis is the
    instance's own, from its epicondylar midpoint to its femoral-head centre,
    where the model has the head's modes (``metadata["anatomy"]``
    ``femoral_head_centre_mm`` and ``femoral_head_centre_modes_mm``, built
    by :mod:`femtrack_core.datasets.build_ssm`); otherwise the long axis
    stored with the model (``long_axis``, e.g. a known shape's).
    """
    if tuple(model.landmark_names) != LANDMARK_NAMES:
        raise ValueError(f"model: expected landmarks {LANDMARK_NAMES}, got {tuple(model.landmark_names)}")
    anatomy = _anatomy_of(model)
    if anatomy is None:
        raise ValueError("model: expected metadata['anatomy']['long_axis'] (built by femtrack_core.datasets.build_ssm)")
    landmarks = model.landmarks(weights)
    long_axis = np.asarray(anatomy["long_axis"], dtype=float)
    head_modes = anatomy.get("femoral_head_centre_modes_mm")
    if weights is not None and head_modes is not None:
        weights = np.asarray(weights, dtype=float)
        head_modes = as_array("metadata['anatomy']['femoral_head_centre_modes_mm']", head_modes, (model.n_modes, 3))
        head = np.asarray(anatomy["femoral_head_centre_mm"], dtype=float) + weights @ head_modes[:len(weights)]
        epicondyles = landmarks[[LANDMARK_NAMES.index("lateral_epicondyle"), LANDMARK_NAMES.index("medial_epicondyle")]]
        long_axis = head - epicondyles.mean(axis=0)
    return anatomical_frame(landmarks, long_axis, model.side or "left")


def clicked_turn_about_long_axis(model, weights, pose: SimilarityTransform, landmarks_3d) -> float:
    """How far clicked epicondyles turn a posed instance's anatomical frame about its long axis (deg, signed).

    The medio-lateral axis through the clicked (triangulated) epicondyles,
    made orthogonal to the instance's long axis, against the instance's own
    ``X`` axis (:func:`model_anatomical_frame`), both in the world: the
    rotation about the long axis taking the latter to the former. A shape
    fitted with the pose can trade a turn of the femur about its long axis
    for a shape that makes up for it in the silhouettes; the epicondyles
    clicked on the images say where the medio-lateral axis is.

    Parameters
    ----------
    model : ShapeModel
        With the anatomy of :func:`model_anatomical_frame`.
    weights : (M,) float, mm or None
    pose : SimilarityTransform
        Model frame -> world.
    landmarks_3d : (7, 3) float, mm
        World landmarks in :data:`LANDMARK_NAMES` order (NaN rows: not
        triangulated).

    Returns
    -------
    float, deg
        Positive counter-clockwise about the long axis (pointing
        proximally); NaN if an epicondyle was not triangulated.
    """
    clicked = _clicked_epicondyles(pose, landmarks_3d)
    if clicked is None:
        return float("nan")
    lateral, medial = clicked
    frame = model_anatomical_frame(model, weights)
    x_axis, long_axis = (pose.rotation * frame.rotation).apply(np.eye(3)[[0, 2]])
    across = medial - lateral if (model.side or "left") == "left" else lateral - medial
    long_axis, clicked = _orthonormal_pair(long_axis, across, "the long axis", "the clicked epicondyles")
    return float(np.degrees(np.arctan2(np.cross(x_axis, clicked) @ long_axis, x_axis @ clicked)))


def clicked_origin_offset(model, weights, pose: SimilarityTransform, landmarks_3d) -> np.ndarray:
    """How far clicked epicondyles put the anatomical origin from a posed instance's, in its anatomical axes (mm).

    The origin of :func:`anatomical_frame` is the epicondyles' midpoint: the
    clicked (triangulated) midpoint less the instance's, read along the
    instance's anatomical X, Y, Z (:func:`model_anatomical_frame`, posed).

    Parameters
    ----------
    model, weights, pose, landmarks_3d
        As :func:`clicked_turn_about_long_axis`'s.

    Returns
    -------
    (3,) float, mm
        NaN if an epicondyle was not triangulated.
    """
    clicked = _clicked_epicondyles(pose, landmarks_3d)
    if clicked is None:
        return np.full(3, np.nan)
    axes = pose * model_anatomical_frame(model, weights)
    return axes.rotation.inv().apply(0.5 * (clicked[0] + clicked[1]) - axes.translation)


def _clicked_epicondyles(pose, landmarks_3d):
    """``(lateral, medial)`` (3,) mm of clicked world landmarks, ``None`` if either was not triangulated (checked)."""
    if not isinstance(pose, SimilarityTransform):
        raise ValueError(f"pose: expected SimilarityTransform, got {type(pose).__name__}")
    landmarks_3d = as_array("landmarks_3d", landmarks_3d, (len(LANDMARK_NAMES), 3), finite=False)
    lateral = landmarks_3d[LANDMARK_NAMES.index("lateral_epicondyle")]
    medial = landmarks_3d[LANDMARK_NAMES.index("medial_epicondyle")]
    if not (np.all(np.isfinite(lateral)) and np.all(np.isfinite(medial))):
        return None
    return lateral, medial


def measure_shaft_axis(vertices, distal_points=None):
    """The shaft axis of a distal (or whole) femur, measured on its surface; ``None`` without enough shaft.

    The line through the centroids of 10 mm transverse slabs between
    :data:`SHAFT_HEIGHTS_MM` above the bone's most distal point (above the
    metaphysis's flare, in the part of the shaft a knee image shows), the
    slabs taken across the first principal axis and then across the line
    found, three times. The distal end is the one the ``distal_points`` lie
    at, or else the wider one (the condyles are wider than the shaft).

    Parameters
    ----------
    vertices : (V, 3) float, mm
    distal_points : (K, 3) float, mm, optional
        Points at the distal end, e.g. the distal condyle landmarks.

    Returns
    -------
    axis : (3,) float, unit, or None
        Pointing proximally; ``None`` if the bone reaches less than
        ``SHAFT_HEIGHTS_MM[0] + 30`` mm above its distal point (a crop of
        the condyles only).
    """
    vertices, centre, axis = _principal_axis(vertices, "a femur's surface")
    height = (vertices - centre) @ axis
    if distal_points is not None and len(distal_points):
        distal_points = as_array("distal_points", distal_points, (None, 3))
        distal_is_low = np.mean((distal_points - centre) @ axis) < 0.5 * (height.min() + height.max())
    else:
        distal_is_low = (_spread_across(vertices[height < height.min() + _END_SLAB_MM], axis)
                         > _spread_across(vertices[height > height.max() - _END_SLAB_MM], axis))
    axis = axis if distal_is_low else -axis
    for _ in range(3):
        height = (vertices - centre) @ axis
        height = height - height.min()
        top = min(SHAFT_HEIGHTS_MM[1], float(height.max()))
        if top - SHAFT_HEIGHTS_MM[0] < _MIN_SHAFT_MM:
            return None
        starts = np.arange(SHAFT_HEIGHTS_MM[0], top - _SHAFT_SLAB_MM + 1e-9, 0.5 * _SHAFT_SLAB_MM)
        slabs = [(height >= start) & (height < start + _SHAFT_SLAB_MM) for start in starts]
        centres = np.array([vertices[slab].mean(axis=0) for slab in slabs if np.count_nonzero(slab) >= 10])
        if len(centres) < 3:
            return None
        _, _, line = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=False)
        axis = line[0] * np.sign(line[0] @ axis)
    return axis


def model_shaft_axis(model, weights=None):
    """The shaft axis of a :class:`~femtrack_core.ssm.ShapeModel` (unit, model frame), or ``None``.

    The one stored at build time (``metadata["anatomy"]["shaft_axis"]``,
    from the whole femurs); else, for a femur (a model with both epicondyle
    landmarks: a CT segmentation or a mesh file with femtrack's landmark
    names), :func:`measure_shaft_axis` on the instance, its distal end at
    the distal condyle landmarks. A measured axis must cross the
    transepicondylar axis at :data:`MIN_SHAFT_TO_EPICONDYLES_DEG` or more:
    an object whose longest extent runs medio-laterally (a femoral implant
    is as wide as it is long) has no shaft.
    """
    stored = (model.metadata.get("anatomy") or {}).get("shaft_axis")
    if stored is not None:
        stored = as_array("model.metadata['anatomy']['shaft_axis']", stored, (3,))
        return stored / np.linalg.norm(stored)
    names = list(model.landmark_names)
    if not {"lateral_epicondyle", "medial_epicondyle"} <= set(names):
        return None
    landmarks = model.landmarks(weights)
    distal = [i for i, name in enumerate(names) if name.endswith("condyle_distal")]
    axis = measure_shaft_axis(model.instance(weights), landmarks[distal] if distal else None)
    across = landmarks[names.index("medial_epicondyle")] - landmarks[names.index("lateral_epicondyle")]
    if axis is None or abs(axis @ across) > np.cos(np.radians(MIN_SHAFT_TO_EPICONDYLES_DEG)) * np.linalg.norm(across):
        return None
    return axis


def _principal_axis(vertices, expected: str):
    """``vertices`` checked (``expected``: what they must be, >= 100 of them), their centroid and first principal axis."""
    vertices = as_array("vertices", vertices, (None, 3))
    if len(vertices) < 100:
        raise ValueError(f"vertices: expected {expected} (>= 100 vertices), got {len(vertices)}")
    centre = vertices.mean(axis=0)
    _, _, principal = np.linalg.svd(vertices - centre, full_matrices=False)
    return vertices, centre, principal[0]


def _spread_across(points, axis) -> float:
    """RMS distance (mm) of ``points`` from the line along ``axis`` through their centroid."""
    offsets = points - points.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum((offsets - np.outer(offsets @ axis, axis)) ** 2, axis=1))))


def _orthonormal_pair(primary, secondary, primary_name: str, secondary_name: str):
    """Unit ``primary`` and the unit part of ``secondary`` orthogonal to it."""
    primary = as_array(primary_name, primary, (3,))
    secondary = as_array(secondary_name, secondary, (3,))
    primary_norm = np.linalg.norm(primary)
    if primary_norm < 1e-12:
        raise ValueError(f"{primary_name}: expected a non-zero direction, got {primary.tolist()}")
    primary = primary / primary_norm
    orthogonal = secondary - (secondary @ primary) * primary
    orthogonal_norm = np.linalg.norm(orthogonal)
    if orthogonal_norm < 1e-6 * max(np.linalg.norm(secondary), 1e-300):
        raise ValueError(f"{secondary_name}: expected a direction not parallel to {primary_name}, "
                         f"got {np.asarray(secondary).tolist()}")
    return primary, orthogonal / orthogonal_norm


def _fit_sphere(points: np.ndarray):
    """Algebraic least-squares sphere: centre (3,), radius, RMS radial residual (mm)."""
    design = np.column_stack([2.0 * points, np.ones(len(points))])
    solution, *_ = np.linalg.lstsq(design, np.sum(points ** 2, axis=1), rcond=None)
    centre = solution[:3]
    radius = float(np.sqrt(solution[3] + centre @ centre))
    rms = float(np.sqrt(np.mean((np.linalg.norm(points - centre, axis=1) - radius) ** 2)))
    return centre, radius, rms
