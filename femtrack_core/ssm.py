"""Statistical shape model (SSM) of the distal femur, after Valenti et al. section 2.1.

A shape is an ordered set of ``V`` vertices in correspondence (vertex ``i`` is
the same anatomical point on every shape) plus one shared triangle list. The
model is the mean shape ``M_bar`` and the principal modes ``M_o`` of the
aligned training shapes (paper Eq. 1), and an instance is (Eq. 2)::

    M_SSM = M_bar + sum_o alpha_o * M_o

Conventions
-----------
* Millimetres throughout. The *model frame* has its origin at the centroid of
  the mean shape; its axes are those of the training data after alignment.
* A mode ``M_o`` is a unit-norm eigenvector of the ``3V``-dimensional
  covariance, stored reshaped to ``(V, 3)``; its weight ``alpha_o`` is
  therefore in mm (the root of the summed squared vertex displacements) and
  has standard deviation ``sigma_o`` over the training population.
* Alignment is *rigid* (rotation and translation, no scaling), so the model
  stays in mm and the size variation of the population lives in the modes.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from femtrack_core._checks import as_array, as_faces, positive, positive_int
from femtrack_core.transform import SimilarityTransform, register_similarity

#: File of the embedded default model, built by :mod:`femtrack_core.datasets.build_ssm`.
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "data" / "distal_femur_ssm.npz"

#: The knees a model can be of.
SIDES = ("left", "right")

#: Surface mesh files :meth:`ShapeModel.from_mesh` reads (a model file is ``.npz``).
MESH_SUFFIXES = (".stl", ".ply", ".obj")

#: Generalised Procrustes analysis stops when the mean moves less than this (mm RMS).
GPA_TOLERANCE_MM = 1e-10
GPA_MAX_ITERATIONS = 100

#: Eigenvalues below this fraction of the largest are numerical zeros (rank <= O - 1).
_RELATIVE_EIGENVALUE_FLOOR = 1e-12

# A fixed zip timestamp makes two builds of the same model byte-identical.
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class ShapeModel:
    """Point distribution model: mean shape, unit modes and their variances.

    Attributes
    ----------
    mean : (V, 3) float, mm
        Mean shape in the model frame, centroid at the origin.
    modes : (M, V, 3) float
        Unit-norm eigenvectors (each flattened ``(3V,)`` vector has norm 1),
        mutually orthogonal, in order of decreasing variance.
    variances : (M,) float, mm^2
        Eigenvalues ``sigma_o^2`` of the covariance (paper Eq. 1), descending, > 0.
    faces : (F, 3) int
        Triangles indexing ``mean``; the same for every instance.
    landmark_names : tuple of str
        Names of the initialisation landmarks (see :mod:`femtrack_core.anatomy`).
    landmark_vertices : (L,) int
        Vertex index of each named landmark.
    subjects : tuple of str
        Identifiers of the training shapes.
    metadata : dict
        JSON-serialisable provenance: source, licence, crop rule, build parameters.
    """

    mean: np.ndarray
    modes: np.ndarray
    variances: np.ndarray
    faces: np.ndarray
    landmark_names: tuple = ()
    landmark_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    subjects: tuple = ()
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        mean = as_array("mean", self.mean, (None, 3))
        n_vertices = len(mean)
        if n_vertices < 3:
            raise ValueError(f"mean: expected at least 3 vertices, got {n_vertices}")
        modes = as_array("modes", self.modes, (None, n_vertices, 3))
        variances = as_array("variances", self.variances, (len(modes),))
        if np.any(variances <= 0) or np.any(np.diff(variances) > 0):
            raise ValueError(f"variances: expected positive values in descending order, got {variances.tolist()}")
        flat_modes = modes.reshape(len(modes), 3 * n_vertices)
        if not np.allclose(flat_modes @ flat_modes.T, np.eye(len(modes)), atol=1e-6):
            raise ValueError("modes: expected orthonormal eigenvectors (unit norm, mutually orthogonal)")
        faces = as_faces("faces", self.faces, n_vertices)
        landmark_names = tuple(self.landmark_names)
        if not all(isinstance(name, str) and name for name in landmark_names) \
                or len(set(landmark_names)) != len(landmark_names):
            raise ValueError(f"landmark_names: expected distinct non-empty strings, got {landmark_names}")
        landmark_vertices = _as_vertex_ids("landmark_vertices", self.landmark_vertices, n_vertices)
        if len(landmark_vertices) != len(landmark_names):
            raise ValueError(f"landmark_vertices: expected one vertex per landmark name ({len(landmark_names)}), "
                             f"got {len(landmark_vertices)}")
        subjects = tuple(self.subjects)
        if not all(isinstance(subject, str) for subject in subjects):
            raise ValueError(f"subjects: expected strings, got {subjects}")
        if not isinstance(self.metadata, dict):
            raise ValueError(f"metadata: expected a dict, got {type(self.metadata).__name__}")
        for name, value in (("mean", mean), ("modes", modes), ("variances", variances), ("faces", faces),
                            ("landmark_names", landmark_names), ("landmark_vertices", landmark_vertices),
                            ("subjects", subjects)):
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ building
    @classmethod
    def build(cls, shapes, faces, *, landmark_vertices=(), landmark_names=(), n_modes=None,
              variance_fraction=None, subjects=None, metadata=None) -> "ShapeModel":
        """Build the model from training shapes in correspondence.

        Steps: (1) rigid generalised Procrustes alignment (:func:`procrustes_align`);
        (2) PCA of the aligned shapes by SVD of the centred data matrix, with the
        ``1 / (O - 1)`` covariance of the paper's Eq. 1; (3) keep the significant
        modes (non-zero eigenvalues, hence at most ``O - 1``), optionally fewer.

        Parameters
        ----------
        shapes : (O, V, 3) float, mm
            Training shapes, ``O >= 2``, in any rigid pose.
        faces : (F, 3) int
            Shared triangles.
        landmark_vertices : (L,) int
            Vertex index of each landmark.
        landmark_names : sequence of str, length L
        n_modes : int, optional
            Keep at most this many modes.
        variance_fraction : float in (0, 1], optional
            Keep the fewest modes whose variances sum to at least this fraction
            of the total.
        subjects : sequence of str, length O, optional
            Training identifiers; default ``"0", "1", ...``.
        metadata : dict, optional
            Provenance; the GPA iteration count is added under ``"gpa_iterations"``.

        Returns
        -------
        ShapeModel
        """
        shapes = as_array("shapes", shapes, (None, None, 3))
        n_shapes = len(shapes)
        if n_shapes < 2:
            raise ValueError(f"shapes: expected at least 2 training shapes, got {n_shapes}")
        subjects = tuple(str(index) for index in range(n_shapes)) if subjects is None else tuple(subjects)
        if len(subjects) != n_shapes:
            raise ValueError(f"subjects: expected {n_shapes} identifiers (one per shape), got {len(subjects)}")
        if n_modes is not None:
            n_modes = positive_int("n_modes", n_modes)
        if variance_fraction is not None:
            variance_fraction = positive("variance_fraction", variance_fraction)
            if variance_fraction > 1.0:
                raise ValueError(f"variance_fraction: expected a number in (0, 1], got {variance_fraction!r}")

        # (1) Rigid GPA: the mean is the model, its centroid the model origin.
        aligned, _, iterations = procrustes_align(shapes)
        mean = aligned.mean(axis=0)

        # (2) PCA. With X the centred (O, 3V) data matrix, D = X^T X / (O - 1)
        # has eigenvectors the right singular vectors of X and eigenvalues
        # s^2 / (O - 1); the SVD never forms the 3V x 3V matrix.
        centred = (aligned - mean).reshape(n_shapes, -1)
        _, singular_values, right_vectors = np.linalg.svd(centred, full_matrices=False)
        eigenvalues = singular_values ** 2 / (n_shapes - 1)

        # (3) Significant modes: non-zero eigenvalues (the centring removes one
        # degree of freedom, so at most O - 1), then the optional limits.
        n_keep = int(np.count_nonzero(eigenvalues > _RELATIVE_EIGENVALUE_FLOOR * max(eigenvalues[0], 1e-300)))
        n_keep = min(n_keep, n_shapes - 1)
        if variance_fraction is not None and n_keep:
            cumulative = np.cumsum(eigenvalues[:n_keep]) / np.sum(eigenvalues[:n_keep])
            n_keep = int(np.searchsorted(cumulative, variance_fraction * (1 - 1e-12)) + 1)
        if n_modes is not None:
            n_keep = min(n_keep, n_modes)
        modes = right_vectors[:n_keep]
        # An eigenvector's sign is arbitrary; fix it (largest entry positive) so
        # that rebuilding the same data gives the same file.
        largest = np.argmax(np.abs(modes), axis=1)
        modes = modes * np.sign(modes[np.arange(n_keep), largest])[:, None]

        metadata = dict(metadata or {})
        metadata["gpa_iterations"] = iterations
        return cls(mean=mean, modes=modes.reshape(n_keep, shapes.shape[1], 3), variances=eigenvalues[:n_keep], faces=faces,
                   landmark_names=tuple(landmark_names), landmark_vertices=np.asarray(landmark_vertices, dtype=int),
                   subjects=subjects, metadata=metadata)

    # ---------------------------------------------------------------- properties
    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def n_modes(self) -> int:
        return len(self.modes)

    @property
    def standard_deviations(self) -> np.ndarray:
        """(M,) float, mm: ``sigma_o``, the spread of each mode weight in the training set."""
        return np.sqrt(self.variances)

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        """(M,) float: each mode's share of the total variance kept in the model."""
        return self.variances / np.sum(self.variances)

    @property
    def side(self) -> str | None:
        """``"left"`` or ``"right"``: the knee the model is of (``metadata["anatomy"]["side"]``); ``None`` if unknown."""
        anatomy = self.metadata.get("anatomy")
        side = anatomy.get("side") if isinstance(anatomy, dict) else None
        return side if side in SIDES else None

    @property
    def source_frame(self) -> SimilarityTransform:
        """Model frame -> the coordinates of the file the model was made from.

        The identity for an SSM. A model made from a surface mesh
        (:meth:`from_mesh`) is centred on its vertex centroid, so that the
        optimisers turn it about itself; its poses are reported in the mesh
        file's own coordinates through this transform
        (``pose_of_file = pose * source_frame.inverse()``).
        """
        offset = self.metadata.get("source_offset_mm", (0.0, 0.0, 0.0))
        return SimilarityTransform.from_params(np.concatenate([[0.0, 0.0, 0.0], np.asarray(offset, float), [1.0]]))

    def mirrored(self) -> "ShapeModel":
        """The model reflected across its sagittal plane: a left knee's model becomes a right knee's.

        Vertices and modes have their model-frame ``x`` negated (the LLP26
        model frame's medio-lateral axis; any plane gives the same shape up
        to a rotation), the faces are re-oriented so that their normals point
        outwards again, and the landmarks keep their names (the lateral
        epicondyle stays lateral). The anatomy metadata (long axis, side)
        follow; the variances and weights are unchanged, so an instance of
        the mirrored model is the mirror image of the same instance of this one.

        Raises
        ------
        ValueError
            If the model's side is unknown (``metadata["anatomy"]["side"]``).
        """
        if self.side is None:
            raise ValueError("model: expected metadata['anatomy']['side'] ('left' or 'right') to mirror it, got none")
        reflect = np.array([-1.0, 1.0, 1.0])
        metadata = json.loads(json.dumps(self.metadata))
        anatomy = metadata["anatomy"]
        anatomy["side"] = "right" if self.side == "left" else "left"
        for key in ("long_axis", "anterior_axis", "medial_axis", "shaft_axis", "femoral_head_centre_mm",
                    "femoral_head_centre_modes_mm"):
            if key in anatomy:
                anatomy[key] = (np.asarray(anatomy[key], dtype=float) * reflect).tolist()
        if "source_offset_mm" in metadata:
            metadata["source_offset_mm"] = (np.asarray(metadata["source_offset_mm"], dtype=float) * reflect).tolist()
        metadata["mirrored"] = f"mirror image (model x negated) of a {self.side} model"
        return ShapeModel(self.mean * reflect, self.modes * reflect, self.variances, self.faces[:, [0, 2, 1]],
                          self.landmark_names, self.landmark_vertices, self.subjects, metadata)

    @classmethod
    def from_mesh(cls, path, landmarks, *, max_faces: int = 12000) -> "ShapeModel":
        """A known shape from a surface mesh file: a model with no modes (``.stl``, ``.ply``, ``.obj``).

        The mesh's duplicate vertices are merged and, if it has more than
        ``max_faces`` triangles, it is reduced by trimesh's quadric decimation
        (``fast-simplification``): the tracker's cost grows with the outline's
        length, not with the detail of a CAD surface. Triangles on edges
        shared by more than two (segmentations and decimation leave a few),
        repeated and zero-area ones are then dropped (``metadata["repair"]``
        says how many): the silhouette needs a manifold. The model is centred on
        its vertex centroid (:attr:`source_frame` maps back to the file's
        coordinates, in which poses are reported).

        Parameters
        ----------
        path : path
            Mesh file, in mm.
        landmarks : mapping of str to (3,) float, mm
            Named landmark positions in the mesh file's coordinates (e.g.
            read from a YAML ``name: [x, y, z]`` file by
            :func:`read_model_landmarks`); each becomes the nearest vertex.
        max_faces : int

        Raises
        ------
        ValueError
            If the file cannot be read as a triangle mesh, a landmark is not
            a finite 3-vector, or a landmark lies farther than 5 mm from the surface.
        """
        path = Path(path)
        max_faces = positive_int("max_faces", max_faces)
        if not path.is_file():
            raise ValueError(f"path: expected an existing mesh file (.stl, .ply, .obj), got {str(path)!r}")
        try:
            mesh = trimesh.load(path, force="mesh", process=True)
        except Exception as error:  # noqa: BLE001 - trimesh raises many kinds on a bad file
            raise ValueError(f"path: {str(path)!r} is not a readable triangle mesh ({error})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"path: expected a triangle mesh in {str(path)!r}, got no triangles")
        original_faces = len(mesh.faces)
        if original_faces > max_faces:
            mesh = mesh.simplify_quadric_decimation(face_count=max_faces)
        mesh, dropped = _manifold(mesh)
        if len(mesh.faces) == 0:
            raise ValueError(f"path: expected a manifold triangle mesh in {str(path)!r}, got none left after "
                             f"dropping {dropped} triangles on edges shared by more than two")
        vertices, faces = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64)
        names, ids = [], []
        for name, point in dict(landmarks).items():
            point = as_array(f"landmarks[{name!r}]", point, (3,))
            distances = np.linalg.norm(vertices - point, axis=1)
            nearest = int(np.argmin(distances))
            if distances[nearest] > 5.0:
                raise ValueError(f"landmarks[{name!r}]: expected a point on the surface of {path.name}, got one "
                                 f"{distances[nearest]:.1f} mm from its nearest vertex")
            names.append(str(name))
            ids.append(nearest)
        centroid = vertices.mean(axis=0)
        metadata = {"description": f"known shape from the surface mesh {path.name}",
                    "source": str(path), "source_offset_mm": centroid.tolist(),
                    "model_frame": "the mesh file's axes, origin at the vertex centroid (source_offset_mm in the file)",
                    "decimation": (f"trimesh quadric decimation from {original_faces} to {len(faces) + dropped} "
                                   "triangles" if original_faces > max_faces
                                   else f"{original_faces} triangles, not decimated"),
                    "repair": (f"{dropped} triangles on edges shared by more than two dropped (leaving holes)"
                               if dropped else "none needed (every edge shared by at most two triangles)"),
                    "units": "mm"}
        return cls(vertices - centroid, np.zeros((0, len(vertices), 3)), np.zeros(0), faces, tuple(names),
                   np.asarray(ids, dtype=np.int64), (path.stem,), metadata)

    # ---------------------------------------------------------------- instances
    def instance(self, weights=None) -> np.ndarray:
        """Shape of Eq. 2: ``mean + sum_o weights[o] * modes[o]``.

        Parameters
        ----------
        weights : (M',) float, mm, optional
            ``alpha_o`` for the first ``M' <= M`` modes; the others are 0.
            ``None`` gives the mean.

        Returns
        -------
        vertices : (V, 3) float, mm, model frame
        """
        weights = self._weights(weights)
        # einsum, not tensordot (BLAS): the same bits on every machine (femtrack_core.reproducible).
        return self.mean + np.einsum("m,mvk->vk", weights, self.modes[:len(weights)])

    def landmarks(self, weights=None) -> np.ndarray:
        """(L, 3) float, mm: the landmark vertices of :meth:`instance`, in ``landmark_names`` order."""
        return self.instance(weights)[self.landmark_vertices]

    def landmark(self, name: str, weights=None) -> np.ndarray:
        """(3,) float, mm: one named landmark of :meth:`instance`."""
        if name not in self.landmark_names:
            raise ValueError(f"name: expected one of {self.landmark_names}, got {name!r}")
        return self.instance(weights)[self.landmark_vertices[self.landmark_names.index(name)]]

    def mesh(self, weights=None) -> trimesh.Trimesh:
        """:meth:`instance` as a triangle mesh (vertex order kept)."""
        return trimesh.Trimesh(self.instance(weights), self.faces, process=False)

    def fit(self, shape, *, max_iterations: int = 50, tolerance_mm: float = 1e-9):
        """Weights and rigid pose that best explain a shape in correspondence.

        Alternates (a) the rigid least-squares pose of the current instance onto
        ``shape`` and (b) the least-squares weights of the shape brought back to
        the model frame, which for orthonormal modes is the projection
        ``alpha = M^T (x - mean)``.

        Parameters
        ----------
        shape : (V, 3) float, mm
            Vertices in correspondence with the model, in any rigid pose.
        max_iterations : int
        tolerance_mm : float
            Stop when the RMS vertex change of the model-frame shape is below this.

        Returns
        -------
        weights : (M,) float, mm
        pose : SimilarityTransform
            Rigid (scale 1), so that ``pose.apply(self.instance(weights)) ~ shape``.
        """
        shape = as_array("shape", shape, (self.n_vertices, 3))
        max_iterations = positive_int("max_iterations", max_iterations)
        tolerance_mm = positive("tolerance_mm", tolerance_mm)
        flat_modes = self.modes.reshape(self.n_modes, 3 * self.n_vertices)
        weights = np.zeros(self.n_modes)
        previous = None
        for _ in range(max_iterations):
            pose = register_similarity(self.instance(weights), shape, with_scale=False)
            in_model_frame = pose.inverse().apply(shape)
            weights = flat_modes @ (in_model_frame - self.mean).ravel()
            if previous is not None and _rms(in_model_frame - previous) < tolerance_mm:
                break
            previous = in_model_frame
        return weights, pose

    def _weights(self, weights) -> np.ndarray:
        if weights is None:
            return np.zeros(0)
        weights = as_array("weights", weights, (None,))
        if len(weights) > self.n_modes:
            raise ValueError(f"weights: expected at most {self.n_modes} mode weights, got {len(weights)}")
        return weights

    # ------------------------------------------------------------------ file I/O
    def save(self, path) -> Path:
        """Write the model to one ``.npz`` file (no pickles; metadata as JSON).

        The archive is written with fixed timestamps, so the same model gives
        the same bytes. Returns the path written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"path: expected a file name ending in .npz, got {str(path)!r}")
        try:
            metadata_json = json.dumps(self.metadata, sort_keys=True)
        except TypeError as error:
            raise ValueError(f"metadata: expected JSON-serialisable values ({error})") from None
        entries = {
            "mean": self.mean,
            "modes": self.modes,
            "variances": self.variances,
            "faces": self.faces.astype(np.int32),
            "landmark_vertices": self.landmark_vertices.astype(np.int32),
            "landmark_names": np.array(self.landmark_names, dtype=str),
            "subjects": np.array(self.subjects, dtype=str),
            "metadata": np.array(metadata_json),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name, array in entries.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE_TIME)
                info.compress_type = zipfile.ZIP_DEFLATED
                with archive.open(info, "w") as stream:
                    np.lib.format.write_array(stream, np.ascontiguousarray(array), allow_pickle=False)
        return path

    @classmethod
    def load(cls, path) -> "ShapeModel":
        """Read a model written by :meth:`save` (computations in float64)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"path: expected an existing .npz model file, got {str(path)!r}")
        with np.load(path, allow_pickle=False) as archive:
            missing = {"mean", "modes", "variances", "faces", "landmark_vertices", "landmark_names",
                       "subjects", "metadata"} - set(archive.files)
            if missing:
                raise ValueError(f"path: expected a shape model file, {str(path)!r} lacks {sorted(missing)}")
            return cls(mean=archive["mean"].astype(np.float64),
                       modes=archive["modes"].astype(np.float64),
                       variances=archive["variances"].astype(np.float64),
                       faces=archive["faces"].astype(np.int64),
                       landmark_names=tuple(str(name) for name in archive["landmark_names"]),
                       landmark_vertices=archive["landmark_vertices"].astype(np.int64),
                       subjects=tuple(str(subject) for subject in archive["subjects"]),
                       metadata=json.loads(archive["metadata"].item()))


