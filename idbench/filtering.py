"""Filter-error kernels (docs/methods.md §3): Kalman filters in predictor form and their
sensitivities.

Compiled loops in numba (``cache=True``), same conventions as :mod:`idbench.kernels`: time
axis first, matrices time invariant within a maneuver, missing cells of z hold 0, channels
in their own positions (a missing channel's innovation and covariance rows are 0).

Two filters:

* **steady state** — P from the DARE  P = ΦPΦᵀ − ΦPHᵀR̄⁻¹HPΦᵀ + ΓwQΓwᵀ,  R̄ = HPHᵀ + R,
  K = PHᵀR̄⁻¹ (docs/methods.md §3). At a sample where only the outputs s are present the gain is
  K_s = PH_sᵀR̄_ss⁻¹ with the same steady P (per channel; P is not re-propagated);
* **time varying** — from (x̄_0, P_0), per-channel updates in Joseph form, exact likelihood
  ½Σ(e_kᵀΣ_k⁻¹e_k + ln|Σ_k|).

Each has analytic sensitivities of all p parameters at once (noise parameters too: ∂Q, ∂R
enter ∂(ΓwQΓwᵀ), ∂R̄ or ∂Σ_k, the gain and the Riccati derivative): the sensitivity states
stacked with the parameter index last (∂X̄ an n×p matrix, ∂P n×n×p), so that each step is
one product of a nominal matrix with all p sensitivities (:func:`stacked_recursion` and
:func:`steady_sensitivity_chunks` for the steady filter, :func:`tv_sensitivities` for the
exact time-varying one: ∂P_k propagated beside P_k). The count of passes is still the
paper's p + 1 per gradient; they are made together, in time chunks whose work arrays stay
in cache (bounded memory for the information matrix). The perturbation variant reuses the
filter kernels at θ + δe_i, one parameter at a time. Kernels run on a time range [k0, k1)
with their state carried in arrays; their outputs are indexed k − k0, the nominal inputs
absolutely.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .kernels import cholesky_inplace as _chol
from .kernels import covariance_predict, joseph_update
from .linalg import sym
from .smoother import Workspace
from scipy.linalg import (LinAlgError, cho_factor, cho_solve, lu_factor, lu_solve,
                          solve_discrete_are, solve_discrete_lyapunov, solve_triangular)


TINY = np.finfo(np.float64).tiny     # the smallest normal double (below: subnormal)


class FilterError(ValueError):
    """The filter cannot be computed at this θ (DARE fails, unstable filter, Σ not PD)."""


# -- small dense helpers (the Cholesky factor is the engine's, idbench.kernels) ----------


@njit(cache=True)
def _lsolve(L, n, b):
    """b ← L⁻¹ b (forward substitution) for b (n,) or the columns of b (n, k)."""
    if b.ndim == 1:
        for i in range(n):
            s = b[i]
            for k in range(i):
                s -= L[i, k] * b[k]
            b[i] = s / L[i, i]
    else:
        for c in range(b.shape[1]):
            for i in range(n):
                s = b[i, c]
                for k in range(i):
                    s -= L[i, k] * b[k, c]
                b[i, c] = s / L[i, i]


@njit(cache=True)
def _ltsolve(L, n, b):
    """b ← L⁻ᵀ b (back substitution) for the columns of b (n, k)."""
    for c in range(b.shape[1]):
        for i in range(n - 1, -1, -1):
            s = b[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * b[k, c]
            b[i, c] = s / L[i, i]


# -- steady-state filter (docs/methods.md §3, predictor form) --------------------------------------


@njit(cache=True)
def steady_filter(Phi, Gu, H, D, K, masks, pat, u, z, k0, k1, x, xbar, xhat, nu):
    """Steady-state filter on samples k0..k1-1 (docs/methods.md §3):

        ν_k = z_k − Hx̄_k − Du_k (present channels) ;  x̂_k = x̄_k + K_p ν_k ;
        x̄_{k+1} = Φx̂_k + Γu u_k

    ``K`` (patterns, n, m) holds the gain of each measurement pattern (zero columns for its
    missing channels); ``pat[k]`` < 0: nothing measured. ``x`` carries x̄_{k0} in and
    x̄_{k1} out. Writes xbar, xhat, nu at k − k0.
    """
    n = Phi.shape[0]
    m = H.shape[0]
    nu_ = u.shape[1]
    xh = np.zeros(n)
    for k in range(k0, k1):
        j = k - k0
        p = pat[k]
        for i in range(n):
            xbar[j, i] = x[i]
        if p >= 0:
            for i in range(m):
                if masks[p, i]:
                    s = z[k, i]
                    for l in range(n):
                        s -= H[i, l] * x[l]
                    for c in range(nu_):
                        s -= D[i, c] * u[k, c]
                    nu[j, i] = s
                else:
                    nu[j, i] = 0.0
            for i in range(n):
                s = x[i]
                for a in range(m):
                    s += K[p, i, a] * nu[j, a]
                xh[i] = s
        else:
            for i in range(m):
                nu[j, i] = 0.0
            for i in range(n):
                xh[i] = x[i]
        for i in range(n):
            xhat[j, i] = xh[i]
        for i in range(n):
            s = 0.0
            for l in range(n):
                s += Phi[i, l] * xh[l]
            for c in range(nu_):
                s += Gu[i, c] * u[k, c]
            x[i] = s


@njit(cache=True)
def stacked_recursion(Af, pat, force, dX, dXs):
    """The steady sensitivity filter of all p parameters at once (docs/methods.md §3), the
    sensitivity states stacked as an n×p matrix ∂X̄ (column i: ∂x̄/∂θ_i):

        ∂X̄_{k+1} = A_{f,s} ∂X̄_k + F_k,    A_{f,s} = Φ(I − K_sH_s),
        F_k = ΦK_s f_k + Φ∂K_s ν_k + ∂Φ x̂_k + ∂Γu u_k,   f_k = −∂H_s x̄_k − ∂D_s u_k

    (∂x̂_k = ∂x̄_k + ∂K ν_k + K∂ν_k with ∂ν_k = f_k − H_s∂x̄_k substituted). One n×n by n×p
    product per sample; ``force`` (n, B, p) holds F_k of the chunk, computed beforehand as
    matrix products over all samples. ``Af[pat[j]]`` is sample j's A_{f,s}. ``dX`` carries
    ∂X̄ in and out; ``dXs[:, j]`` receives ∂X̄ of sample j. Subnormal results are set to 0
    (a decaying initial-state sensitivity would otherwise pass through them slowly).
    """
    n, B, p = force.shape
    n4 = n - n % 4
    for j in range(B):
        A = Af[pat[j]]
        for r in range(n):
            for i in range(p):
                dXs[r, j, i] = dX[r, i]
        for r in range(n):
            for i in range(p):
                dX[r, i] = force[r, j, i]
            for l in range(0, n4, 4):          # four rows per sweep of dX[r]
                a0, a1, a2, a3 = A[r, l], A[r, l + 1], A[r, l + 2], A[r, l + 3]
                for i in range(p):
                    dX[r, i] += (a0 * dXs[l, j, i] + a1 * dXs[l + 1, j, i]
                                 + a2 * dXs[l + 2, j, i] + a3 * dXs[l + 3, j, i])
            for l in range(n4, n):
                a0 = A[r, l]
                for i in range(p):
                    dX[r, i] += a0 * dXs[l, j, i]
            for i in range(p):
                if abs(dX[r, i]) < TINY:
                    dX[r, i] = 0.0


@njit(cache=True)
def weigh(Rt, pat, nu, r):
    """r_k = R̄_p⁻¹ν_k with R̄_p⁻¹ embedded per pattern (``Rt``); returns ½Σ ν_kᵀr_k."""
    N, m = nu.shape
    quad = 0.0
    for k in range(N):
        p = pat[k]
        for i in range(m):
            s = 0.0
            if p >= 0:
                for a in range(m):
                    s += Rt[p, i, a] * nu[k, a]
            r[k, i] = s
            quad += 0.5 * nu[k, i] * s
    return quad


@njit(cache=True)
def whiten_pattern(W, pat, r, de, k0, eps):
    """Σ_k r_kᵀ∂ν_k over the chunk (the first gradient term, eq. 12) and, when ``eps`` has
    rows, the whitened sensitivities ε_k = W_p ∂ν_k (W_pᵀW_p = R̄_p⁻¹) for eq. 14."""
    B, m = de.shape
    store = eps.shape[0] > 0
    g = 0.0
    for j in range(B):
        k = k0 + j
        p = pat[k]
        for i in range(m):
            g += r[k, i] * de[j, i]
        if store:
            for a in range(m):
                s = 0.0
                if p >= 0:
                    for i in range(m):
                        s += W[p, a, i] * de[j, i]
                eps[j, a] = s
    return g


# -- time-varying filter (exact likelihood) -------------------------------------------------


@njit(cache=True)
def tv_filter(Phi, Gu, Gw, H, D, Q, R, mask, u, z, k0, k1, x, P, e, S):
    """Time-varying Kalman filter on samples k0..k1-1; ``x``, ``P`` carry x̄_k, P_{k|k-1}.

    Per channel: e_k = z_s − H_s x̄_k − D_s u_k, Σ_k = H_sPH_sᵀ + R_ss, K = PH_sᵀΣ_k⁻¹,
    Joseph update P_u = (I−KH_s)P(I−KH_s)ᵀ + KR_ssKᵀ, P ← ΦP_uΦᵀ + ΓwQΓwᵀ. Writes e and Σ
    at k − k0 in channel positions (zeros for missing channels). Returns
    (½Σeᵀ Σ⁻¹e, Σ ln|Σ_k|, ok); ok False when some Σ_k is not positive definite.
    """
    N = z.shape[0]
    n = Phi.shape[0]
    m = H.shape[0]
    nu_ = u.shape[1]
    q = Gw.shape[1]
    GQG = np.zeros((n, n))
    for i in range(n):
        for l in range(n):
            s = 0.0
            for a in range(q):
                for b in range(q):
                    s += Gw[i, a] * Q[a, b] * Gw[l, b]
            GQG[i, l] = s
    idx = np.zeros(m, dtype=np.int64)
    PHt = np.zeros((n, m))
    L = np.zeros((m, m))
    Kt = np.zeros((m, n))
    w = np.zeros(m)
    ee = np.zeros(m)
    xh = np.zeros(n)
    IKH = np.zeros((n, n))
    T = np.zeros((n, n))
    Pu = np.zeros((n, n))
    KR = np.zeros((n, m))
    quad = 0.0
    logdet = 0.0
    for k in range(k0, k1):
        j = k - k0
        ms = 0
        for i in range(m):
            e[j, i] = 0.0
            for l in range(m):
                S[j, i, l] = 0.0
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if ms > 0:
            for a in range(ms):
                i = idx[a]
                s = z[k, i]
                for l in range(n):
                    s -= H[i, l] * x[l]
                for c in range(nu_):
                    s -= D[i, c] * u[k, c]
                ee[a] = s
                e[j, i] = s
                for r_ in range(n):
                    t = 0.0
                    for l in range(n):
                        t += P[r_, l] * H[i, l]
                    PHt[r_, a] = t
            for a in range(ms):
                for b in range(a, ms):
                    s = R[idx[a], idx[b]]
                    for l in range(n):
                        s += H[idx[a], l] * PHt[l, b]
                    L[a, b] = s
                    L[b, a] = s
                    S[j, idx[a], idx[b]] = s
                    S[j, idx[b], idx[a]] = s
            if not _chol(L, ms):
                return np.inf, np.inf, False
            for a in range(ms):
                logdet += 2.0 * np.log(L[a, a])
                w[a] = ee[a]
                for r_ in range(n):
                    Kt[a, r_] = PHt[r_, a]
            _lsolve(L, ms, w[:ms])
            for a in range(ms):
                quad += 0.5 * w[a] * w[a]
            _lsolve(L, ms, Kt[:ms])
            _ltsolve(L, ms, Kt[:ms])       # Kt = Σ⁻¹ H_s P = Kᵀ
            for r_ in range(n):
                s = x[r_]
                for a in range(ms):
                    s += Kt[a, r_] * ee[a]
                xh[r_] = s
            joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, Pu)
        else:
            for r_ in range(n):
                xh[r_] = x[r_]
                for c in range(n):
                    Pu[r_, c] = P[r_, c]
        if k == N - 1:
            break
        for r_ in range(n):
            s = 0.0
            for l in range(n):
                s += Phi[r_, l] * xh[l]
            for c in range(nu_):
                s += Gu[r_, c] * u[k, c]
            x[r_] = s
        covariance_predict(Phi, Pu, GQG, T, P)
    return quad, logdet, True


@njit(cache=True)
def _contract(T, v, out, sign):
    """out[a, i] += sign · Σ_l T[a, l, i] v[l] (i < T.shape[2]): a stacked derivative
    times a vector, for all parameters."""
    for a in range(T.shape[0]):
        for l in range(T.shape[1]):
            s = sign * v[l]
            if s != 0.0:
                for i in range(T.shape[2]):
                    out[a, i] += s * T[a, l, i]


@njit(cache=True)
def _blocks_transposed(X, out, row0):
    """out[row0 + c, r, i] = X[r, c, i]: every parameter's n×n block transposed."""
    n = X.shape[0]
    for r in range(n):
        for c in range(X.shape[1]):
            for i in range(X.shape[2]):
                out[row0 + c, r, i] = X[r, c, i]


