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

Each has an analytic sensitivity filter for one parameter (one pass through the data per
parameter); the perturbation variant reuses the filter kernels at θ + δe_i. Sensitivity
kernels run on a time range [k0, k1) with their state carried in arrays, so a caller can
interleave parameters over time chunks (bounded memory for the information matrix); their
outputs are indexed k − k0, the nominal inputs absolutely.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .kernels import cholesky_inplace as _chol
from .kernels import covariance_predict, joseph_update
from .linalg import sym
from scipy.linalg import (LinAlgError, cho_factor, cho_solve, solve_discrete_are,
                          solve_discrete_lyapunov, solve_triangular)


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
def steady_sensitivity(Phi, H, K, masks, pat, dPhi, dGu, dH, dD, dK, u, xbar, xhat, nu,
                       k0, k1, dx, de):
    """Sensitivity filter of one parameter for the steady-state filter (docs/methods.md §3):

        ∂ν_k = −∂H x̄_k − H∂x̄_k − ∂D u_k ;  ∂x̂_k = ∂x̄_k + ∂K_p ν_k + K_p ∂ν_k ;
        ∂x̄_{k+1} = Φ∂x̂_k + ∂Φ x̂_k + ∂Γu u_k

    ``xbar``, ``xhat``, ``nu`` are the nominal filter's (absolute index); ``dK`` (patterns,
    n, m) the gain derivatives; ``dx`` carries ∂x̄ (∂x̄_0 = 0, or e_l for an initial-state
    parameter). Writes ∂ν_k at de[k − k0] (0 on missing channels).
    """
    n = Phi.shape[0]
    m = H.shape[0]
    nu_ = u.shape[1]
    dxh = np.zeros(n)
    for k in range(k0, k1):
        j = k - k0
        p = pat[k]
        if p >= 0:
            for i in range(m):
                if masks[p, i]:
                    s = 0.0
                    for l in range(n):
                        s -= dH[i, l] * xbar[k, l] + H[i, l] * dx[l]
                    for c in range(nu_):
                        s -= dD[i, c] * u[k, c]
                    de[j, i] = s
                else:
                    de[j, i] = 0.0
            for i in range(n):
                s = dx[i]
                for a in range(m):
                    s += dK[p, i, a] * nu[k, a] + K[p, i, a] * de[j, a]
                dxh[i] = s
        else:
            for i in range(m):
                de[j, i] = 0.0
            for i in range(n):
                dxh[i] = dx[i]
        for i in range(n):
            s = 0.0
            for l in range(n):
                s += Phi[i, l] * dxh[l] + dPhi[i, l] * xhat[k, l]
            for c in range(nu_):
                s += dGu[i, c] * u[k, c]
            dx[i] = s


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
def tv_sensitivity(Phi, Gu, Gw, H, D, Q, R, dPhi, dGu, dGw, dH, dD, dcov, mask, u, z,
                   k0, k1, x, P, dx, dP, de, dS):
    """Exact sensitivity filter of one parameter for the time-varying filter.

    Re-runs the nominal recursion (``x``, ``P`` carried, as in :func:`tv_filter`) beside its
    derivative (``dx``, ``dP`` carried; ∂P_0 = 0):

        ∂e = −∂H_s x̄ − H_s∂x̄ − ∂D_s u ;  ∂Σ = ∂H_sPH_sᵀ + H_s∂PH_sᵀ + H_sP∂H_sᵀ ;
        ∂K = (∂PH_sᵀ + P∂H_sᵀ − K∂Σ)Σ⁻¹ ;  ∂x̂ = ∂x̄ + ∂Ke + K∂e ;
        ∂P_u = ∂P − ∂K H_sP − PH_sᵀ∂Kᵀ − K∂ΣKᵀ ;
        ∂x̄' = ∂Φx̂ + Φ∂x̂ + ∂Γu u ;  ∂P' = ∂ΦP_uΦᵀ + ΦP_u∂Φᵀ + Φ∂P_uΦᵀ + ∂(ΓwQΓwᵀ)

    (the derivative of docs/methods.md §3's steady relations without the limit). ``dcov`` False: the
    parameter moves no covariance (∂Φ = ∂Γw = ∂H = 0), so ∂P, ∂Σ, ∂K vanish and are
    skipped. Writes ∂e, ∂Σ at k − k0 in channel positions. Returns False if Σ is not PD.
    """
    N = z.shape[0]
    n = Phi.shape[0]
    m = H.shape[0]
    nu_ = u.shape[1]
    q = Gw.shape[1]
    GQG = np.zeros((n, n))
    dGQG = np.zeros((n, n))
    for i in range(n):
        for l in range(n):
            s = 0.0
            t = 0.0
            for a in range(q):
                for b in range(q):
                    s += Gw[i, a] * Q[a, b] * Gw[l, b]
                    t += dGw[i, a] * Q[a, b] * Gw[l, b] + Gw[i, a] * Q[a, b] * dGw[l, b]
            GQG[i, l] = s
            dGQG[i, l] = t
    idx = np.zeros(m, dtype=np.int64)
    PHt = np.zeros((n, m))
    dPHt = np.zeros((n, m))
    L = np.zeros((m, m))
    dSig = np.zeros((m, m))
    Kt = np.zeros((m, n))
    dKt = np.zeros((m, n))
    dSK = np.zeros((m, n))
    ee = np.zeros(m)
    dee = np.zeros(m)
    xh = np.zeros(n)
    dxh = np.zeros(n)
    IKH = np.zeros((n, n))
    T = np.zeros((n, n))
    Pu = np.zeros((n, n))
    KR = np.zeros((n, m))
    dPu = np.zeros((n, n))
    for k in range(k0, k1):
        j = k - k0
        ms = 0
        for i in range(m):
            de[j, i] = 0.0
            for l in range(m):
                dS[j, i, l] = 0.0
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if ms > 0:
            for a in range(ms):
                i = idx[a]
                s = z[k, i]
                t = 0.0
                for l in range(n):
                    s -= H[i, l] * x[l]
                    t -= dH[i, l] * x[l] + H[i, l] * dx[l]
                for c in range(nu_):
                    s -= D[i, c] * u[k, c]
                    t -= dD[i, c] * u[k, c]
                ee[a] = s
                dee[a] = t
                de[j, i] = t
                for r_ in range(n):
                    s = 0.0
                    t = 0.0
                    for l in range(n):
                        s += P[r_, l] * H[i, l]
                        if dcov:
                            t += dP[r_, l] * H[i, l] + P[r_, l] * dH[i, l]
                    PHt[r_, a] = s
                    dPHt[r_, a] = t
            for a in range(ms):
                for b in range(a, ms):
                    s = R[idx[a], idx[b]]
                    for l in range(n):
                        s += H[idx[a], l] * PHt[l, b]
                    L[a, b] = s
                    L[b, a] = s
            if dcov:
                for a in range(ms):
                    for b in range(a, ms):
                        s = 0.0
                        for l in range(n):
                            s += (dH[idx[a], l] * PHt[l, b] + H[idx[a], l] * dPHt[l, b]
                                  + dH[idx[b], l] * PHt[l, a] + H[idx[b], l] * dPHt[l, a])
                        dSig[a, b] = 0.5 * s
                        dSig[b, a] = 0.5 * s
                        dS[j, idx[a], idx[b]] = 0.5 * s
                        dS[j, idx[b], idx[a]] = 0.5 * s
            if not _chol(L, ms):
                return False
            for a in range(ms):
                for r_ in range(n):
                    Kt[a, r_] = PHt[r_, a]
            _lsolve(L, ms, Kt[:ms])
            _ltsolve(L, ms, Kt[:ms])       # Kᵀ = Σ⁻¹ H_s P
            if dcov:
                for a in range(ms):
                    for r_ in range(n):
                        s = 0.0
                        for b in range(ms):
                            s += dSig[a, b] * Kt[b, r_]
                        dSK[a, r_] = s             # ∂Σ Kᵀ
                        dKt[a, r_] = dPHt[r_, a] - s
                _lsolve(L, ms, dKt[:ms])
                _ltsolve(L, ms, dKt[:ms])  # ∂Kᵀ = Σ⁻¹(∂PH_sᵀ + P∂H_sᵀ − K∂Σ)ᵀ
            for r_ in range(n):
                s = x[r_]
                t = dx[r_]
                for a in range(ms):
                    s += Kt[a, r_] * ee[a]
                    t += Kt[a, r_] * dee[a]
                    if dcov:
                        t += dKt[a, r_] * ee[a]
                xh[r_] = s
                dxh[r_] = t
            joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, Pu)
            if dcov:
                for r_ in range(n):
                    for c in range(r_, n):
                        s = dP[r_, c]
                        for a in range(ms):
                            s -= (dKt[a, r_] * PHt[c, a] + PHt[r_, a] * dKt[a, c]
                                  + Kt[a, r_] * dSK[a, c])
                        dPu[r_, c] = s
                        dPu[c, r_] = s
        else:
            for r_ in range(n):
                xh[r_] = x[r_]
                dxh[r_] = dx[r_]
                for c in range(n):
                    Pu[r_, c] = P[r_, c]
                    dPu[r_, c] = dP[r_, c]
        if k == N - 1:
            break
        for r_ in range(n):
            s = 0.0
            t = 0.0
            for l in range(n):
                s += Phi[r_, l] * xh[l]
                t += Phi[r_, l] * dxh[l] + dPhi[r_, l] * xh[l]
            for c in range(nu_):
                s += Gu[r_, c] * u[k, c]
                t += dGu[r_, c] * u[k, c]
            x[r_] = s
            dx[r_] = t
        covariance_predict(Phi, Pu, GQG, T, P)
        if dcov:
            # ∂P' = ∂Φ P_u Φᵀ + Φ P_u ∂Φᵀ + Φ ∂P_u Φᵀ + ∂(ΓwQΓwᵀ);  T = Φ P_u already
            for r_ in range(n):
                for c in range(n):
                    s = 0.0
                    for l in range(n):
                        s += Phi[r_, l] * dPu[l, c]
                    IKH[r_, c] = s          # reuse: Φ ∂P_u
            for r_ in range(n):
                for c in range(r_, n):
                    s = dGQG[r_, c]
                    for l in range(n):
                        s += (dPhi[r_, l] * T[c, l] + T[r_, l] * dPhi[c, l]
                              + IKH[r_, l] * Phi[c, l])
                    dP[r_, c] = s
                    dP[c, r_] = s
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


