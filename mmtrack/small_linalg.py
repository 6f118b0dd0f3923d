"""Small symmetric positive definite systems, solved in compiled code.

The hot path solves systems of 3 to 40 unknowns (a marker's 3x3 information,
a pose's 6x6, a blob fit's 12x12, a gate's innovation covariance) many times a
frame. numba's LAPACK calls (``np.linalg.solve``, ``inv``), with their
allocations, workspace queries and checks, cost ~8 us each on such sizes; the
Cholesky loop below costs ~1 us. Written by hand for that reason only: every
caller falls back to LAPACK where the matrix is not positive definite.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def cholesky(A: np.ndarray) -> tuple[np.ndarray, bool]:
    """Lower-triangular L with L L^T = A, and whether A was positive definite."""
    L = np.zeros(A.shape)
    return L, cholesky_into(A, L)


@numba.njit(cache=True, nogil=True)
def cholesky_into(A: np.ndarray, L: np.ndarray) -> bool:
    """:func:`cholesky` into L's lower triangle (its upper one is not touched: zero it once); whether A was positive
    definite. For a loop that factors a system of one size again and again without allocating."""
    n = A.shape[0]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    return True


@numba.njit(cache=True, nogil=True)
def cholesky_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with L L^T x = b (forward, then back substitution)."""
    x = np.empty(L.shape[0])
    cholesky_solve_into(L, b, np.empty(L.shape[0]), x)
    return x


@numba.njit(cache=True, nogil=True)
def cholesky_solve_into(L: np.ndarray, b: np.ndarray, y: np.ndarray, x: np.ndarray) -> None:
    """:func:`cholesky_solve` into x, with y the forward substitution's workspace."""
    n = L.shape[0]
    for i in range(n):
        v = b[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = y[i]
        for k in range(i + 1, n):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]


@numba.njit(cache=True, nogil=True)
def spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A^-1 b for a symmetric A expected positive definite; LAPACK's general solve where it is not."""
    L, positive = cholesky(A)
    if positive:
        return cholesky_solve(L, b)
    return np.linalg.solve(A, b)


@numba.njit(cache=True, nogil=True)
def spd_inverse(A: np.ndarray) -> np.ndarray:
    """A^-1 for a symmetric A expected positive definite; LAPACK's general inverse where it is not."""
    L, positive = cholesky(A)
    if not positive:
        return np.ascontiguousarray(np.linalg.inv(A))
    return cholesky_inverse(L)


@numba.njit(cache=True, nogil=True)
def cholesky_inverse(L: np.ndarray) -> np.ndarray:
    """(L L^T)^-1, column by column."""
    return cholesky_inverse_columns(L, L.shape[0])


@numba.njit(cache=True, nogil=True)
def cholesky_inverse_columns(L: np.ndarray, count: int) -> np.ndarray:
    """The first ``count`` columns of (L L^T)^-1, (n, count): where only some of the inverse is wanted."""
    # cholesky_solve of each unit vector, written out so that no column allocates its two vectors (24 of a
    # blob fit's 12x12, half the inverse's time); the same operations in the same order
    n = L.shape[0]
    inverse = np.empty((n, count))
    y = np.empty(n)
    for a in range(count):
        for i in range(n):
            v = 1.0 if i == a else 0.0
            for k in range(i):
                v -= L[i, k] * y[k]
            y[i] = v / L[i, i]
        for i in range(n - 1, -1, -1):
            v = y[i]
            for k in range(i + 1, n):
                v -= L[k, i] * inverse[k, a]
            inverse[i, a] = v / L[i, i]
    return inverse


@numba.njit(cache=True, nogil=True)
def sandwich(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``A C A^T`` for an (n, k) A and a symmetric (k, k) C: the upper triangle summed, the lower its mirror.

    numba's ``@`` is a BLAS call for each product, whose fixed cost (~1.5k instructions) is several times the
    arithmetic of a gate's 16x6 or a pose's 6x6; and the result is exactly symmetric, as a covariance is.
    """
    n, k = A.shape
    AC = np.empty((n, k))
    for i in range(n):
        for b in range(k):
            v = 0.0
            for a in range(k):
                v += A[i, a] * C[a, b]
            AC[i, b] = v
    out = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            v = 0.0
            for b in range(k):
                v += AC[i, b] * A[j, b]
            out[i, j] = v
            out[j, i] = v
    return out