@njit(cache=True)
def _flush(X):
    """Subnormal entries of X (|x| < the smallest normal double) set to 0: a decaying
    covariance passes through them, and one in a nominal matrix slows its product with all
    p sensitivities by the processor's subnormal assists (2× on BO-105). No other value
    changes."""
    F = X.reshape(X.size)
    for i in range(F.size):
        if F[i] != 0.0 and abs(F[i]) < TINY:
            F[i] = 0.0


@njit(cache=True)
def _mm(A, B, out):
    """out = A B: BLAS (np.dot) for the products with all p sensitivities, a loop for small
    ones (a BLAS call costs more than a few hundred multiply-adds)."""
    if A.shape[0] * A.shape[1] * B.shape[1] > 256:
        np.dot(A, B, out)
        return
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            out[i, j] = 0.0
        for l in range(A.shape[1]):
            a = A[i, l]
            if a != 0.0:
                for j in range(B.shape[1]):
                    out[i, j] += a * B[l, j]


@njit(cache=True)
def _pairs(T):
    """The (a, l) with some T[a, l, i] ≠ 0, as rows of an int array."""
    out = np.zeros((T.shape[0] * T.shape[1], 2), dtype=np.int64)
    k = 0
    for a in range(T.shape[0]):
        for l in range(T.shape[1]):
            for i in range(T.shape[2]):
                if T[a, l, i] != 0.0:
                    out[k, 0] = a
                    out[k, 1] = l
                    k += 1
                    break
    return out[:k]


