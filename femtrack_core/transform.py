"""Similarity transforms (scale, rotation, translation) and their registration.

A :class:`SimilarityTransform` maps model points ``x`` (mm, model frame) to
world points ``s R x + t``. It is a value object in the style of
:class:`scipy.spatial.transform.Rotation`: build it with ``from_*``, read it with
``as_*``. Quaternions are scalar-last ``(x, y, z, w)`` as in scipy and ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array, positive
from femtrack_core.reproducible import det3, sin_cos_degrees, svd3

#: Euler convention of pose parameters: extrinsic rotations about x, then y, then z.
EULER_SEQUENCE = "xyz"


def euler_quaternions(angles) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` of :data:`EULER_SEQUENCE` angles, as ``Rotation.from_euler``.

    With :func:`~femtrack_core.reproducible.sin_cos_degrees` rather than
    libm's ``sin``/``cos`` (which differ in the last bit between CPUs), so
    that the optimisers' increments give the same bits on every machine.

    Parameters
    ----------
    angles : (..., 3) float, deg
        Rotations about x, y and z (extrinsic: ``R = Rz Ry Rx``).

    Returns
    -------
    quaternions : (..., 4) float
    """
    angles = np.asarray(angles, dtype=float)
    if angles.shape[-1:] != (3,):
        raise ValueError(f"angles: expected shape (..., 3), got {angles.shape}")
    (sx, sy, sz), (cx, cy, cz) = (np.moveaxis(half, -1, 0) for half in sin_cos_degrees(angles / 2.0))
    return np.stack([sx * cy * cz - cx * sy * sz, cx * sy * cz + sx * cy * sz,
                     cx * cy * sz - sx * sy * cz, cx * cy * cz + sx * sy * sz], axis=-1)


