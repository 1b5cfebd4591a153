"""Calibrated X-ray view geometry: projection, back-projection, triangulation.

Conventions
-----------
* Lengths are millimetres inside the core (metres only on ROS topics).
* A pixel is addressed as ``(u, v)``: ``u`` runs along image columns, ``v``
  along rows, and integer values are pixel *centres*. An image array is indexed
  ``image[row, col] = image[v, u]``. The helpers :func:`pixels_to_rowcol` and
  :func:`rowcol_to_pixels` convert between the two orders.
* An X-ray view is a point source and a planar detector. The detector point of
  pixel ``(u, v)`` is ``detector_origin + u * du * e_u + v * dv * e_v`` where
  ``(du, dv)`` is the pixel spacing and ``e_u, e_v`` the detector's in-plane unit
  axes. This is exactly a pinhole camera with centre at the source, so every view
  also has a 3x4 projection matrix ``P`` and a pinhole ``K, R, t`` form
  (``x ~ K (R X + t)``); the third homogeneous coordinate of ``P @ [X, 1]`` is
  positive for points on the detector side of the source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from femtrack_core._checks import as_array, positive
from femtrack_core.reproducible import inverse3

_PARALLEL_TOLERANCE = 1e-12


@dataclass(frozen=True)
class Rays:
    """A batch of rays ``origin + lambda * direction``.

    Attributes
    ----------
    origins : (N, 3) float, mm
        Start point of each ray (for back-projected pixels: the X-ray source).
    directions : (N, 3) float, unit
        Unit direction of each ray, towards the detector.
    """

    origins: np.ndarray
    directions: np.ndarray

    def __post_init__(self):
        origins = as_array("origins", self.origins, (None, 3))
        directions = as_array("directions", self.directions, (len(origins), 3))
        norms = np.linalg.norm(directions, axis=1)
        if np.any(norms < 1e-12):
            raise ValueError("directions: expected non-zero vectors, got a zero-length direction")
        object.__setattr__(self, "origins", origins)
        object.__setattr__(self, "directions", directions / norms[:, None])

    def __len__(self) -> int:
        return len(self.origins)

    def point_at(self, distance) -> np.ndarray:
        """Points at ``distance`` (mm, (N,) or scalar) along each ray, (N, 3)."""
        return self.origins + np.asarray(distance, dtype=float).reshape(-1, 1) * self.directions

    def distance_to(self, points) -> np.ndarray:
        """Perpendicular distance of ``points`` (N, 3) from their ray, (N,) mm."""
        points = as_array("points", points, (len(self), 3))
        offset = points - self.origins
        along = np.einsum("ij,ij->i", offset, self.directions)
        return np.linalg.norm(offset - along[:, None] * self.directions, axis=1)


@dataclass(frozen=True)
class XRayView:
    """One calibrated X-ray view: a point source and a planar detector.

    Build with :meth:`from_detector`, :meth:`from_projection_matrix` or
    :meth:`from_pinhole`; read with :meth:`as_projection_matrix` and
    :meth:`as_pinhole`.

    Attributes
    ----------
    source : (3,) float, mm
        X-ray focal spot in the world frame.
    detector_origin : (3,) float, mm
        World position of the centre of pixel ``(u, v) = (0, 0)``.
    detector_u, detector_v : (3,) float, unit
        Detector axes along increasing ``u`` (columns) and ``v`` (rows).
    pixel_spacing : (2,) float, mm
        ``(du, dv)``: pixel pitch along ``u`` and ``v``.
    image_size : (2,) int
        ``(width, height)`` in pixels, i.e. ``(n_cols, n_rows)``.
    """

    source: np.ndarray
    detector_origin: np.ndarray
    detector_u: np.ndarray
    detector_v: np.ndarray
    pixel_spacing: np.ndarray
    image_size: tuple

    def __post_init__(self):
        source = as_array("source", self.source, (3,))
        origin = as_array("detector_origin", self.detector_origin, (3,))
        axis_u = as_array("detector_u", self.detector_u, (3,))
        axis_v = as_array("detector_v", self.detector_v, (3,))
        spacing = as_array("pixel_spacing", self.pixel_spacing, (2,))
        size = as_array("image_size", self.image_size, (2,))
        if np.any(spacing <= 0):
            raise ValueError(f"pixel_spacing: expected values > 0, got {spacing.tolist()}")
        if np.any(size < 1) or np.any(size != np.round(size)):
            raise ValueError(f"image_size: expected two integers >= 1, got {size.tolist()}")
        for name, axis in (("detector_u", axis_u), ("detector_v", axis_v)):
            if abs(np.linalg.norm(axis) - 1.0) > 1e-6:
                raise ValueError(f"{name}: expected a unit vector, got norm {np.linalg.norm(axis):.6g}")
        normal = np.cross(axis_u, axis_v)
        if np.linalg.norm(normal) < 1e-6:
            raise ValueError("detector_u, detector_v: expected non-parallel axes, got parallel ones")
        # The source must not lie in the detector plane: rays would be parallel to it.
        height = abs(np.dot(source - origin, normal / np.linalg.norm(normal)))
        if height < 1e-6:
            raise ValueError("source: expected a point off the detector plane, got one on it")
        object.__setattr__(self, "source", source)
        object.__setattr__(self, "detector_origin", origin)
        object.__setattr__(self, "detector_u", axis_u)
        object.__setattr__(self, "detector_v", axis_v)
        object.__setattr__(self, "pixel_spacing", spacing)
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        # M^-1, which every projection uses: computed once (the fields are not changed after construction).
        inverse = inverse3(self._frame())
        inverse.setflags(write=False)
        object.__setattr__(self, "_inverse_frame", inverse)

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_detector(cls, source, detector_origin, detector_u, detector_v,
                      pixel_spacing, image_size) -> "XRayView":
        """Build from source and detector geometry (axes are normalised here)."""
        axis_u = as_array("detector_u", detector_u, (3,))
        axis_v = as_array("detector_v", detector_v, (3,))
        for name, axis in (("detector_u", axis_u), ("detector_v", axis_v)):
            if np.linalg.norm(axis) < 1e-12:
                raise ValueError(f"{name}: expected a non-zero vector, got {axis.tolist()}")
        spacing = np.broadcast_to(np.asarray(pixel_spacing, dtype=float), (2,))
        return cls(source, detector_origin, axis_u / np.linalg.norm(axis_u),
                   axis_v / np.linalg.norm(axis_v), spacing, tuple(image_size))

    @classmethod
    def from_source_and_centre(cls, source, detector_centre, up, pixel_spacing,
                               image_size) -> "XRayView":
        """Build a view whose detector is perpendicular to the central ray.

        Parameters
        ----------
        source : (3,) float, mm
            X-ray focal spot.
        detector_centre : (3,) float, mm
            Point where the central ray meets the detector (image centre).
        up : (3,) float
            A world direction that should point *up* in the image, i.e. towards
            decreasing ``v`` (smaller row index).
        pixel_spacing : float or (2,) float, mm
            Pixel pitch ``(du, dv)``.
        image_size : (2,) int
            ``(width, height)`` in pixels.
        """
        source = as_array("source", source, (3,))
        centre = as_array("detector_centre", detector_centre, (3,))
        up = as_array("up", up, (3,))
        axis = centre - source
        if np.linalg.norm(axis) < 1e-9:
            raise ValueError("detector_centre: expected a point away from the source, got the source")
        axis /= np.linalg.norm(axis)
        down = -(up - np.dot(up, axis) * axis)
        if np.linalg.norm(down) < 1e-9:
            raise ValueError("up: expected a direction not parallel to the central ray, got a parallel one")
        axis_v = down / np.linalg.norm(down)
        # e_u x e_v = beam direction: a right-handed detector seen from the source.
        axis_u = np.cross(axis_v, axis)
        spacing = np.broadcast_to(np.asarray(pixel_spacing, dtype=float), (2,))
        width, height = image_size
        origin = centre - (width - 1) / 2 * spacing[0] * axis_u - (height - 1) / 2 * spacing[1] * axis_v
        return cls(source, origin, axis_u, axis_v, spacing, (width, height))

    @classmethod
    def from_projection_matrix(cls, projection, image_size, pixel_spacing_u=1.0) -> "XRayView":
        """Build from a 3x4 projection matrix ``x ~ P [X, 1]``.

        A projection matrix fixes the rays but not where the detector lies along
        them; ``pixel_spacing_u`` (the physical pitch along ``u``) fixes that
        scale. The pitch along ``v`` and any skew follow from ``P``.

        Parameters
        ----------
        projection : (3, 4) float
            Projection matrix mapping world mm to pixels ``(u, v)``.
        image_size : (2,) int
            ``(width, height)``.
        pixel_spacing_u : float, mm
            Detector pitch along ``u``.
        """
        projection = as_array("projection", projection, (3, 4))
        spacing_u = positive("pixel_spacing_u", pixel_spacing_u)
        left = projection[:, :3]
        if abs(np.linalg.det(left)) <= 1e-12 * np.linalg.norm(left) ** 3:
            raise ValueError("projection: expected an invertible left 3x3 block, got a singular one")
        # P is defined up to scale; take the sign whose left block has det > 0
        # (x ~ K [R | t] with a positive-diagonal K), so that w > 0 in front.
        if np.linalg.det(left) < 0:
            projection, left = -projection, -left
        source = -np.linalg.solve(left, projection[:, 3])
        # [u, v, 1] ~ M^-1 (X - S) with M = [du e_u, dv e_v, D0 - S]; the scale
        # of M is fixed by the physical pitch along u.
        frame = np.linalg.inv(left)
        frame *= spacing_u / np.linalg.norm(frame[:, 0])
        axis_u, axis_v = frame[:, 0], frame[:, 1]
        spacing_v = np.linalg.norm(axis_v)
        return cls(source, source + frame[:, 2], axis_u / spacing_u, axis_v / spacing_v,
                   (spacing_u, spacing_v), tuple(image_size))

    @classmethod
    def from_pinhole(cls, intrinsic, rotation, translation, image_size,
                     pixel_spacing_u=1.0) -> "XRayView":
        """Build from a pinhole model ``x ~ K (R X + t)`` (world mm to pixels).

        Parameters
        ----------
        intrinsic : (3, 3) float
            Upper-triangular camera matrix ``K`` in pixels.
        rotation : (3, 3) float
            World-to-camera rotation ``R``.
        translation : (3,) float, mm
            World-to-camera translation ``t``.
        image_size : (2,) int
            ``(width, height)``.
        pixel_spacing_u : float, mm
            Detector pitch along ``u`` (sets the source-to-detector distance
            ``K[0, 0] * pixel_spacing_u``).
        """
        intrinsic = as_array("intrinsic", intrinsic, (3, 3))
        rotation = as_array("rotation", rotation, (3, 3))
        translation = as_array("translation", translation, (3,))
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
            raise ValueError("rotation: expected a proper rotation matrix (R R^T = I, det +1)")
        return cls.from_projection_matrix(intrinsic @ np.column_stack([rotation, translation]),
                                          image_size, pixel_spacing_u)

    # ------------------------------------------------------------------ readers
    def _frame(self) -> np.ndarray:
        """``M = [du e_u, dv e_v, D0 - S]``: pixel ``[u, v, 1]`` to ray vector."""
        return np.column_stack([self.pixel_spacing[0] * self.detector_u,
                                self.pixel_spacing[1] * self.detector_v,
                                self.detector_origin - self.source])

    def as_projection_matrix(self) -> np.ndarray:
        """The (3, 4) projection matrix ``P`` with ``[u w, v w, w] = P [X, 1]``.

        ``w > 0`` for points on the detector side of the source; ``w = 1`` on
        the detector plane itself.
        """
        inverse = self._inverse_frame
        return np.column_stack([inverse, -np.einsum("ij,j->i", inverse, self.source)])

    def as_pinhole(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pinhole form ``(K, R, t)`` with ``x ~ K (R X + t)``.

        ``K`` is upper triangular with a positive diagonal and ``K[2, 2] = 1``;
        ``R`` is a proper rotation (camera z along the beam).
        """
        projection = self.as_projection_matrix()
        intrinsic, rotation = scipy.linalg.rq(projection[:, :3])
        signs = np.sign(np.diag(intrinsic))
        intrinsic, rotation = intrinsic * signs, signs[:, None] * rotation
        scale = intrinsic[2, 2]
        translation = np.linalg.solve(intrinsic, projection[:, 3])
        return intrinsic / scale, rotation, translation

    @property
    def normal(self) -> np.ndarray:
        """Unit detector normal ``e_u x e_v``, (3,)."""
        normal = np.cross(self.detector_u, self.detector_v)
        return normal / np.linalg.norm(normal)

    @property
    def source_to_detector_distance(self) -> float:
        """Perpendicular distance from the source to the detector plane, mm."""
        return float(abs(np.dot(self.detector_origin - self.source, self.normal)))

    # --------------------------------------------------------------- operations
    def project(self, points) -> np.ndarray:
        """Project world points to pixels.

        Parameters
        ----------
        points : (N, 3) float, mm
            World points; all must lie in front of the source.

        Returns
        -------
        pixels : (N, 2) float
            ``(u, v)`` coordinates (not rounded, not clipped to the image).

        Raises
        ------
        ValueError
            If a point lies on or behind the source plane.
        """
        points = as_array("points", points, (None, 3))
        # Without BLAS (femtrack_core.reproducible): the same pixels on every machine.
        homogeneous = np.einsum("ij,nj->ni", self._inverse_frame, points - self.source)
        depth = homogeneous[:, 2]
        if np.any(depth <= 1e-12):
            raise ValueError(f"points: expected points in front of the source, got "
                             f"{int(np.count_nonzero(depth <= 1e-12))} on or behind it")
        return homogeneous[:, :2] / depth[:, None]

    def in_front(self, points) -> np.ndarray:
        """Mask (N,) of world points (N, 3) mm on the detector side of the source."""
        points = as_array("points", points, (None, 3))
        return np.einsum("j,nj->n", self._inverse_frame[2], points - self.source) > 1e-12

    def pixels_to_world(self, pixels) -> np.ndarray:
        """Detector-plane points of pixels ``(u, v)`` (N, 2), returned (N, 3) mm."""
        pixels = as_array("pixels", pixels, (None, 2))
        return (self.detector_origin + pixels[:, :1] * self.pixel_spacing[0] * self.detector_u
                + pixels[:, 1:] * self.pixel_spacing[1] * self.detector_v)

    def back_project(self, pixels) -> Rays:
        """Rays from the source through pixels ``(u, v)`` (N, 2)."""
        targets = self.pixels_to_world(pixels)
        return Rays(np.broadcast_to(self.source, targets.shape).copy(), targets - self.source)

    def contains(self, pixels, margin: float = 0.0) -> np.ndarray:
        """Mask (N,) of pixels ``(u, v)`` inside the image, ``margin`` px from its edge."""
        pixels = as_array("pixels", pixels, (None, 2))
        width, height = self.image_size
        return ((pixels[:, 0] >= -0.5 + margin) & (pixels[:, 0] <= width - 0.5 - margin)
                & (pixels[:, 1] >= -0.5 + margin) & (pixels[:, 1] <= height - 0.5 - margin))

    def transformed(self, rotation, centre=(0.0, 0.0, 0.0), translation=(0.0, 0.0, 0.0)) -> "XRayView":
        """This view moved rigidly: ``x -> centre + rotation (x - centre) + translation``.

        Parameters
        ----------
        rotation : (3, 3) float
        centre : (3,) float, mm
            Fixed point of the rotation.
        translation : (3,) float, mm
            Applied after the rotation.
        """
        rotation = as_array("rotation", rotation, (3, 3))
        centre = as_array("centre", centre, (3,))
        translation = as_array("translation", translation, (3,))
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
            raise ValueError("rotation: expected a proper rotation matrix (R R^T = I, det +1)")

        def move(point):
            return centre + rotation @ (point - centre) + translation

        return XRayView(move(self.source), move(self.detector_origin), rotation @ self.detector_u,
                        rotation @ self.detector_v, self.pixel_spacing, self.image_size)