@njit(cache=True)
def tv_sensitivities(Phi, Gu, Gw, H, D, Q, R, dPhi, dGu, dH, dD, dGQG, dR, mask, u, z, k0,
                     k1, x, P, dX, dP, exact, store, de, eps, A, g):
    """Exact sensitivities of the time-varying filter for all p parameters at once, on
    samples k0..k1-1 (the derivative of the Riccati recursion, docs/methods.md §3).

    Runs the nominal filter (``x``, ``P`` carried, as :func:`tv_filter`) beside the stacked
    sensitivities, the parameter index last: ∂X̄ (n, p) and ∂P (n, n, pc) for the pc
    parameters that move a covariance (∂Φ, ∂Γw, ∂H, ∂Q or ∂R ≠ 0; they come first, the
    others have ∂P = 0; ``dPhi``, ``dH``, ``dGQG`` = ∂(ΓwQΓwᵀ) = ∂ΓwQΓwᵀ + Γw∂QΓwᵀ + ΓwQ∂Γwᵀ
    and ``dR`` (m, m, pc) hold those pc, ``dGu``, ``dD`` all p; only the (channel, state),
    (channel, input) and (channel, channel) pairs where some ∂H, ∂D, ∂R ≠ 0 are visited).
    With H, K, ∂H, ∂R at the measured channels (zero rows / columns elsewhere),
    A_u = I − KH, A_f = ΦA_u, w = Σ⁻¹e, v = Hᵀw, Ω = ½(Σ⁻¹ − wwᵀ):

        ∂e   = −H∂X̄ − ∂H x̄ − ∂D u
        ∂Σ   = H∂PHᵀ + ∂H PHᵀ + HP∂Hᵀ + ∂R
        ∂X̂  = ∂X̄ + K(∂e − ∂H Pv − ∂R w) + A_u(∂P v + P ∂Hᵀw)     (= ∂X̄ + ∂K e + K∂e)
        ∂X̄' = Φ∂X̂ + ∂Φ x̂ + ∂Γu u
        ∂P'  = A_f∂PA_fᵀ + C + Cᵀ + ΦK∂RKᵀΦᵀ + ∂(ΓwQΓwᵀ),   C = (∂Φ − ΦK∂H) P_u Φᵀ

    (∂K = (∂PHᵀ + P∂Hᵀ − K∂Σ)Σ⁻¹ and ∂P_u = A_u∂PA_uᵀ − P_u∂HᵀKᵀ − K∂HP_u + K∂RKᵀ from
    P_u = P − KΣKᵀ), each a product of a nominal matrix with all p (or pc) sensitivities at
    once: ∂P' as S + Sᵀ with S = [½A_f | ΦP_u | ½ΦK]·[(A_f∂P)ᵀ; (∂Φ − ΦK∂H)ᵀ; (ΦK∂R)ᵀ]
    (blockwise transposes; the third block only when some ∂R ≠ 0). Writes ∂e_k at
    de[:, k − k0] (channel positions, 0 where missing). ``exact``: adds to ``g`` the
    gradient of the exact likelihood, Σ_k [wᵀ∂e + ⟨Ω, ∂Σ⟩] with ⟨Ω, ∂Σ⟩ = ⟨HᵀΩH, ∂P⟩ +
    2⟨ΩHP, ∂H⟩ + ⟨Ω, ∂R⟩ where HᵀΩH = ½((L⁻¹H)ᵀL⁻¹H − vvᵀ), 2ΩHP = Kᵀ − w(Pv)ᵀ (L = chol Σ)
    and Σ⁻¹ = L⁻ᵀL⁻¹; with ``store`` also ε_k = L_k⁻¹∂e_k at eps[:, k − k0] (compact rows)
    and the upper triangle of L_k⁻¹∂Σ_kL_k⁻ᵀ (the off-diagonal entries once, the diagonal
    /√2) in rows (k − k0)·m(m+1)/2 + … of A, so that eq. 14 plus ½Σ tr(Σ⁻¹∂_iΣΣ⁻¹∂_jΣ) is
    Σ εᵀε + AᵀA.
    Subnormal entries of P, ∂P and the nominal matrices are set to 0 (:func:`_flush`).
    Returns False if some Σ_k is not positive definite.
    """
    N = z.shape[0]
    n = Phi.shape[0]
    m = H.shape[0]
    nu_ = u.shape[1]
    p = dX.shape[1]
    pc = dP.shape[2]
    w2 = m * (m + 1) // 2
    c2 = np.sqrt(0.5)
    for X in (Phi, Gu, Gw, H, D, Q, R):          # subnormal constants (see _flush)
        _flush(X)
    for X in (dPhi, dGu, dH, dD, dGQG, dR):
        _flush(X)
    has_dGQG = np.any(dGQG != 0.0)
    tiny = TINY
    hpairs = _pairs(dH)
    dpairs = _pairs(dD)
    rpairs = _pairs(dR)
    mr = m if rpairs.shape[0] > 0 else 0     # rows of the ΦK∂RKᵀΦᵀ term in S = LW·Stk
    PhiT = np.ascontiguousarray(Phi.T)
    GQG = np.dot(np.dot(Gw, Q), Gw.T)
    # nominal filter, compact in the measured channels for the factorization
    idx = np.zeros(m, dtype=np.int64)
    L = np.zeros((m, m))
    Kc = np.zeros((m, n))
    ec = np.zeros((m, 1))
    xh = np.zeros(n)
    Pu = np.zeros((n, n))
    T = np.zeros((n, n))
    # embedded in channel positions
    have = np.zeros(m, dtype=np.bool_)
    Hm = np.zeros((m, n))
    HmT = np.zeros((n, m))
    ee = np.zeros(m)
    PHm = np.zeros((n, m))          # P Hᵀ
    HmP = np.zeros((m, n))          # H P
    Sg = np.zeros((m, m))
    Km = np.zeros((n, m))
    KmT = np.zeros((m, n))
    wm = np.zeros(m)
    Hw = np.zeros((m, n))
    HwT = np.zeros((n, m))
    Au = np.zeros((n, n))
    AuT = np.zeros((n, n))
    Af = np.zeros((n, n))
    LW = np.zeros((n, 2 * n + mr))  # [½A_f | ΦP_u | ½ΦK]
    PK = np.zeros((n, m))
    KR = np.zeros((n, m))
    v = np.zeros(n)
    Pv = np.zeros(n)
    HOH = np.zeros((n, n))
    # stacked sensitivities (3-D views for the loops, 2-D for the matrix products)
    dP2 = dP.reshape(n, n * pc)
    d = np.zeros((m, p))
    e1 = np.zeros((m, pc))
    t12 = np.zeros((m + n, p))
    KA = np.zeros((n, m + n))
    dxh = np.zeros((n, p))
    hw = np.zeros((n, pc))
    Phw = np.zeros((n, pc))
    Y1 = np.zeros((n, n, pc))
    Stk = np.zeros((2 * n + mr, n, pc))
    S = np.zeros((n, n, pc))
    Y12, Stk2 = Y1.reshape(n, n * pc), Stk.reshape(2 * n + mr, n * pc)
    S2 = S.reshape(n, n * pc)
    Li = np.zeros((m, m))           # L⁻¹ (compact), with ∂R
    Om = np.zeros((m, m))           # Ω = ½(Σ⁻¹ − wwᵀ) (compact), with ∂R
    sz = m if store else 0
    V1 = np.zeros((sz, n, pc))
    V12 = V1.reshape(sz, n * pc)
    Stq = np.zeros((n, sz, pc))
    Lft = np.zeros((sz, n))
    Z = np.zeros((sz, sz, pc))
    U = np.zeros((sz, sz, pc))
    PHw = np.zeros((n, sz))
    chan = np.full(m, -1, dtype=np.int64)      # compact index of a measured channel
    first = True
    for k in range(k0, k1):
        j = k - k0
        ms = 0
        changed = first
        for i in range(m):
            if mask[k, i]:
                idx[ms] = i
                ms += 1
            if mask[k, i] != have[i]:
                changed = True
        if changed:                 # the embedded H of this sample's channels
            first = False
            for a in range(m):
                chan[a] = -1
            for a in range(ms):
                chan[idx[a]] = a
            for a in range(m):
                have[a] = mask[k, a]
                for l in range(n):
                    Hm[a, l] = H[a, l] if have[a] else 0.0
                    HmT[l, a] = Hm[a, l]
        # -- nominal measurement update (channel positions; factor on the measured ones)
        _flush(P)
        _flush(x)
        _mm(P, HmT, PHm)
        _mm(Hm, P, HmP)                      # (PHᵀ)ᵀ
        _mm(Hm, PHm, Sg)
        for a in range(m):
            s = 0.0
            if have[a]:
                s = z[k, a]
                for l in range(n):
                    s -= H[a, l] * x[l]
                for c in range(nu_):
                    s -= D[a, c] * u[k, c]
            ee[a] = s
            wm[a] = 0.0
            for l in range(n):
                KmT[a, l] = 0.0
                Hw[a, l] = 0.0
        if ms > 0:
            for a in range(ms):
                for b in range(ms):
                    L[a, b] = Sg[idx[a], idx[b]] + R[idx[a], idx[b]]
            if not _chol(L, ms):
                return False
            for a in range(ms):
                ec[a, 0] = ee[idx[a]]
                for l in range(n):
                    Kc[a, l] = HmP[idx[a], l]
                    Hw[a, l] = H[idx[a], l]
            _lsolve(L, ms, Kc[:ms])
            _ltsolve(L, ms, Kc[:ms])            # Kᵀ = Σ⁻¹HP
            _lsolve(L, ms, ec[:ms])
            _ltsolve(L, ms, ec[:ms])            # w = Σ⁻¹e
            _lsolve(L, ms, Hw[:ms])             # L⁻¹H (for HᵀΣ⁻¹H = (L⁻¹H)ᵀL⁻¹H)
            if mr > 0:                          # L⁻¹ and Ω = ½(Σ⁻¹ − wwᵀ), Σ⁻¹ = L⁻ᵀL⁻¹
                for a in range(ms):
                    for b in range(ms):
                        Li[a, b] = 1.0 if a == b else 0.0
                _lsolve(L, ms, Li[:ms, :ms])
                for a in range(ms):
                    for b in range(ms):
                        s = 0.0
                        for t in range(max(a, b), ms):
                            s += Li[t, a] * Li[t, b]
                        Om[a, b] = 0.5 * (s - ec[a, 0] * ec[b, 0])
            for a in range(ms):
                ia = idx[a]
                wm[ia] = ec[a, 0]
                for l in range(n):
                    KmT[ia, l] = Kc[a, l]
        for l in range(n):
            for a in range(m):
                Km[l, a] = KmT[a, l]
                HwT[l, a] = Hw[a, l]
        for r_ in range(n):
            s = x[r_]
            for a in range(m):
                s += Km[r_, a] * ee[a]
            xh[r_] = s
        # Joseph form P_u = A_u P A_uᵀ + K R Kᵀ (as kernels.joseph_update), A_u = I − KH
        _mm(Km, Hm, Au)
        for r_ in range(n):
            for c in range(n):
                Au[r_, c] = (1.0 if r_ == c else 0.0) - Au[r_, c]
                AuT[c, r_] = Au[r_, c]
        _mm(Au, P, T)
        _mm(T, AuT, Pu)
        _mm(Km, R, KR)
        _mm(KR, KmT, T)
        for r_ in range(n):
            for c in range(r_, n):
                s = Pu[r_, c] + T[r_, c]
                Pu[r_, c] = s
                Pu[c, r_] = s
        # -- nominal matrices of the sensitivity recursion
        _mm(Phi, Au, Af)
        _mm(Phi, Pu, T)                      # ΦP_u
        for r_ in range(n):
            for c in range(n):
                LW[r_, c] = 0.5 * Af[r_, c]
                LW[r_, n + c] = T[r_, c]
        _mm(Phi, Km, PK)
        for r_ in range(n):
            for a in range(mr):
                LW[r_, 2 * n + a] = 0.5 * PK[r_, a]
        for l in range(n):
            s = 0.0
            for a in range(m):
                s += HmT[l, a] * wm[a]
            v[l] = s
        for r_ in range(n):
            s = 0.0
            for l in range(n):
                s += P[r_, l] * v[l]
            Pv[r_] = s
        for X in (Km, KmT, PK, Au, LW):
            _flush(X)
        _flush(Af)
        _flush(xh)
        _flush(v)
        _flush(Pv)
        # -- ∂e = −H∂X̄ − ∂H x̄ − ∂D u; in the same pass over ∂H (its nonzero (channel,
        #    state) pairs): e1 = ∂H Pv, hw = ∂Hᵀw and the gradient term ⟨2ΩHP, ∂H⟩
        _mm(Hm, dX, d)
        for a in range(m):
            for i in range(p):
                d[a, i] = -d[a, i]
        for t in range(dpairs.shape[0]):
            a, c = dpairs[t, 0], dpairs[t, 1]
            uc = u[k, c]
            if have[a] and uc != 0.0:
                for i in range(p):
                    d[a, i] -= dD[a, c, i] * uc
        for a in range(m):
            for i in range(pc):
                e1[a, i] = 0.0
        for l in range(n):
            for i in range(pc):
                hw[l, i] = 0.0
        grad = exact and ms > 0
        for t in range(hpairs.shape[0]):
            a, l = hpairs[t, 0], hpairs[t, 1]
            if not have[a]:
                continue
            xl = -x[l]
            pl = Pv[l]
            wa = wm[a]
            gs = KmT[a, l] - wa * pl if grad else 0.0      # 2ΩHP = Kᵀ − w(Pv)ᵀ
            for i in range(pc):
                h = dH[a, l, i]
                d[a, i] += xl * h
                e1[a, i] += pl * h
                hw[l, i] += wa * h
                g[i] += gs * h
        for t in range(rpairs.shape[0] if ms > 0 else 0):
            a, b = rpairs[t, 0], rpairs[t, 1]    # e1 += ∂R w, gradient term ⟨Ω, ∂R⟩
            if chan[a] < 0 or chan[b] < 0:
                continue
            wb = wm[b]
            om = Om[chan[a], chan[b]] if grad else 0.0
            for i in range(pc):
                y = dR[a, b, i]
                e1[a, i] += wb * y
                g[i] += om * y
        for a in range(m):
            for i in range(p):
                de[a, j, i] = d[a, i]
        if grad:
            for a in range(m):
                wa = wm[a]
                if wa != 0.0:
                    for i in range(p):
                        g[i] += wa * d[a, i]
            _mm(HwT, Hw, HOH)                # HᵀΩH = ½(HᵀΣ⁻¹H − vvᵀ)
            for r_ in range(n):
                for c in range(n):
                    HOH[r_, c] = 0.5 * (HOH[r_, c] - v[r_] * v[c])
            _flush(HOH)
        # -- one pass over ∂P: ∂P v and the gradient term ⟨HᵀΩH, ∂P⟩
        for r_ in range(n):
            for i in range(p):
                t12[m + r_, i] = 0.0
        for r_ in range(n):
            for c in range(n):
                vc = v[c]
                hs = HOH[r_, c] if grad else 0.0
                if vc != 0.0 or hs != 0.0:
                    for i in range(pc):
                        y = dP[r_, c, i]
                        t12[m + r_, i] += vc * y
                        g[i] += hs * y
        if grad and store:
            # ε = L⁻¹∂e (compact rows)
            for a in range(m):
                for i in range(p):
                    eps[a, j, i] = 0.0
            for a in range(ms):
                for i in range(p):
                    eps[a, j, i] = d[idx[a], i]
                for t in range(a):
                    f = L[a, t]
                    for i in range(p):
                        eps[a, j, i] -= f * eps[t, j, i]
                f = 1.0 / L[a, a]
                for i in range(p):
                    eps[a, j, i] *= f
            # L⁻¹∂ΣL⁻ᵀ = S2 + S2ᵀ with S2 = ½H_w∂PH_wᵀ + L⁻¹∂H PH_wᵀ, H_w = L⁻¹H (compact
            # rows): the first term by two products (Z[b, a, i] = its [a, b]), the second
            # from the nonzero pairs of ∂H and one forward substitution
            _mm(Hw, dP2, V12)
            _blocks_transposed(V1, Stq, 0)
            for b in range(m):
                for l in range(n):
                    Lft[b, l] = 0.5 * Hw[b, l]
            _mm(Lft, Stq.reshape(n, m * pc), Z.reshape(m, m * pc))
            if hpairs.shape[0] > 0:
                for l in range(n):
                    for b in range(ms):
                        s = 0.0
                        for c in range(n):
                            s += P[l, c] * Hw[b, c]
                        PHw[l, b] = s
                for a in range(ms):
                    for b in range(ms):
                        for i in range(pc):
                            U[a, b, i] = 0.0
                for t in range(hpairs.shape[0]):
                    a, l = chan[hpairs[t, 0]], hpairs[t, 1]
                    if a >= 0:
                        for b in range(ms):
                            f = PHw[l, b]
                            if f != 0.0:
                                for i in range(pc):
                                    U[a, b, i] += f * dH[hpairs[t, 0], l, i]
                for a in range(ms):             # U ← L⁻¹U (rows)
                    for t in range(a):
                        f = L[a, t]
                        for b in range(ms):
                            for i in range(pc):
                                U[a, b, i] -= f * U[t, b, i]
                    f = 1.0 / L[a, a]
                    for b in range(ms):
                        for i in range(pc):
                            U[a, b, i] *= f
                for a in range(ms):
                    for b in range(ms):
                        for i in range(pc):
                            Z[b, a, i] += U[a, b, i]
            # ∂R_ss: S2 += ½L⁻¹∂R_ssL⁻ᵀ (L⁻¹ lower triangular)
            for t in range(rpairs.shape[0]):
                a, b = chan[rpairs[t, 0]], chan[rpairs[t, 1]]
                if a < 0 or b < 0:
                    continue
                for i in range(pc):
                    y = dR[rpairs[t, 0], rpairs[t, 1], i]
                    if y != 0.0:
                        for a2 in range(a, ms):
                            f = 0.5 * y * Li[a2, a]
                            for b2 in range(b, ms):
                                Z[b2, a2, i] += f * Li[b2, b]
            row = j * w2
            for a in range(m):
                for b in range(a, m):
                    if b < ms:
                        f = c2 if a == b else 1.0
                        for i in range(pc):
                            A[row, i] = f * (Z[b, a, i] + Z[a, b, i])
                    else:
                        for i in range(pc):
                            A[row, i] = 0.0
                    row += 1
        elif store:
            for a in range(m):
                for i in range(p):
                    eps[a, j, i] = 0.0
            for row in range(j * w2, (j + 1) * w2):
                for i in range(pc):
                    A[row, i] = 0.0
        # -- ∂X̂ = ∂X̄ + [K | A_u]·[∂e − ∂H Pv; ∂P v + P ∂Hᵀw]
        for a in range(m):
            for i in range(p):
                t12[a, i] = d[a, i]
            for i in range(pc):
                t12[a, i] -= e1[a, i]
        if hpairs.shape[0] > 0:
            _mm(P, hw, Phw)
            for r_ in range(n):
                for i in range(pc):
                    t12[m + r_, i] += Phw[r_, i]
        for r_ in range(n):
            for a in range(m):
                KA[r_, a] = Km[r_, a]
            for c in range(n):
                KA[r_, m + c] = Au[r_, c]
        _mm(KA, t12, dxh)
        for r_ in range(n):
            for i in range(p):
                dxh[r_, i] += dX[r_, i]
        if k == N - 1:
            break
        # -- ∂X̄' = Φ∂X̂ + ∂Φ x̂ + ∂Γu u, and ∂P' = S + Sᵀ + ∂(ΓwQΓwᵀ): S = LW·Stk with
        #    Stk = [(A_f∂P)ᵀ; (∂Φ − ΦK∂H)ᵀ] blockwise (one pass over ∂Φ for both)
        _mm(Phi, dxh, dX)
        _contract(dGu, u[k], dX, 1.0)
        if pc > 0:
            _mm(Af, dP2, Y12)
            for r_ in range(n):
                for c in range(n):
                    xc = xh[c]
                    for i in range(pc):
                        y = dPhi[r_, c, i]
                        Stk[c, r_, i] = Y1[r_, c, i]
                        Stk[n + c, r_, i] = y
                        dX[r_, i] += xc * y
            for t in range(hpairs.shape[0]):
                a, l = hpairs[t, 0], hpairs[t, 1]
                if have[a]:
                    for r_ in range(n):
                        f = PK[r_, a]
                        if f != 0.0:
                            for i in range(pc):
                                Stk[n + l, r_, i] -= f * dH[a, l, i]
            if mr > 0:                      # Stk rows 2n + b: (ΦK∂R)ᵀ, b the channels
                for b in range(m):
                    for r_ in range(n):
                        for i in range(pc):
                            Stk[2 * n + b, r_, i] = 0.0
                for t in range(rpairs.shape[0]):
                    b, a = rpairs[t, 0], rpairs[t, 1]
                    if have[a] and have[b]:
                        for r_ in range(n):
                            f = PK[r_, a]
                            if f != 0.0:
                                for i in range(pc):
                                    Stk[2 * n + b, r_, i] += f * dR[b, a, i]
            _mm(LW, Stk2, S2)
            for r_ in range(n):
                for c in range(r_, n):
                    if has_dGQG:
                        for i in range(pc):
                            y = S[r_, c, i] + S[c, r_, i] + dGQG[r_, c, i]
                            dP[r_, c, i] = y if abs(y) >= tiny else 0.0
                            dP[c, r_, i] = y if abs(y) >= tiny else 0.0
                    else:
                        for i in range(pc):
                            y = S[r_, c, i] + S[c, r_, i]
                            dP[r_, c, i] = y if abs(y) >= tiny else 0.0
                            dP[c, r_, i] = y if abs(y) >= tiny else 0.0
        # -- nominal time update
        for r_ in range(n):
            s = 0.0
            for l in range(n):
                s += Phi[r_, l] * xh[l]
            for c in range(nu_):
                s += Gu[r_, c] * u[k, c]
            x[r_] = s
        _mm(T, PhiT, P)                      # ΦP_uΦᵀ (T = ΦP_u)
        for r_ in range(n):
            for c in range(r_, n):
                s = P[r_, c] + GQG[r_, c]
                P[r_, c] = s
                P[c, r_] = s
    return True