def default_model() -> ShapeModel:
    """The embedded distal-femur SSM (23 LLP26 subjects; see ``data/NOTICE.md``)."""
    return ShapeModel.load(DEFAULT_MODEL_PATH)


def load_model(path, landmarks_path=None, *, max_faces: int = 12000) -> ShapeModel:
    """A model file (``.npz``, :meth:`ShapeModel.save`) or a surface mesh with its landmarks YAML.

    Parameters
    ----------
    path : path
        ``.npz`` shape model, or ``.stl`` / ``.ply`` / ``.obj`` mesh (mm).
    landmarks_path : path, optional
        For a mesh: YAML of ``name: [x, y, z]`` (mm, the mesh's coordinates),
        required; for an ``.npz``: must be ``None``.
    max_faces : int
        For a mesh: see :meth:`ShapeModel.from_mesh`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        if landmarks_path:
            raise ValueError(f"landmarks_path: a .npz model carries its landmarks; expected none, got {str(landmarks_path)!r}")
        return ShapeModel.load(path)
    if suffix in MESH_SUFFIXES:
        if not landmarks_path:
            raise ValueError(f"landmarks_path: a mesh model ({path.name}) needs its landmarks (YAML name: [x, y, z] mm), "
                             "got none")
        return ShapeModel.from_mesh(path, read_model_landmarks(landmarks_path), max_faces=max_faces)
    raise ValueError(f"path: expected a .npz shape model or a {'/'.join(MESH_SUFFIXES)} mesh, got {str(path)!r}")


def _manifold(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int]:
    """``(mesh, dropped)``: ``mesh`` without duplicate, degenerate and non-manifold triangles.

    The silhouette needs every edge shared by at most two triangles (a front-
    and a back-facing one); segmentation surfaces and quadric decimation can
    leave a few edges shared by more. Every triangle on such an edge is
    dropped (a small hole, which the silhouette treats as a boundary), as are
    repeated and zero-area triangles; ``dropped`` counts them all.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    # Repeated triangles (in any vertex order: the first is kept) and triangles with a repeated vertex.
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    keep = np.zeros(len(faces), dtype=bool)
    keep[first] = True
    keep &= (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    # Triangles on an edge shared by more than two (dropping them cannot make another such edge).
    kept = np.flatnonzero(keep)
    edges = np.sort(np.concatenate([faces[kept][:, [0, 1]], faces[kept][:, [1, 2]], faces[kept][:, [2, 0]]]), axis=1)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    crowded = (counts[inverse.ravel()] > 2).reshape(3, len(kept)).any(axis=0)
    keep[kept[crowded]] = False
    dropped = int(len(faces) - keep.sum())
    if dropped == 0:
        return mesh, 0
    repaired = trimesh.Trimesh(np.asarray(mesh.vertices), faces[keep], process=False)
    repaired.remove_unreferenced_vertices()
    return repaired, dropped


def read_model_landmarks(path) -> dict:
    """Named 3D landmarks from a YAML file of ``name: [x, y, z]`` (mm), in file order.

    Raises
    ------
    ValueError
        If the file is missing or not such a mapping.
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"landmarks_path: expected an existing YAML file, got {str(path)!r}")
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ValueError(f"landmarks_path: {str(path)!r} is not YAML ({' '.join(str(error).split())})") from None
    if not isinstance(document, dict) or not document:
        raise ValueError(f"landmarks_path: expected a mapping name: [x, y, z] in {str(path)!r}, got "
                         f"{type(document).__name__}")
    return {str(name): as_array(f"landmarks_path {name!r}", value, (3,)) for name, value in document.items()}


def procrustes_align(shapes, *, tolerance_mm: float = GPA_TOLERANCE_MM, max_iterations: int = GPA_MAX_ITERATIONS):
    """Rigid generalised Procrustes alignment of shapes in correspondence.

    Each shape is rigidly registered (rotation and translation, no scale) onto
    the current mean, the mean is recomputed, and this repeats until the mean
    stops moving. The mean is then rotated, as a whole with the aligned shapes,
    onto the plain average of the input shapes, so the model frame keeps the
    axes of the training data (and does not depend on the order of the shapes),
    and translated to put its centroid at the origin.

    Parameters
    ----------
    shapes : (O, V, 3) float, mm
        ``O >= 2`` shapes.
    tolerance_mm : float
        Convergence threshold on the RMS vertex change of the mean.
    max_iterations : int

    Returns
    -------
    aligned : (O, V, 3) float, mm
        The shapes in the model frame; their mean has its centroid at the origin.
    poses : list of SimilarityTransform
        Rigid ``poses[o]`` with ``poses[o].apply(shapes[o]) == aligned[o]``.
    iterations : int
        Alignment passes until convergence.
    """
    shapes = as_array("shapes", shapes, (None, None, 3))
    if len(shapes) < 2:
        raise ValueError(f"shapes: expected at least 2 shapes, got {len(shapes)}")
    tolerance_mm = positive("tolerance_mm", tolerance_mm)
    max_iterations = positive_int("max_iterations", max_iterations)

    # Initial reference: the first shape, centred (any shape would do; the
    # final orientation step below removes the dependence).
    reference = shapes[0] - shapes[0].mean(axis=0)
    for iterations in range(1, max_iterations + 1):
        poses = [register_similarity(shape, reference, with_scale=False) for shape in shapes]
        mean = np.mean([pose.apply(shape) for pose, shape in zip(poses, shapes)], axis=0)
        # Re-fix the mean's pose on the reference so only its shape evolves.
        mean = register_similarity(mean, reference, with_scale=False).apply(mean)
        converged = _rms(mean - reference) < tolerance_mm
        reference = mean
        if converged:
            break

    # Orient the converged mean like the input data, centroid at the origin.
    orientation = register_similarity(reference, shapes.mean(axis=0), with_scale=False)
    to_model = SimilarityTransform(orientation.rotation, -orientation.rotation.apply(reference.mean(axis=0)))
    poses = [to_model * register_similarity(shape, reference, with_scale=False) for shape in shapes]
    aligned = np.stack([pose.apply(shape) for pose, shape in zip(poses, shapes)])
    return aligned, poses, iterations


def _as_vertex_ids(name: str, ids, n_vertices: int) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise ValueError(f"{name}: expected shape (L,), got {ids.shape}")
    if len(ids) and (ids.dtype.kind not in "iu" or ids.min() < 0 or ids.max() >= n_vertices):
        raise ValueError(f"{name}: expected integer indices in [0, {n_vertices}), got {ids.tolist()}")
    return ids.astype(np.int64)


def _rms(differences: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(differences ** 2, axis=-1))))
