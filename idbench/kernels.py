"""Compiled loop kernels: the one engine every method runs on (DESIGN.md "Speed").

Explicit loops in numba (``cache=True``). Conventions: time axis first; matrices
time-invariant within a maneuver; measurement patterns (which outputs are present at a
sample) are precomputed, so the kernels see per-pattern information matrices

    W_p = H_sᵀ R_s⁻¹ H_s,   L_p = Hᵀ R̃_p,   R̃_p = R_s⁻¹ embedded in m×m (zeros elsewhere)

where s selects the outputs present in pattern p. Missing cells of z hold 0.
"""
import numpy as np
from numba import njit

# -- small dense helpers (explicit loops; sizes are a few dozen at most) -----------------


@njit(cache=True)
def cholesky_inplace(A, n):
    """Lower Cholesky factor of A[:n, :n] in place; returns False if not positive definite."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / d
    for j in range(n):
        for i in range(j):
            A[i, j] = 0.0
    return True


@njit(cache=True)
def cholesky_solve_inplace(L, n, b):
    """Solve (L Lᵀ) X = b in place; b is (n,) or (n, k)."""
    if b.ndim == 1:
        for i in range(n):
            s = b[i]
            for k in range(i):
                s -= L[i, k] * b[k]
            b[i] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = b[i]
            for k in range(i + 1, n):
                s -= L[k, i] * b[k]
            b[i] = s / L[i, i]
    else:
        for c in range(b.shape[1]):
            for i in range(n):
                s = b[i, c]
                for k in range(i):
                    s -= L[i, k] * b[k, c]
                b[i, c] = s / L[i, i]
            for i in range(n - 1, -1, -1):
                s = b[i, c]
                for k in range(i + 1, n):
                    s -= L[k, i] * b[k, c]
                b[i, c] = s / L[i, i]


# -- backward information filter (MATH §2) ----------------------------------------------


@njit(cache=True)
def _measurement_part(W, L, p, D, u, z, k, e, y, S, update_S):
    """y += L_p (z_k − D u_k); S += W_p (the information update of sample k)."""
    m, n, nu = z.shape[1], y.shape[0], u.shape[1]
    for i in range(m):
        s = z[k, i]
        for j in range(nu):
            s -= D[i, j] * u[k, j]
        e[i] = s
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += L[p, i, j] * e[j]
        y[i] += s
        if update_S:
            for j in range(n):
                S[i, j] += W[p, i, j]


@njit(cache=True)
def _y_downdate(Phi, Gu, Gw, KBk, Sk, y, u, k, yp, gy, v):
    """y_{k-1|k} = Φᵀ(I − Γw K_B)ᵀ (y_{k|k} − S_{k|k} Γu u_{k-1}), in place in y."""
    n, q, nu = y.shape[0], Gw.shape[1], u.shape[1]
    for j in range(n):
        s = 0.0
        for c in range(nu):
            s += Gu[j, c] * u[k - 1, c]
        v[j] = s
    for i in range(n):
        s = y[i]
        for j in range(n):
            s -= Sk[i, j] * v[j]
        yp[i] = s
    for a in range(q):
        s = 0.0
        for j in range(n):
            s += Gw[j, a] * yp[j]
        gy[a] = s
    for j in range(n):
        s = yp[j]
        for a in range(q):
            s -= KBk[a, j] * gy[a]
        v[j] = s
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Phi[j, i] * v[j]
        y[i] = s


@njit(cache=True)
def _frozen_maps(Phi, Gu, Gw, KB, S, F, FSGu):
    """F = Φᵀ(I − Γw K_B)ᵀ and F S Γu, the constant maps of the frozen recursion."""
    n, q, nu = Phi.shape[0], Gw.shape[1], Gu.shape[1]
    X = np.eye(n)
    for l in range(n):
        for j in range(n):
            s = 0.0
            for a in range(q):
                s += KB[a, l] * Gw[j, a]
            X[l, j] -= s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for l in range(n):
                s += Phi[l, i] * X[l, j]
            F[i, j] = s
    SGu = np.zeros((n, nu))
    for i in range(n):
        for c in range(nu):
            s = 0.0
            for j in range(n):
                s += S[i, j] * Gu[j, c]
            SGu[i, c] = s
    for i in range(n):
        for c in range(nu):
            s = 0.0
            for j in range(n):
                s += F[i, j] * SGu[j, c]
            FSGu[i, c] = s


@njit(cache=True)
def backward_information(Phis, Gu, Gw, Qinv, W, L, pat, full, D, u, z, KB, slot, KBc, Kwc,
                         wB, freeze_tol):
    """Backward information filter of MATH §2 for k = N−1 … 0.

    Exact and time varying: C = Q⁻¹ + ΓwᵀS_{k|k}Γw, K_B(k−1) = C⁻¹ΓwᵀS_{k|k},
    w_B(k−1) = C⁻¹Γwᵀy_{k|k}, S_{k−1|k} = Φᵀ(S − SΓw K_B)Φ, y_{k−1|k} as :func:`_y_downdate`.
    With ``freeze_tol`` > 0 (time-invariant Φ), once S_{k|k} changes by less than
    freeze_tol·max|S| between two fully measured samples the gains are frozen (KBc, Kwc)
    and only y is propagated, O(n²) per sample, until a sample that is not fully measured
    (pattern ≠ ``full``) sends it back to the exact recursion. Gains of exact steps are
    stored in ``KB[slot[k]]``; ``slot[k]`` = −1 means the frozen gain. ``Phis`` is (1, n, n)
    or (N−1, n, n) with Φ(k) (the augmented smoother). ``pat[k]`` < 0: nothing measured.

    Returns (S_{0|0}, y_{0|0}, exact steps stored); −1 if ``KB`` ran out of room.
    """
    N, n, q, m, nu = z.shape[0], Phis.shape[1], Gw.shape[1], z.shape[1], u.shape[1]
    S = np.zeros((n, n))
    y = np.zeros(n)
    SG = np.zeros((n, q))
    C = np.zeros((q, q))
    M = np.zeros((n, n))
    T = np.zeros((n, n))
    Sprev = np.zeros((n, n))
    Sfrz = np.zeros((n, n))     # frozen S_{k|k}
    Sfrz_pred = np.zeros((n, n))  # frozen S_{k|k+1}
    F = np.zeros((n, n))
    FSGu = np.zeros((n, nu))
    yp = np.zeros(n)
    v = np.zeros(n)
    e = np.zeros(m)
    gy = np.zeros(q)
    can_freeze = freeze_tol > 0.0 and Phis.shape[0] == 1
    frozen = False
    have_prev = False
    used = 0
    for k in range(N - 1, -1, -1):
        p = pat[k]
        if frozen and p != full:
            frozen = False
            have_prev = False
            S[:, :] = Sfrz_pred
        if p >= 0:
            _measurement_part(W, L, p, D, u, z, k, e, y, S, not frozen)
        if k == 0:
            if frozen:
                S[:, :] = Sfrz
            break
        Phi = Phis[0] if Phis.shape[0] == 1 else Phis[k - 1]
        if frozen:  # w_B = K_w y;  y_{k-1|k} = F y − (F S∞ Γu) u_{k-1}, F = Φᵀ(I − Γw K_B)ᵀ
            slot[k - 1] = -1
            for a in range(q):
                s = 0.0
                for j in range(n):
                    s += Kwc[a, j] * y[j]
                wB[k - 1, a] = s
            for i in range(n):
                s = 0.0
                for j in range(n):
                    s += F[i, j] * y[j]
                for c in range(nu):
                    s -= FSGu[i, c] * u[k - 1, c]
                yp[i] = s
            y[:] = yp
            continue
        if used >= KB.shape[0]:
            return S, y, -1
        sl = used
        used += 1
        slot[k - 1] = sl
        for i in range(n):
            for a in range(q):
                s = 0.0
                for j in range(n):
                    s += S[i, j] * Gw[j, a]
                SG[i, a] = s
        for a in range(q):
            for b in range(q):
                s = Qinv[a, b]
                for j in range(n):
                    s += Gw[j, a] * SG[j, b]
                C[a, b] = s
            s = 0.0
            for j in range(n):
                s += Gw[j, a] * y[j]
            gy[a] = s
        if q > 0:
            cholesky_inplace(C, q)
            for a in range(q):
                for j in range(n):
                    KB[sl, a, j] = SG[j, a]
                wB[k - 1, a] = gy[a]
            cholesky_solve_inplace(C, q, KB[sl])
            cholesky_solve_inplace(C, q, wB[k - 1])
        converged = False
        if can_freeze and p == full:
            if have_prev:
                diff = 0.0
                big = 0.0
                for i in range(n):
                    for j in range(n):
                        diff = max(diff, abs(S[i, j] - Sprev[i, j]))
                        big = max(big, abs(S[i, j]))
                converged = diff <= freeze_tol * big
            Sprev[:, :] = S
            have_prev = True
        else:
            have_prev = False
        if converged:
            Sfrz[:, :] = S
            KBc[:, :] = KB[sl]
            for a in range(q):
                for j in range(n):
                    Kwc[a, j] = Gw[j, a]
            if q > 0:
                cholesky_solve_inplace(C, q, Kwc)
            _frozen_maps(Phi, Gu, Gw, KBc, Sfrz, F, FSGu)
        _y_downdate(Phi, Gu, Gw, KB[sl], S, y, u, k, yp, gy, v)
        # S_{k-1|k} = Φᵀ (S − SΓw K_B) Φ, symmetrized
        for i in range(n):
            for j in range(n):
                s = S[i, j]
                for a in range(q):
                    s -= SG[i, a] * KB[sl, a, j]
                M[i, j] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                for l in range(n):
                    s += M[i, l] * Phi[l, j]
                T[i, j] = s
        for i in range(n):
            for j in range(i, n):
                s = 0.0
                for l in range(n):
                    s += Phi[l, i] * T[l, j]
                S[i, j] = s
                S[j, i] = s
        if converged:
            Sfrz_pred[:, :] = S
            frozen = True
    return S, y, used


@njit(cache=True)
def forward_smoother(Phis, Gu, Gw, Hs, D, Qinv, Rt, pat, u, z, KB, slot, KBc, wB, x0,
                     xs, ws, lam, r):
    """Forward smoother and multipliers, MATH §2.

    ŵ_k = w_B(k) - K_B(k)(Φx̂_k + Γu u_k);  x̂_{k+1} = Φx̂_k + Γu u_k + Γw ŵ_k;
    r_k = R̃_p ν̂_k;  λ_k = Φᵀλ_{k+1} - Hᵀ r_k (λ_N = 0).  K_B(k) is KB[slot[k]], or the
    frozen gain KBc where slot[k] = −1; ``Phis``/``Hs`` with one slice are time invariant,
    else Φ(k), H(k).
    Returns ½Σŵᵀ Q⁻¹ŵ + ½Σν̂ᵀR⁻¹ν̂ (the x0 prior term is added by the caller).
    """
    N = z.shape[0]
    n = Phis.shape[1]
    q = Gw.shape[1]
    m = z.shape[1]
    nu = u.shape[1]
    tv_phi = Phis.shape[0] > 1
    tv_h = Hs.shape[0] > 1
    Phi = Phis[0]
    H = Hs[0]
    a = np.zeros(n)
    e = np.zeros(m)
    x = x0.copy()
    cost = 0.0
    for k in range(N):
        if tv_h:
            H = Hs[k]
        for i in range(n):
            xs[k, i] = x[i]
        p = pat[k]
        if p >= 0:
            for i in range(m):
                s = z[k, i]
                for j in range(n):
                    s -= H[i, j] * x[j]
                for j in range(nu):
                    s -= D[i, j] * u[k, j]
                e[i] = s
            for i in range(m):
                s = 0.0
                for j in range(m):
                    s += Rt[p, i, j] * e[j]
                r[k, i] = s
                cost += 0.5 * e[i] * s
        else:
            for i in range(m):
                r[k, i] = 0.0
        if k == N - 1:
            break
        if tv_phi:
            Phi = Phis[k]
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * x[j]
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            a[i] = s
        sl = slot[k]
        K = KBc if sl < 0 else KB[sl]
        for b in range(q):
            s = wB[k, b]
            for j in range(n):
                s -= K[b, j] * a[j]
            ws[k, b] = s
        for b in range(q):
            s = 0.0
            for c in range(q):
                s += Qinv[b, c] * ws[k, c]
            cost += 0.5 * ws[k, b] * s
        for i in range(n):
            s = a[i]
            for b in range(q):
                s += Gw[i, b] * ws[k, b]
            x[i] = s
    # λ_k = Φᵀλ_{k+1} − Hᵀ r_k, accumulated row by row (contiguous rows of Φ and H)
    for i in range(n):
        a[i] = 0.0
    for k in range(N - 1, -1, -1):
        if tv_h:
            H = Hs[k]
        for i in range(n):
            x[i] = 0.0
        if k < N - 1:
            if tv_phi:
                Phi = Phis[k]
            for j in range(n):
                lj = a[j]
                for i in range(n):
                    x[i] += Phi[j, i] * lj
        for j in range(m):
            rj = r[k, j]
            for i in range(n):
                x[i] -= H[j, i] * rj
        for i in range(n):
            a[i] = x[i]
            lam[k, i] = x[i]
    return cost


# -- Kalman filter (time-varying, predictor/corrector, missing channels) -----------------


@njit(cache=True)
def kalman_filter(Phi, Gu, Gw, H, D, Q, R, mask, u, z, x0, P0, xpred, xfilt):
    """Time-varying Kalman filter from (x̄_0, P_0); Joseph-form covariance update.

    Returns (½Σ eᵀΣ⁻¹e, Σ ln|Σ_k|, number of scalar measurements). Innovations use the
    outputs present at each sample (per channel).
    """
    N = z.shape[0]
    n = Phi.shape[0]
    m = z.shape[1]
    nu = u.shape[1]
    q = Gw.shape[1]
    P = P0.copy()
    x = x0.copy()
    GQG = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for a in range(q):
                for b in range(q):
                    s += Gw[i, a] * Q[a, b] * Gw[j, b]
            GQG[i, j] = s
    idx = np.zeros(m, dtype=np.int64)
    Sig = np.zeros((m, m))
    PHt = np.zeros((n, m))
    e = np.zeros(m)
    IKH = np.zeros((n, n))
    T = np.zeros((n, n))
    quad = 0.0
    logdet = 0.0
    count = 0
    for k in range(N):
        for i in range(n):
            xpred[k, i] = x[i]
        ms = 0
        for i in range(m):
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if ms > 0:
            for a in range(ms):
                i = idx[a]
                s = z[k, i]
                for j in range(n):
                    s -= H[i, j] * x[j]
                for j in range(nu):
                    s -= D[i, j] * u[k, j]
                e[a] = s
                for j in range(n):
                    t = 0.0
                    for l in range(n):
                        t += P[j, l] * H[i, l]
                    PHt[j, a] = t
            for a in range(ms):
                for b in range(ms):
                    s = R[idx[a], idx[b]]
                    for j in range(n):
                        s += H[idx[a], j] * PHt[j, b]
                    Sig[a, b] = s
            if not cholesky_inplace(Sig, ms):
                return np.inf, np.inf, count
            for a in range(ms):
                logdet += 2.0 * np.log(Sig[a, a])
            # K = P Hᵀ Σ⁻¹ : solve Σ Kᵀ = H P
            Kt = np.zeros((ms, n))
            for a in range(ms):
                for j in range(n):
                    Kt[a, j] = PHt[j, a]
            cholesky_solve_inplace(Sig, ms, Kt)
            w = e[:ms].copy()
            cholesky_solve_inplace(Sig, ms, w)
            for a in range(ms):
                quad += 0.5 * e[a] * w[a]
            count += ms
            for j in range(n):
                s = x[j]
                for a in range(ms):
                    s += Kt[a, j] * e[a]
                x[j] = s
            # Joseph form: P = (I-KH) P (I-KH)ᵀ + K R Kᵀ
            for i in range(n):
                for j in range(n):
                    s = 1.0 if i == j else 0.0
                    for a in range(ms):
                        s -= Kt[a, i] * H[idx[a], j]
                    IKH[i, j] = s
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for l in range(n):
                        s += IKH[i, l] * P[l, j]
                    T[i, j] = s
            for i in range(n):
                for j in range(i, n):
                    s = 0.0
                    for l in range(n):
                        s += T[i, l] * IKH[j, l]
                    for a in range(ms):
                        for b in range(ms):
                            s += Kt[a, i] * R[idx[a], idx[b]] * Kt[b, j]
                    P[i, j] = s
                    P[j, i] = s
        for i in range(n):
            xfilt[k, i] = x[i]
        if k == N - 1:
            break
        xn = np.zeros(n)
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * x[j]
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            xn[i] = s
        x[:] = xn
        for i in range(n):
            for j in range(n):
                s = 0.0
                for l in range(n):
                    s += Phi[i, l] * P[l, j]
                T[i, j] = s
        for i in range(n):
            for j in range(i, n):
                s = GQG[i, j]
                for l in range(n):
                    s += T[i, l] * Phi[j, l]
                P[i, j] = s
                P[j, i] = s
    return quad, logdet, count
