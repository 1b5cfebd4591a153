"""Arithmetic that gives the same bits on every CPU and with any thread count.

Why: NumPy hands matrix products (``@``, ``dot``, ``tensordot``) and
``linalg`` (``inv``, ``solve``, ``svd``, ``det``) to OpenBLAS, which picks its
kernels for the CPU at start-up (Haswell, SkylakeX, Zen, ...: other vector
widths, fused multiply-adds, other summation orders) and splits some of them
over threads, so the same product of the same numbers differs in the last bits
between machines, or with ``OPENBLAS_NUM_THREADS``. glibc's ``sin``, ``cos``
and ``exp`` have FMA variants picked per CPU, and NumPy's ``exp`` has AVX-512
and AVX2 variants: they differ in the last bit too. A genetic algorithm turns
a last-bit difference into another track (paper mode's poses differed by up
to 8.4 mm between two machines for the same seed).

What does not vary: element-wise NumPy arithmetic (``+ - * /``, ``sqrt``,
``rint``, ``ldexp``), NumPy's own reductions and ``einsum`` (the same loops in
the same order on every x86-64 CPU; ``einsum`` without ``optimize`` never calls
BLAS), Python floats, and the Numba kernels (no fast-math: LLVM neither fuses
nor reorders floating-point operations). Paper mode's path (the pose,
the shape fit, the landmark registration and the geometry they use) is written
with those only; this module supplies what they lack:

* :func:`sin_cos_degrees` and :func:`exp` by fixed polynomials (within 2e-16
  and 1 ulp of the exact values);
* :func:`svd3`, the SVD of a 3 x 3 matrix by one-sided Jacobi rotations, and
  :func:`det3`;
* :func:`solve_spd`, a symmetric positive definite solve by Cholesky.

``python -m femtrack_ros.benchmarks.reproducibility`` runs a paper-mode track
in subprocesses with other OpenBLAS kernels, NumPy and glibc CPU features,
Numba CPU targets and thread counts and compares the poses bit for bit
(``tests/test_reproducibility.py``: the variants that need no compilation).
"""

from __future__ import annotations

import math

import numpy as np

from femtrack_core._checks import as_array

#: Taylor coefficients (correctly rounded) of sin (odd terms x^1..x^17) and cos (x^0..x^18):
#: on |x| <= pi/4 the first omitted term is below 1e-19.
_SIN = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(9))
_COS = tuple((-1) ** k / math.factorial(2 * k) for k in range(10))
#: exp(r) on |r| <= ln(2) / 2: terms up to r^16 (the first omitted one is below 1e-19).
_EXP = tuple(1.0 / math.factorial(k) for k in range(17))
#: ln 2 split so that k * _LN2_HIGH is exact for |k| < 2^11 (Cody and Waite).
_LN2_HIGH = 6.93147180369123816490e-01
_LN2_LOW = 1.90821492927058770002e-10


def _horner(x, coefficients):
    value = np.full_like(x, coefficients[-1])
    for coefficient in coefficients[-2::-1]:
        value = value * x + coefficient
    return value


def sin_cos_degrees(angles) -> tuple[np.ndarray, np.ndarray]:
    """Sine and cosine of angles in degrees, the same bits on every machine.

    Parameters
    ----------
    angles : array_like, deg
        Any shape; finite.

    Returns
    -------
    sin, cos : ndarray
        Same shape as ``angles``; within 2e-16 of the exact values (exact at
        multiples of 90 deg).
    """
    angles = np.asarray(angles, dtype=float)
    if not np.all(np.isfinite(angles)):
        raise ValueError("angles: expected finite values, got NaN or infinity")
    # Reduce to [-45, 45] deg in degrees, then to radians.
    turns = np.rint(angles / 90.0)
    x = (angles - 90.0 * turns) * (math.pi / 180.0)
    x2 = x * x
    sine = x * _horner(x2, _SIN)
    cosine = _horner(x2, _COS)
    quadrant = np.mod(turns, 4.0).astype(np.int64)
    # sin(x + q 90 deg), cos(x + q 90 deg) for q = 0, 1, 2, 3.
    sines = np.choose(quadrant, (sine, cosine, -sine, -cosine))
    cosines = np.choose(quadrant, (cosine, -sine, -cosine, sine))
    return sines, cosines