@njit(cache=True)
def whiten_tv(mask, e, S, de, dS, k0, eps, A):
    """Gradient terms of the exact likelihood for one parameter over a chunk:

        Σ_k [ e_kᵀΣ_k⁻¹∂e_k − ½ e_kᵀΣ_k⁻¹∂Σ_kΣ_k⁻¹e_k + ½ tr(Σ_k⁻¹∂Σ_k) ]

    with L_k = chol(Σ_k) (nominal ``e``, ``S`` absolute; ``de``, ``dS`` at k − k0). When
    ``eps`` has rows, stores ε_k = L_k⁻¹∂e_k and A_k = L_k⁻¹∂Σ_kL_k⁻ᵀ/√2, so that
    M_ij = Σ ε_iᵀε_j + Σ ⟨A_i, A_j⟩ is eq. 14 plus ½ tr(Σ⁻¹∂_iΣΣ⁻¹∂_jΣ).
    """
    B, m = de.shape
    store = eps.shape[0] > 0
    idx = np.zeros(m, dtype=np.int64)
    L = np.zeros((m, m))
    a_ = np.zeros(m)
    b_ = np.zeros(m)
    T = np.zeros((m, m))
    U = np.zeros((m, m))
    g = 0.0
    c2 = np.sqrt(0.5)
    for j in range(B):
        k = k0 + j
        ms = 0
        for i in range(m):
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if store:
            for i in range(m):
                eps[j, i] = 0.0
                for l in range(m):
                    A[j, i, l] = 0.0
        if ms == 0:
            continue
        for a in range(ms):
            a_[a] = e[k, idx[a]]
            b_[a] = de[j, idx[a]]
            for b in range(ms):
                L[a, b] = S[k, idx[a], idx[b]]
                T[a, b] = dS[j, idx[a], idx[b]]
        _chol(L, ms)
        _lsolve(L, ms, a_[:ms])
        _lsolve(L, ms, b_[:ms])
        _lsolve(L, ms, T[:ms, :ms])        # T = L⁻¹ ∂Σ
        for a in range(ms):
            for b in range(ms):
                U[a, b] = T[b, a]          # (L⁻¹∂Σ)ᵀ = ∂Σ L⁻ᵀ
        _lsolve(L, ms, U[:ms, :ms])        # U = L⁻¹ ∂Σ L⁻ᵀ
        for a in range(ms):
            g += a_[a] * b_[a] + 0.5 * U[a, a]
            s = 0.0
            for b in range(ms):
                s += U[a, b] * a_[b]
            g -= 0.5 * a_[a] * s
        if store:
            for a in range(ms):
                eps[j, a] = b_[a]
                for b in range(ms):
                    A[j, a, b] = c2 * U[a, b]
    return g