def triangulate(rays_a: Rays, rays_b: Rays) -> tuple[np.ndarray, np.ndarray]:
    """Midpoints of the common perpendiculars of paired rays (paper Fig. 1).

    Parameters
    ----------
    rays_a, rays_b : Rays
        N rays each; ray ``i`` of ``rays_a`` pairs with ray ``i`` of ``rays_b``.

    Returns
    -------
    points : (N, 3) float, mm
        Midpoint of the shortest segment joining each pair of rays.
    gaps : (N,) float, mm
        Length of that segment (0 when the rays intersect): a check of the
        clicks' consistency.

    Raises
    ------
    ValueError
        If the two batches differ in length or a pair of rays is parallel.
    """
    if not isinstance(rays_a, Rays) or not isinstance(rays_b, Rays):
        raise ValueError("rays_a, rays_b: expected Rays, got "
                         f"{type(rays_a).__name__} and {type(rays_b).__name__}")
    if len(rays_a) != len(rays_b):
        raise ValueError(f"rays_b: expected {len(rays_a)} rays to pair with rays_a, got {len(rays_b)}")
    d1, d2 = rays_a.directions, rays_b.directions
    w0 = rays_a.origins - rays_b.origins
    b = np.einsum("ij,ij->i", d1, d2)
    d = np.einsum("ij,ij->i", d1, w0)
    e = np.einsum("ij,ij->i", d2, w0)
    denominator = 1.0 - b * b  # unit directions: a = c = 1
    parallel = denominator < _PARALLEL_TOLERANCE
    if np.any(parallel):
        raise ValueError(f"rays_a, rays_b: expected non-parallel ray pairs, got "
                         f"{int(np.count_nonzero(parallel))} parallel pair(s), first at index "
                         f"{int(np.flatnonzero(parallel)[0])}")
    s = (b * e - d) / denominator
    t = (e - b * d) / denominator
    closest_a = rays_a.point_at(s)
    closest_b = rays_b.point_at(t)
    return (closest_a + closest_b) / 2.0, np.linalg.norm(closest_a - closest_b, axis=1)


def pixels_to_rowcol(pixels) -> np.ndarray:
    """Convert pixel ``(u, v)`` (N, 2) to array ``(row, col)`` (N, 2)."""
    return as_array("pixels", pixels, (None, 2))[:, ::-1].copy()


def rowcol_to_pixels(rowcol) -> np.ndarray:
    """Convert array ``(row, col)`` (N, 2) to pixel ``(u, v)`` (N, 2)."""
    return as_array("rowcol", rowcol, (None, 2))[:, ::-1].copy()