def exp(values) -> np.ndarray:
    """``e ** values``, the same bits on every machine (within 1 ulp of the exact value).

    Parameters
    ----------
    values : array_like
        Any shape; finite and below 709 (no overflow).
    """
    values = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(values)) or np.any(values >= 709.0):
        raise ValueError("values: expected finite values below 709, got "
                         f"{values[~(np.isfinite(values) & (values < 709.0))].ravel()[:3].tolist()}")
    # exp(x) = 2^k exp(r), x = k ln 2 + r; exp(-746) already rounds to 0.
    values = np.maximum(values, -746.0)
    k = np.rint(values / math.log(2.0))
    r = (values - k * _LN2_HIGH) - k * _LN2_LOW
    return np.ldexp(_horner(r, _EXP), k.astype(np.int64))


def det3(matrix) -> float:
    """Determinant of a 3 x 3 matrix (cofactor expansion, fixed order)."""
    (a, b, c), (d, e, f), (g, h, i) = as_array("matrix", matrix, (3, 3)).tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def inverse3(matrix) -> np.ndarray:
    """Inverse of a 3 x 3 matrix (adjugate over the determinant), (3, 3).

    Raises
    ------
    ValueError
        If the matrix is singular.
    """
    m = as_array("matrix", matrix, (3, 3))
    cofactors = np.cross(m[[1, 2, 0]], m[[2, 0, 1]])  # row i: row (i+1) x row (i+2)
    determinant = float(np.sum(m[0] * cofactors[0]))
    if determinant == 0.0:
        raise ValueError("matrix: expected an invertible matrix, got a singular one")
    return cofactors.T / determinant


def svd3(matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``u, singular, vt`` of a 3 x 3 matrix, as :func:`numpy.linalg.svd` returns them.

    One-sided Jacobi (Hestenes): plane rotations from the right make the
    columns of ``matrix @ v`` orthogonal; their lengths are the singular
    values (descending) and their directions the columns of ``u``. Columns
    with a zero singular value are completed to an orthonormal ``u`` with
    cross products. In Python floats: the same bits on every machine.
    """
    b = [list(column) for column in as_array("matrix", matrix, (3, 3)).T.tolist()]  # columns
    v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # columns of v
    for _ in range(60):
        rotated = False
        for i, j in ((0, 1), (0, 2), (1, 2)):
            alpha = sum(x * x for x in b[i])
            beta = sum(x * x for x in b[j])
            gamma = sum(x * y for x, y in zip(b[i], b[j]))
            if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                continue
            zeta = (beta - alpha) / (2.0 * gamma)
            t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
            c = 1.0 / math.sqrt(1.0 + t * t)
            s = c * t
            for columns in (b, v):
                columns[i], columns[j] = ([c * x - s * y for x, y in zip(columns[i], columns[j])],
                                          [s * x + c * y for x, y in zip(columns[i], columns[j])])
            rotated = True
        if not rotated:
            break
    lengths = [math.sqrt(sum(x * x for x in column)) for column in b]
    order = sorted(range(3), key=lambda k: -lengths[k])
    u = [[x / lengths[k] for x in b[k]] for k in order if lengths[k] > 0.0]
    # Zero singular values (rank < 3): complete u to an orthonormal basis.
    if not u:
        u.append([1.0, 0.0, 0.0])
    if len(u) == 1:
        axis = min(range(3), key=lambda a: abs(u[0][a]))
        helper = np.cross(u[0], [1.0 if a == axis else 0.0 for a in range(3)])
        u.append((helper / math.sqrt(float(np.sum(helper * helper)))).tolist())
    if len(u) == 2:
        u.append(np.cross(u[0], u[1]).tolist())
    return np.array(u).T, np.array([lengths[k] for k in order]), np.array([v[k] for k in order])


def solve_spd(matrix, rhs) -> np.ndarray:
    """Solve ``matrix @ x = rhs`` for a symmetric positive definite (n, n) matrix (Cholesky), (n,).

    Raises
    ------
    ValueError
        If the matrix is not positive definite.
    """
    a = as_array("matrix", matrix, (None, None))
    n = len(a)
    b = as_array("rhs", rhs, (n,))
    if a.shape != (n, n):
        raise ValueError(f"matrix: expected a square matrix, got shape {a.shape}")
    lower = np.zeros((n, n))
    for j in range(n):
        pivot = a[j, j] - np.sum(lower[j, :j] * lower[j, :j])
        if not pivot > 0.0:
            raise ValueError("matrix: expected a positive definite matrix, got a non-positive pivot")
        lower[j, j] = math.sqrt(pivot)
        lower[j + 1:, j] = (a[j + 1:, j] - np.sum(lower[j + 1:, :j] * lower[j, :j], axis=1)) / lower[j, j]
    y = np.zeros(n)
    for i in range(n):
        y[i] = (b[i] - np.sum(lower[i, :i] * y[:i])) / lower[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        x[i] = (y[i] - np.sum(lower[i + 1:, i] * x[i + 1:])) / lower[i, i]
    return x