# -- Python side: steady-state gains and their derivatives (docs/methods.md §3) --------------------


@dataclass(frozen=True)
class SteadyState:
    """Steady-state predictor-form filter (docs/methods.md §3): a-priori P, a-posteriori
    P_u = (I−KH)P,
    gain K = PHᵀR̄⁻¹, innovation covariance R̄ = HPHᵀ + R, A_f = Φ(I − KH)."""
    P: np.ndarray
    Pu: np.ndarray
    K: np.ndarray
    Rbar: np.ndarray
    Af: np.ndarray


def steady_gains(system):
    """Solve the filter DARE (scipy.linalg.solve_discrete_are on (Φᵀ, Hᵀ, ΓwQΓwᵀ, R)).

    Raises FilterError when the DARE has no stabilizing solution or A_f is not stable.
    """
    Phi, H, R = system.Phi, system.H, system.R
    GQG = sym(system.Gamma_w @ system.Q @ system.Gamma_w.T)
    try:
        with np.errstate(all="ignore"):
            P = solve_discrete_are(Phi.T, H.T, GQG, R)
    except (LinAlgError, ValueError) as exc:
        raise FilterError(f"the filter Riccati equation has no solution: {exc}") from None
    if not np.all(np.isfinite(P)):
        raise FilterError("the filter Riccati equation has no finite solution")
    P = sym(P)
    Rbar = sym(H @ P @ H.T + R)
    try:
        c = cho_factor(Rbar)
    except LinAlgError:
        raise FilterError("innovation covariance not positive definite") from None
    K = cho_solve(c, H @ P).T
    Pu = sym(P - K @ H @ P)
    Af = Phi @ (np.eye(Phi.shape[0]) - K @ H)
    if not np.max(np.abs(np.linalg.eigvals(Af)), initial=0.0) < 1.0 - 1e-12:
        raise FilterError("the steady-state filter is not stable (Φ(I−KH) has |λ| ≥ 1)")
    return SteadyState(P, Pu, K, Rbar, Af)


