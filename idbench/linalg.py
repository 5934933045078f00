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


# Padé [13/13] coefficients b_0 … b_13 of the exponential and the largest ‖A‖₁ for which
# the Fréchet derivative's [13/13] approximant has backward error below the unit roundoff
# (Al-Mohy & Higham 2009, "Computing the Fréchet derivative of the matrix exponential",
# SIAM J. Matrix Anal. Appl. 30(4), Table 6.1: ℓ_13 = 4.74).
_PADE13 = (64764752532480000., 32382376266240000., 7771770303897600., 1187353796428800.,
           129060195264000., 10559470521600., 670442572800., 33522128640., 1323241920.,
           40840800., 960960., 16380., 182., 1.)
_ELL13 = 4.74


def expm_frechet_many(A, E):
    """The Fréchet derivatives L(A, E_i) = d/dε expm(A + εE_i) at ε = 0 for a stack of
    directions E (p, n, n), sharing everything that depends on A alone.

    Al-Mohy & Higham's scaling-Padé-squaring algorithm (2009, Algorithm 6.4) with the
    [13/13] approximant throughout: A, E ← 2⁻ˢA, 2⁻ˢE with s = max(0, ⌈log₂(‖A‖₁/ℓ_13)⌉);
    U, V the odd and even parts of the Padé numerator, L_U, L_V their derivatives in the
    direction E (M_2 = AE + EA, M_4 = A²M_2 + M_2A², M_6 = A⁴M_2 + M_4A²); R = (V − U)⁻¹(U + V),
    L = (V − U)⁻¹(L_U + L_V + (L_U − L_V)R) by one LU factorization; then s squarings
    L ← RL + LR, R ← R². The directions are stored side by side, (n, p, n), so that every
    product with a matrix of A alone is one BLAS call for all of them (A·X: (n, n)(n, pn);
    X·A: (pn, n)(n, n)). The lower Padé degrees that ``scipy.linalg.expm_frechet`` uses
    for small ‖A‖₁ only save work; the result agrees with it to rounding.
    """
    from scipy.linalg import lu_factor, lu_solve
    A = np.asarray(A, dtype=float)
    E = np.asarray(E, dtype=float)
    p, n = E.shape[0], A.shape[0]
    if p == 0:
        return np.zeros((0, n, n))
    norm = float(np.max(np.sum(np.abs(A), axis=0))) if n else 0.0
    s = max(0, int(np.ceil(np.log2(norm / _ELL13)))) if norm > 0 else 0
    A = A * 2.0 ** -s
    X = np.ascontiguousarray(E.transpose(1, 0, 2)) * 2.0 ** -s      # X[r, i, c] = E_i[r, c]

    def left(B, Y):          # B·Y_i for every i
        return (B @ Y.reshape(n, p * n)).reshape(n, p, n)

    def right(Y, B):         # Y_i·B for every i
        return (Y.reshape(n * p, n) @ B).reshape(n, p, n)

    b = _PADE13
    ident = np.eye(n)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A2 @ A4
    M2 = left(A, X) + right(X, A)
    M4 = left(A2, M2) + right(M2, A2)
    M6 = left(A4, M2) + right(M4, A2)
    W1 = b[13] * A6 + b[11] * A4 + b[9] * A2
    W2 = b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * ident
    Z1 = b[12] * A6 + b[10] * A4 + b[8] * A2
    Z2 = b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * ident
    W = A6 @ W1 + W2
    U = A @ W
    V = A6 @ Z1 + Z2
    Lw = (left(A6, b[13] * M6 + b[11] * M4 + b[9] * M2) + right(M6, W1)
          + b[7] * M6 + b[5] * M4 + b[3] * M2)
    Lu = left(A, Lw) + right(X, W)
    Lv = (left(A6, b[12] * M6 + b[10] * M4 + b[8] * M2) + right(M6, Z1)
          + b[6] * M6 + b[4] * M4 + b[2] * M2)
    lu = lu_factor(V - U)
    R = lu_solve(lu, U + V)
    L = lu_solve(lu, (Lu + Lv + right(Lu - Lv, R)).reshape(n, p * n)).reshape(n, p, n)
    for _ in range(s):
        L = left(R, L) + right(L, R)
        R = R @ R
    return np.ascontiguousarray(L.transpose(1, 0, 2))
