"""Small dense linear algebra for the kernels.

For n = 2..6 a LAPACK call from numba costs more in copying and dispatch than
the arithmetic; these loops are several times faster and allocation-light.
"""

from __future__ import annotations

import numpy as np

from hydraulic_ftc._numba import jit
from hydraulic_ftc.arm import Array


@jit
def matvec(A: Array, x: Array) -> Array:
    """A @ x."""
    n, m = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += A[i, j] * x[j]
        y[i] = s
    return y


@jit
def rmatvec(A: Array, x: Array) -> Array:
    """A.T @ x."""
    n, m = A.shape
    y = np.zeros(m)
    for j in range(m):
        s = 0.0
        for i in range(n):
            s += A[i, j] * x[i]
        y[j] = s
    return y


@jit
def solve(A: Array, b: Array) -> Array:
    """x with A x = b, by Gaussian elimination with partial pivoting (A, b untouched).

    A singular matrix gives inf or nan, which the callers' finiteness checks catch.
    """
    n = b.shape[0]
    if n == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        x = np.empty(2)
        x[0] = (A[1, 1] * b[0] - A[0, 1] * b[1]) / det
        x[1] = (A[0, 0] * b[1] - A[1, 0] * b[0]) / det
        return x
    M = A.copy()
    x = b.copy()
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            x[k], x[p] = x[p], x[k]
        for i in range(k + 1, n):
            f = M[i, k] / M[k, k]
            for j in range(k, n):
                M[i, j] -= f * M[k, j]
            x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        s = x[k]
        for j in range(k + 1, n):
            s -= M[k, j] * x[j]
        x[k] = s / M[k, k]
    return x


@jit
def solve_transposed(A: Array, b: Array) -> Array:
    """x with A.T x = b."""
    return solve(A.T.copy(), b)