KRON_STATES = 20    # up to this n the p Lyapunov equations share one factorization


def steady_derivatives(ss, system, jac):
    """∂P_i from the discrete Lyapunov equation ∂P = A_f∂PA_fᵀ + C_i (docs/methods.md §3), with

        C = ∂ΦP_uΦᵀ + ΦP_u∂Φᵀ − Φ(P_u∂HᵀKᵀ + K∂HP_u)Φᵀ + ΦK∂RKᵀΦᵀ + ∂(ΓwQΓwᵀ)

    (∂(ΓwQΓwᵀ) = ∂ΓwQΓwᵀ + Γw∂QΓwᵀ + ΓwQ∂Γwᵀ; the ∂R term from P_u = P − KR̄Kᵀ) and
    ∂R̄_i = ∂HPHᵀ + H∂PHᵀ + HP∂Hᵀ + ∂R. ``jac`` as returned by Model.system (∂Q, ∂R zero
    where it has no Q, R entry); only the parameters of :func:`covariance_parameters` have
    ∂P, ∂R̄ ≠ 0. All p equations
    at once for n ≤ KRON_STATES: (I − A_f⊗A_f) vec ∂P_i = vec C_i, one LU factorization and
    p right-hand sides (scipy's own direct method, factored once); one
    solve_discrete_lyapunov per parameter above. Returns (∂P, ∂R̄), arrays (p, n, n),
    (p, m, m).
    """
    Phi, Gw, H, Q = system.Phi, system.Gamma_w, system.H, system.Q
    P, Pu, K = ss.P, ss.Pu, ss.K
    p = jac["Phi"].shape[0]
    n, m = Phi.shape[0], H.shape[0]
    dP = np.zeros((p, n, n))
    dRbar = np.zeros((p, m, m))
    act = np.flatnonzero(covariance_parameters(jac))
    if act.size == 0:
        return dP, dRbar
    dPhi, dGw, dH = (np.asarray(jac[k], dtype=float)[act] for k in ("Phi", "Gamma_w", "H"))
    dQ, dR = (d[act] for d in noise_derivatives(jac, p, Q.shape[0], m))
    dR = 0.5 * (dR + dR.transpose(0, 2, 1))
    PK = Phi @ K
    C = (dPhi @ (Pu @ Phi.T) - Phi @ (Pu @ dH.transpose(0, 2, 1) @ K.T) @ Phi.T
         + dGw @ (Q @ Gw.T) + 0.5 * (Gw @ dQ @ Gw.T + PK @ dR @ PK.T))
    C = C + C.transpose(0, 2, 1)
    if n <= KRON_STATES:
        lu = lu_factor(np.eye(n * n) - np.kron(ss.Af, ss.Af))
        X = lu_solve(lu, C.reshape(act.size, n * n).T).T.reshape(act.size, n, n)
    else:
        X = np.array([solve_discrete_lyapunov(ss.Af, c) for c in C])
    dP[act] = 0.5 * (X + X.transpose(0, 2, 1))
    dHPH = dH @ (P @ H.T)
    R_ = dHPH + dHPH.transpose(0, 2, 1) + H @ dP[act] @ H.T
    dRbar[act] = 0.5 * (R_ + R_.transpose(0, 2, 1)) + dR
    return dP, dRbar