def steady_derivatives(ss, system, jac):
    """∂P_i from the discrete Lyapunov equation ∂P = A_f∂PA_fᵀ + C_i (docs/methods.md §3), with

        C = ∂ΦP_uΦᵀ + ΦP_u∂Φᵀ − Φ(P_u∂HᵀKᵀ + K∂HP_u)Φᵀ + ∂(ΓwQΓwᵀ)     (∂R = 0: R is known)

    and ∂R̄_i = ∂HPHᵀ + H∂PHᵀ + HP∂Hᵀ. ``jac`` as returned by Model.system. Returns
    (∂P, ∂R̄), arrays (p, n, n), (p, m, m).
    """
    Phi, Gw, H, Q = system.Phi, system.Gamma_w, system.H, system.Q
    P, Pu, K = ss.P, ss.Pu, ss.K
    p = jac["Phi"].shape[0]
    n, m = Phi.shape[0], H.shape[0]
    dP = np.zeros((p, n, n))
    dRbar = np.zeros((p, m, m))
    for i in range(p):
        dPhi, dGw, dH = jac["Phi"][i], jac["Gamma_w"][i], jac["H"][i]
        if not (np.any(dPhi) or np.any(dGw) or np.any(dH)):
            continue
        dGQG = dGw @ Q @ Gw.T
        C = (dPhi @ Pu @ Phi.T - Phi @ (Pu @ dH.T @ K.T) @ Phi.T + dGQG)
        C = C + C.T
        dP[i] = sym(solve_discrete_lyapunov(ss.Af, C))
        dHPH = dH @ P @ H.T
        dRbar[i] = sym(dHPH + dHPH.T + H @ dP[i] @ H.T)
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


