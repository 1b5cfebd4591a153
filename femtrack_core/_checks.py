"""Argument checks shared by the public functions of :mod:`femtrack_core`.

Every public function validates its inputs at the boundary and raises a
``ValueError`` that names the argument, what was expected and what it got, so
that a bad calibration or a NaN never propagates silently into a pose.
"""

from __future__ import annotations

import numpy as np


def as_array(name: str, value, shape: tuple, *, dtype=float, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a finite array of the given shape (``finite=False``: NaN and infinities allowed).

    Parameters
    ----------
    name : str
        Argument name used in the error message.
    value : array_like
        The value to check.
    shape : tuple of (int or None)
        Expected shape; ``None`` matches any length along that axis.
    dtype : numpy dtype, optional
        Dtype of the returned array.

    Returns
    -------
    array : ndarray
        A (possibly new) array of ``dtype``.

    Raises
    ------
    ValueError
        If the shape does not match or any entry is NaN or infinite.
    """
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected a numeric array of shape {_shape_text(shape)}, "
                         f"got {type(value).__name__} ({error})") from None
    if array.ndim != len(shape) or any(
            want is not None and want != got for want, got in zip(shape, array.shape)):
        raise ValueError(f"{name}: expected shape {_shape_text(shape)}, got {array.shape}")
    if finite and array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise ValueError(f"{name}: expected finite values, got {bad} NaN or infinite entries")
    return array


def as_image(name: str, image, *, finite: bool = True) -> np.ndarray:
    """Return ``image`` as a non-empty (H, W) real array (no copy); with ``finite``, NaN and infinities refused."""
    array = np.asarray(image)
    if array.ndim != 2 or array.size == 0:
        raise ValueError(f"{name}: expected a non-empty (H, W) array, got shape {array.shape}")
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a real numeric array, got dtype {array.dtype}")
    if finite and array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite values, got {int(np.count_nonzero(~np.isfinite(array)))} "
                         "NaN or infinite pixels")
    return array


def as_mask(name: str, mask, shape) -> np.ndarray:
    """Return ``mask`` as a bool array after checking that its shape is ``shape`` (an image's)."""
    mask = np.asarray(mask)
    if mask.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)} (the image's), got {mask.shape}")
    return mask.astype(bool)


def as_faces(name: str, faces, n_vertices: int) -> np.ndarray:
    """``faces`` as (F, 3) int64 triangles indexing ``n_vertices`` vertices (F >= 1), else ValueError naming ``name``."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"{name}: expected shape (F, 3) with F >= 1, got {faces.shape}")
    if faces.dtype.kind not in "iu":
        raise ValueError(f"{name}: expected integer vertex indices, got dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"{name}: expected indices in [0, {n_vertices}), got range [{faces.min()}, {faces.max()}]")
    return faces.astype(np.int64)


def positive(name: str, value: float) -> float:
    """Return ``value`` as a float after checking that it is finite and > 0."""
    number = float(value)
    if not np.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return number


def positive_int(name: str, value: int) -> int:
    """Return ``value`` as an int after checking that it is an integer >= 1."""
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join("N" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