def _quaternion_matrix(quaternion) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion ``(x, y, z, w)`` (as ``Rotation.from_quat(q).as_matrix()``)."""
    x, y, z, w = (float(component) for component in quaternion)
    return np.array([[x * x - y * y - z * z + w * w, 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                     [2.0 * (x * y + z * w), -x * x + y * y - z * z + w * w, 2.0 * (y * z - x * w)],
                     [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), -x * x - y * y + z * z + w * w]])


def rotate(matrix, points) -> np.ndarray:
    """``points @ matrix.T`` for (3, 3) ``matrix``, (N, 3) ``points``; no BLAS (:mod:`~femtrack_core.reproducible`)."""
    return np.einsum("ij,nj->ni", matrix, points)


@dataclass(frozen=True)
class SimilarityTransform:
    """``x -> scale * rotation.apply(x) + translation``.

    Attributes
    ----------
    rotation : scipy.spatial.transform.Rotation
        A single rotation.
    translation : (3,) float, mm
    scale : float
        Isotropic scale factor, > 0.
    """

    rotation: Rotation
    translation: np.ndarray
    scale: float = 1.0

    def __post_init__(self):
        if not isinstance(self.rotation, Rotation) or not self.rotation.single:
            raise ValueError(f"rotation: expected a single scipy Rotation, got {self.rotation!r}")
        object.__setattr__(self, "translation", as_array("translation", self.translation, (3,)))
        object.__setattr__(self, "scale", positive("scale", self.scale))

    # ----------------------------------------------------------------- builders
    @classmethod
    def identity(cls) -> "SimilarityTransform":
        return cls(Rotation.identity(), np.zeros(3), 1.0)

    @classmethod
    def from_matrix(cls, matrix) -> "SimilarityTransform":
        """From a (4, 4) homogeneous matrix ``[[s R, t], [0, 1]]``."""
        matrix = as_array("matrix", matrix, (4, 4))
        if not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-9):
            raise ValueError(f"matrix: expected last row [0, 0, 0, 1], got {matrix[3].tolist()}")
        linear = matrix[:3, :3]
        determinant = np.linalg.det(linear)
        if determinant <= 0:
            raise ValueError(f"matrix: expected a positive-determinant linear part, got det {determinant:.3g}")
        scale = determinant ** (1.0 / 3.0)
        rotation_matrix = linear / scale
        if not np.allclose(rotation_matrix @ rotation_matrix.T, np.eye(3), atol=1e-6):
            raise ValueError("matrix: expected scale times a rotation, got a sheared or anisotropic linear part")
        return cls(Rotation.from_matrix(rotation_matrix), matrix[:3, 3], scale)

    @classmethod
    def from_params(cls, params) -> "SimilarityTransform":
        """From ``(rx, ry, rz, tx, ty, tz, s)``: Euler deg (:data:`EULER_SEQUENCE`), mm, scale."""
        params = as_array("params", params, (7,))
        return cls(Rotation.from_quat(euler_quaternions(params[:3])), params[3:6], params[6])

    # ------------------------------------------------------------------ readers
    def as_matrix(self) -> np.ndarray:
        """The (4, 4) homogeneous matrix ``[[s R, t], [0, 1]]``."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.scale * self.rotation.as_matrix()
        matrix[:3, 3] = self.translation
        return matrix

    def as_params(self) -> np.ndarray:
        """``(rx, ry, rz, tx, ty, tz, s)``, the inverse of :meth:`from_params`."""
        return np.concatenate([self.rotation.as_euler(EULER_SEQUENCE, degrees=True),
                               self.translation, [self.scale]])

    def as_quat(self) -> np.ndarray:
        """Rotation as a unit quaternion ``(x, y, z, w)``, (4,)."""
        return self.rotation.as_quat()

    # --------------------------------------------------------------- operations
    def apply(self, points) -> np.ndarray:
        """Transform points (N, 3) mm (model frame) to (N, 3) mm (world)."""
        points = as_array("points", points, (None, 3))
        return self.scale * rotate(self.rotation.as_matrix(), points) + self.translation

    def inverse(self) -> "SimilarityTransform":
        inverse_rotation = self.rotation.inv()
        return SimilarityTransform(inverse_rotation,
                                   -rotate(inverse_rotation.as_matrix(), self.translation[None])[0] / self.scale,
                                   1.0 / self.scale)

    def __mul__(self, other: "SimilarityTransform") -> "SimilarityTransform":
        """Composition: ``(a * b).apply(x) == a.apply(b.apply(x))``."""
        if not isinstance(other, SimilarityTransform):
            return NotImplemented
        return SimilarityTransform(self.rotation * other.rotation,
                                   self.apply(other.translation[None])[0], self.scale * other.scale)

    def perturbed(self, delta) -> "SimilarityTransform":
        """This pose moved by a local increment, as the optimisers search it.

        Parameters
        ----------
        delta : (7,) float
            ``(rx, ry, rz)`` deg: Euler rotation (:data:`EULER_SEQUENCE`) about
            the *model* origin in model axes, applied before this rotation;
            ``(tx, ty, tz)`` mm added to the world translation; ``ds`` added to
            the scale. Rotating about the model origin (the mean shape's
            centroid) keeps rotation and translation decoupled, and a local
            increment never meets the Euler singularity of absolute angles.
        """
        delta = as_array("delta", delta, (7,))
        return SimilarityTransform(self.rotation * Rotation.from_quat(euler_quaternions(delta[:3])),
                                   self.translation + delta[3:6], self.scale + delta[6])


def register_similarity(source, target, *, with_scale: bool = True) -> SimilarityTransform:
    """Least-squares similarity mapping ``source`` points onto ``target`` (Umeyama 1991).

    Minimises ``sum_i || s R source_i + t - target_i ||^2`` in closed form.

    Parameters
    ----------
    source : (N, 3) float, mm
        Points in the model frame (e.g. the mean model's landmarks).
    target : (N, 3) float, mm
        Corresponding world points (e.g. triangulated landmarks).
    with_scale : bool
        Estimate the scale; if False, ``s = 1`` (rigid registration).

    Returns
    -------
    SimilarityTransform

    Raises
    ------
    ValueError
        If fewer than 3 pairs are given or the source points are collinear.
    """
    source = as_array("source", source, (None, 3))
    target = as_array("target", target, (len(source), 3))
    if len(source) < 3:
        raise ValueError(f"source: expected at least 3 point pairs, got {len(source)}")
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - mean_source, target - mean_target
    # Without BLAS or LAPACK: the same bits on every machine (femtrack_core.reproducible).
    covariance = np.einsum("ni,nj->ij", centred_target, centred_source) / len(source)
    u, singular, vt = svd3(covariance)
    if singular[1] < 1e-9 * max(singular[0], 1e-300):
        raise ValueError("source: expected at least 3 non-collinear points, got collinear ones")
    reflection = np.ones(3)
    if det3(u) * det3(vt) < 0:
        reflection[2] = -1.0
    rotation_matrix = np.einsum("ik,k,kj->ij", u, reflection, vt)
    variance = np.mean(np.sum(centred_source ** 2, axis=1))
    scale = float(np.sum(singular * reflection) / variance) if with_scale else 1.0
    translation = mean_target - scale * rotate(rotation_matrix, mean_source[None])[0]
    return SimilarityTransform(Rotation.from_matrix(rotation_matrix), translation, scale)


