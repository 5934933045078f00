"""Small dense linear algebra shared by the engine, the drivers and the methods.

Symmetric positive definite systems are solved by Cholesky (never an explicit inverse on a
hot path); covariances and information matrices are symmetrized after every product that
should keep them symmetric.
"""
from __future__ import annotations

import numpy as np


def sym(A):
    """½(A + Aᵀ) (of each matrix of a stack: the last two axes)."""
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def spd_solve(M, B):
    """M⁻¹B for a symmetric positive definite M by Cholesky (LinAlgError otherwise)."""
    from scipy.linalg import cho_factor, cho_solve   # here: `idbench list` needs no scipy
    return cho_solve(cho_factor(M), B)


def spd_inverse(M):
    """M⁻¹ of a symmetric positive definite M by Cholesky, symmetrized (LinAlgError if M is
    not positive definite)."""
    return sym(spd_solve(M, np.eye(M.shape[0])))


def positive_definite(M):
    """Whether the Cholesky factorization of M succeeds (a finite, positive definite M)."""
    if not np.all(np.isfinite(M)):
        return False
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return False
    return True