def pattern_gains(ss, H, masks, dP=None, dH=None, dRbar=None):
    """Gains of each measurement pattern with the steady P: K_s = PH_sᵀR̄_ss⁻¹ embedded
    (n, m), zero columns where missing. With derivatives (∂P, ∂H, ∂R̄ for p parameters) also
    ∂K_s = (∂PH_sᵀ + P∂H_sᵀ − K_s∂R̄_ss)R̄_ss⁻¹ (docs/methods.md §3) and ∂R̄_ss embedded.
    Returns K (P, n, m) or (K, ∂K (p, P, n, m), ∂R̄ (p, P, m, m))."""
    n, m = H.shape[1], H.shape[0]
    npat = masks.shape[0]
    K = np.zeros((npat, n, m))
    deriv = dP is not None
    p = dP.shape[0] if deriv else 0
    dK = np.zeros((p, npat, n, m))
    dRp = np.zeros((p, npat, m, m))
    for k, sel in enumerate(masks):
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        c = cho_factor(ss.Rbar[np.ix_(idx, idx)])
        Ks = cho_solve(c, H[idx] @ ss.P).T
        K[k][:, idx] = Ks
        for i in range(p):
            dR = dRbar[i][np.ix_(idx, idx)]
            rhs = dP[i] @ H[idx].T + ss.P @ dH[i][idx].T - Ks @ dR
            dK[i, k][:, idx] = cho_solve(c, rhs.T).T
            dRp[i, k][np.ix_(idx, idx)] = dR
    return (K, dK, dRp) if deriv else K


def pattern_weights(Rbar, masks):
    """Per pattern s: R̄_ss⁻¹ embedded (m, m), a whitening W (W ᵀW = R̄_ss⁻¹ embedded: the
    inverse Cholesky factor, in rows 0..|s|-1) and ln|R̄_ss|. Raises FilterError if R̄_ss is
    not positive definite."""
    npat, m = masks.shape
    Rt = np.zeros((npat, m, m))
    W = np.zeros((npat, m, m))
    logdet = np.zeros(npat)
    for k, sel in enumerate(masks):
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        try:
            Lc = np.linalg.cholesky(Rbar[np.ix_(idx, idx)])
        except LinAlgError:
            raise FilterError("innovation covariance not positive definite") from None
        eye = np.eye(idx.size)
        Rt[k][np.ix_(idx, idx)] = cho_solve((Lc, True), eye)
        W[k][:idx.size, idx] = solve_triangular(Lc, eye, lower=True)
        logdet[k] = 2.0 * np.sum(np.log(np.diag(Lc)))
    return Rt, W, logdet


# -- all p sensitivities at once (docs/methods.md §3): the parameter index last ------------


def _stack(d):
    """(p, rows, cols) derivatives → (rows, cols, p), C order: a nominal matrix times all p
    sensitivities is then one matrix product."""
    d = np.asarray(d, dtype=float)
    return np.ascontiguousarray(d.transpose(tuple(range(1, d.ndim)) + (0,)))


def _groups(pat):
    """[(pattern, sample indices or None for all)] of a chunk's patterns."""
    first = pat[0]
    if pat.min() == first == pat.max():
        return [(int(first), None)]
    return [(int(q) - 1, np.flatnonzero(pat == q - 1))
            for q in np.flatnonzero(np.bincount(pat + 1))]


def steady_sensitivity_chunks(system, K, dK, masks, pat, mask, jac, u, xbar, xhat, nu, dX0,
                              chunk):
    """The steady sensitivity filter of all p parameters (:func:`stacked_recursion`) over
    the record in chunks of ``chunk`` samples: yields (k0, k1, ∂ν) with ∂ν (m, B, p) the
    innovation sensitivities ∂ν_k = f_k − H_s∂X̄_k (channel positions, 0 where missing;
    valid until the next chunk). f_k and the forcing F_k are matrix products over the
    chunk: [x̄_k u_k] times the stacked [∂H ∂D], and [ν_k x̂_k x̄_k u_k] times the stacked
    [Φ∂K_s; ∂Φ; −ΦK_s∂H; ∂Γu − ΦK_s∂D] (F_k with f_k substituted), one product per state
    row. ``jac`` maps Phi, Gamma_u, H, D to (p, ·, ·) derivatives, ``dK`` (p, patterns, n,
    m) the gain derivatives of :func:`pattern_gains`, ``dX0`` (n, p) the initial ∂X̄ (e_l
    for an initial-state parameter)."""
    Phi, H = np.ascontiguousarray(system.Phi), system.H
    n, m, nu_ = Phi.shape[0], H.shape[0], u.shape[1]
    N, p, npat = xbar.shape[0], dX0.shape[1], masks.shape[0]
    st = {k: _stack(jac[k]) for k in ("Phi", "Gamma_u", "H", "D")}
    JH = np.ascontiguousarray(np.concatenate([st["H"], st["D"]], axis=1))  # (m, n+nu, p)
    dKs = _stack(dK.reshape(p, -1)).reshape(npat, n, m * p)
    Af = np.empty((npat + 1, n, n))        # index npat: nothing measured (K = 0)
    Jf = np.zeros((npat + 1, n, m + 2 * n + nu_, p))   # rows of [ν x̂ x̄ u] per state row
    Jf[:, :, m:m + n] = st["Phi"]
    Jf[:, :, m + 2 * n:] = st["Gamma_u"]
    for q in range(npat):
        PK = Phi @ K[q]
        Af[q] = Phi - PK @ H
        Jf[q, :, :m] = (Phi @ dKs[q]).reshape(n, m, p)
        Jf[q, :, m + n:] -= (PK @ JH.reshape(m, -1)).reshape(n, n + nu_, p)
    Af[npat] = Phi
    for X in (Af, Jf, JH):
        X[np.abs(X) < TINY] = 0.0                          # subnormals (see _flush)
    pidx = np.where(pat < 0, npat, pat)
    dX = np.array(dX0, dtype=float, order="C")
    buf = Workspace().take          # work arrays reused across chunks
    for k0 in range(0, N, chunk):
        k1 = min(N, k0 + chunk)
        B = k1 - k0
        R = np.concatenate([nu[k0:k1], xhat[k0:k1], xbar[k0:k1], u[k0:k1]], axis=1)
        XU = R[:, m + n:]
        f = buf("f", (m, B, p))
        for a in range(m):
            np.matmul(XU, JH[a], out=f[a])
        force = buf("force", (n, B, p))
        for q, cols in _groups(pidx[k0:k1]):
            if cols is None:
                for r in range(n):
                    np.matmul(R, Jf[q, r], out=force[r])
            else:
                sub = R[cols]
                for r in range(n):
                    force[r, cols] = sub @ Jf[q, r]
        dXs = buf("dXs", (n, B, p))
        stacked_recursion(Af, pidx[k0:k1], force, dX, dXs)
        de = buf("de", (m, B, p))
        np.matmul(H, dXs.reshape(n, B * p), out=de.reshape(m, B * p))
        np.add(f, de, out=de)
        if not mask[k0:k1].all():
            de *= mask[k0:k1].T[:, :, None]
        np.negative(de, out=de)                # ∂ν = −∂H x̄ − ∂D u − H∂X̄ (measured)
        yield k0, k1, de