def refine_similarity_l1(source, target, initial: SimilarityTransform, *, with_scale: bool = True,
                         ray_source=None, ray_origins=None, ray_directions=None) -> SimilarityTransform:
    """Refine a similarity on the paper's Eq. 3: the *sum of distances* (not squared).

    Starting from ``initial`` (usually :func:`register_similarity`), minimises
    ``sum_i || s R source_i + t - target_i ||`` with Nelder--Mead over a local
    increment (a rotation after ``initial``'s, a translation and a scale step). The sum of distances is
    less sensitive than least squares to one badly clicked landmark.
    ``with_scale=False`` keeps ``initial``'s scale.

    ``ray_source`` (M, 3) points with ``ray_origins`` and unit ``ray_directions``
    (M, 3) add the distance of each moved point to its ray (a landmark seen in
    one view only: its 3D position is only known to lie on that ray).
    """
    from scipy.optimize import minimize

    source = as_array("source", source, (None, 3))
    target = as_array("target", target, (len(source), 3))
    ray_source = np.zeros((0, 3)) if ray_source is None else as_array("ray_source", ray_source, (None, 3))
    ray_origins = np.zeros((0, 3)) if ray_origins is None else as_array("ray_origins", ray_origins,
                                                                         (len(ray_source), 3))
    ray_directions = np.zeros((0, 3)) if ray_directions is None else as_array("ray_directions", ray_directions,
                                                                               (len(ray_source), 3))

    n_parameters = 7 if with_scale else 6
    initial_matrix = initial.rotation.as_matrix()

    def increment(delta):
        # The rotation as the vector part of an unnormalised quaternion (w = 1; ~half-angle radians per
        # degree): no trigonometry, so ~1500 evaluations per fit cost ~0.1 s, with the same bits on every machine.
        delta = np.append(delta, [0.0] * (7 - n_parameters))
        vector = delta[:3] * (np.pi / 360.0)
        quaternion = np.append(vector, 1.0) / np.sqrt(1.0 + np.einsum("i,i->", vector, vector))  # einsum: no BLAS
        return quaternion, initial.translation + delta[3:6], initial.scale + delta[6]

    def cost(delta):
        quaternion, translation, scale = increment(delta)
        if scale <= 0:
            return np.inf
        matrix = np.einsum("ij,jk->ik", initial_matrix, _quaternion_matrix(quaternion))
        total = float(np.sum(np.linalg.norm(scale * rotate(matrix, source) + translation - target, axis=1)))
        if len(ray_source):
            offset = scale * rotate(matrix, ray_source) + translation - ray_origins
            along = np.einsum("ij,ij->i", offset, ray_directions)
            total += float(np.sum(np.linalg.norm(offset - along[:, None] * ray_directions, axis=1)))
        return total

    simplex = np.vstack([np.zeros(n_parameters), np.diag([1, 1, 1, 1, 1, 1, 0.01][:n_parameters])])
    result = minimize(cost, np.zeros(n_parameters), method="Nelder-Mead",
                      options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000, "initial_simplex": simplex})
    quaternion, translation, scale = increment(result.x)
    return SimilarityTransform(initial.rotation * Rotation.from_quat(quaternion), translation, scale)