# -- thin wrappers (whole record) ---------------------------------------------------------


def run_steady_filter(system, K, masks, pat, u, z, x0):
    """:func:`steady_filter` over the record from x̄_0: returns (x̄, x̂, ν), each (N, ·)."""
    N, n, m = z.shape[0], system.Phi.shape[0], z.shape[1]
    xbar, xhat, nu = np.empty((N, n)), np.empty((N, n)), np.empty((N, m))
    steady_filter(system.Phi, system.Gamma_u, system.H, system.D, K, masks, pat, u, z, 0, N,
                  np.array(x0, dtype=float), xbar, xhat, nu)
    return xbar, xhat, nu


def run_steady_sensitivity(system, K, masks, pat, dsys, dK, u, xbar, xhat, nu, dx0=None):
    """:func:`steady_sensitivity` over the record for one parameter: returns ∂ν (N, m).
    ``dsys`` maps Phi, Gamma_u, H, D to ∂X/∂θ_i; ``dK`` (patterns, n, m)."""
    N, n, m = nu.shape[0], system.Phi.shape[0], nu.shape[1]
    dx = np.zeros(n) if dx0 is None else np.array(dx0, dtype=float)
    de = np.empty((N, m))
    steady_sensitivity(system.Phi, system.H, K, masks, pat, dsys["Phi"], dsys["Gamma_u"],
                       dsys["H"], dsys["D"], dK, u, xbar, xhat, nu, 0, N, dx, de)
    return de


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