def weigh_sensitivities(chunks, r, W, pat, want_info):
    """g_i = Σ_k r_kᵀ∂_iν_k (eq. 12) and, with ``want_info``, M = Σ_k ε_kᵀε_k with
    ε_k = W_s∂ν_k (W_sᵀW_s = R̄_ss⁻¹: eq. 14's first term) from the chunks of ∂ν (m, B, p);
    r (N, m) the weighted innovations R̄⁻¹ν, W (patterns, m, m) of :func:`pattern_weights`.
    Returns (g (p,), M (p, p) or None)."""
    g, M = 0.0, None
    for k0, k1, de in chunks:
        m, B, p = de.shape
        g = g + np.ascontiguousarray(r[k0:k1].T).reshape(-1) @ de.reshape(m * B, p)
        if want_info:
            eps = np.zeros((m, B, p))
            for q, cols in _groups(pat[k0:k1]):
                if q < 0:
                    continue
                if cols is None:
                    np.matmul(W[q], de.reshape(m, B * p), out=eps.reshape(m, B * p))
                else:
                    eps[:, cols] = (W[q] @ de[:, cols].reshape(m, -1)).reshape(m, -1, p)
            E = eps.reshape(m * B, p)
            M = E.T @ E if M is None else M + E.T @ E
    return g, M


def covariance_parameters(jac):
    """Parameters that move a covariance of the filter (∂Φ, ∂Γw, ∂H, ∂Q or ∂R ≠ 0; Q and R
    count as zero when ``jac`` has no entry for them)."""
    p = jac["Phi"].shape[0]
    return np.any(np.concatenate([np.asarray(jac[k]).reshape(p, -1)
                                  for k in ("Phi", "Gamma_w", "H", "Q", "R") if k in jac],
                                 axis=1) != 0.0, axis=1)


def noise_derivatives(jac, p, q, m):
    """(∂Q (p, q, q), ∂R (p, m, m)) of ``jac``, zeros where it has none."""
    return tuple(np.asarray(jac[k], dtype=float) if k in jac else np.zeros((p, r, r))
                 for k, r in (("Q", q), ("R", m)))


def tv_sensitivity_totals(system, jac, mask, pat, u, z, x0, P0, dX0, want_info, chunk,
                          weights=None):
    """Gradient terms and information of the time-varying filter's exact sensitivities
    (:func:`tv_sensitivities`, all p parameters in one pass), in chunks of ``chunk``.

    ``weights`` None: the exact likelihood — g = Σ_k [e_kᵀΣ_k⁻¹∂e_k − ½e_kᵀΣ_k⁻¹∂Σ_kΣ_k⁻¹e_k
    + ½tr(Σ_k⁻¹∂Σ_k)] and M = Σ ε_iᵀε_j + ½Σ tr(Σ⁻¹∂_iΣΣ⁻¹∂_jΣ) (eq. 14 with Σ_k), ∂Σ_k
    including ∂R_ss and every sensitivity the ∂Q, ∂R of noise parameters;
    ``weights`` = (r, W): the weighting of an estimated R̄ as :func:`weigh_sensitivities`.
    Returns (g (p,), M (p, p) or None); raises FilterError if some Σ_k is not PD."""
    s = system
    n, m, p = s.Phi.shape[0], s.H.shape[0], dX0.shape[1]
    N = z.shape[0]
    cov = covariance_parameters(jac)
    order = np.concatenate([np.flatnonzero(cov), np.flatnonzero(~cov)])
    pc = int(cov.sum())
    jp = {k: np.asarray(jac[k], dtype=float)[order] for k in ("Phi", "Gamma_u", "Gamma_w",
                                                            "H", "D")}
    dQ, dR = (d[order][:pc] for d in noise_derivatives(jac, p, s.Q.shape[0], m))
    dGQG = jp["Gamma_w"][:pc] @ (s.Q @ s.Gamma_w.T)
    dGQG = dGQG + dGQG.transpose(0, 2, 1) + s.Gamma_w @ dQ @ s.Gamma_w.T
    dPhi, dH, dGQG = _stack(jp["Phi"][:pc]), _stack(jp["H"][:pc]), _stack(dGQG)
    dR = _stack(0.5 * (dR + dR.transpose(0, 2, 1)))
    dGu, dD = _stack(jp["Gamma_u"]), _stack(jp["D"])
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    dX = np.ascontiguousarray(np.asarray(dX0, dtype=float)[:, order])
    dP = np.zeros((n, n, pc))
    exact = weights is None
    store = exact and want_info
    w2 = m * (m + 1) // 2
    mats = [np.array(getattr(s, k), dtype=float, order="C")
            for k in ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")]
    buf = Workspace().take          # work arrays reused across chunks
    g = np.zeros(p)
    M = np.zeros((p, p)) if want_info else None

    def chunks():
        for k0 in range(0, N, chunk):
            k1 = min(N, k0 + chunk)
            B = k1 - k0
            de = buf("de", (m, B, p))
            eps = buf("eps", (m, B, p)) if store else np.zeros((0, 0, 0))
            A = buf("A", (B * w2, pc)) if store else np.zeros((0, 0))
            if not tv_sensitivities(*mats, dPhi, dGu, dH, dD, dGQG, dR, mask, u, z, k0,
                                    k1, x, P, dX, dP, exact, store, de, eps, A, g):
                raise FilterError("innovation covariance not positive definite")
            if store:
                E = eps.reshape(m * B, p)
                M[...] += E.T @ E
                M[:pc, :pc] += A.T @ A
            yield k0, k1, de

    if exact:
        for _ in chunks():
            pass
    else:
        g, M = weigh_sensitivities(chunks(), weights[0], weights[1], pat, want_info)
    inv = np.argsort(order)
    return g[inv], (M[np.ix_(inv, inv)] if M is not None else None)


# -- thin wrappers (whole record) ---------------------------------------------------------


def run_steady_filter(system, K, masks, pat, u, z, x0):
    """:func:`steady_filter` over the record from x̄_0: returns (x̄, x̂, ν), each (N, ·)."""
    N, n, m = z.shape[0], system.Phi.shape[0], z.shape[1]
    xbar, xhat, nu = np.empty((N, n)), np.empty((N, n)), np.empty((N, m))
    steady_filter(system.Phi, system.Gamma_u, system.H, system.D, K, masks, pat, u, z, 0, N,
                  np.array(x0, dtype=float), xbar, xhat, nu)
    return xbar, xhat, nu


def run_steady_sensitivity(system, K, masks, pat, dsys, dK, u, xbar, xhat, nu, dx0=None):
    """The steady sensitivity filter over the record for one parameter: returns ∂ν (N, m).
    ``dsys`` maps Phi, Gamma_u, H, D to ∂X/∂θ_i; ``dK`` (patterns, n, m)."""
    N, n = nu.shape[0], system.Phi.shape[0]
    dX0 = (np.zeros(n) if dx0 is None else np.asarray(dx0, dtype=float))[:, None]
    mask = np.zeros(nu.shape, dtype=bool)
    mask[pat >= 0] = masks[pat[pat >= 0]]
    jac = {k: np.asarray(dsys[k], dtype=float)[None] for k in ("Phi", "Gamma_u", "H", "D")}
    return np.concatenate([de[:, :, 0].T for _, _, de in steady_sensitivity_chunks(
        system, K, np.asarray(dK)[None], masks, pat, mask, jac, u, xbar, xhat, nu, dX0, N)])


def run_tv_filter(system, mask, u, z, x0, P0):
    """:func:`tv_filter` over the record: returns (e (N, m), Σ (N, m, m), ½Σeᵀ Σ⁻¹e,
    Σ ln|Σ_k|). Raises FilterError when some Σ_k is not positive definite."""
    N, m = z.shape
    e, S = np.empty((N, m)), np.empty((N, m, m))
    quad, logdet, ok = tv_filter(system.Phi, system.Gamma_u, system.Gamma_w, system.H,
                                 system.D, system.Q, system.R, mask, u, z, 0, N,
                                 np.array(x0, dtype=float), np.array(P0, dtype=float), e, S)
    if not ok:
        raise FilterError("innovation covariance not positive definite")
    return e, S, quad, logdet
