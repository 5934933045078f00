"""Compiled loop kernels: the one engine every method runs on (docs/methods.md §15).

Explicit loops in numba (``cache=True``). Conventions: time axis first; matrices
time-invariant within a maneuver; measurement patterns (which outputs are present at a
sample) are precomputed, so the kernels see per-pattern information matrices

    W_p = H_sᵀ R_s⁻¹ H_s,   L_p = Hᵀ R̃_p,   R̃_p = R_s⁻¹ embedded in m×m (zeros elsewhere)

where s selects the outputs present in pattern p. Missing cells of z hold 0.
"""
from typing import NamedTuple

import numpy as np
from numba import njit


# -- the smoothing kernels' arguments, grouped by role (numba takes NamedTuples of arrays and
# scalars; each kernel unpacks them on its first lines) ------------------------------------


class Dynamics(NamedTuple):
    """The state equation x_{k+1} = Φx_k + Γu u_k + Γw w_k and Q⁻¹. ``Phi`` is (n, n), or
    for the time-varying kernels (1, n, n) / (N−1, n, n) with Φ(k)."""
    Phi: np.ndarray
    Gamma_u: np.ndarray
    Gamma_w: np.ndarray
    Qinv: np.ndarray


class Information(NamedTuple):
    """The measurements in information form, per pattern (module docstring): W_p, L_p, the
    feed-through D, the pattern of each sample (< 0: nothing measured) and ``full``, the
    index of the all-outputs pattern (−2: none)."""
    W: np.ndarray
    L: np.ndarray
    D: np.ndarray
    pat: np.ndarray
    full: int


class Measurement(NamedTuple):
    """The measurement equation for the forward kernels: H (or a stack H(k)), D, R̃_p, the
    pattern of each sample, and how :func:`forward_states` weighs residuals (``rmode``, one
    of WEIGHT_*; ``rdiag`` the diagonal of R̃_0 for WEIGHT_DIAGONAL)."""
    H: np.ndarray
    D: np.ndarray
    Rt: np.ndarray
    pat: np.ndarray
    rdiag: np.ndarray
    rmode: int


class Record(NamedTuple):
    """The maneuver: inputs u (N, nu) and measurements z (N, m), missing cells 0."""
    u: np.ndarray
    z: np.ndarray


class Gains(NamedTuple):
    """The backward pass's gains (filled by the backward kernels, read by the forward ones):
    K_B(k) = KB[slot[k]] (KBc where slot[k] = −1), w_B, the frozen w_B map K_w = Kwc."""
    KB: np.ndarray
    wB: np.ndarray
    slot: np.ndarray
    KBc: np.ndarray
    Kwc: np.ndarray


class Rows(NamedTuple):
    """What :func:`backward_filter` leaves per sample: Y[k] = y_{k|k}, srow[k] (−1: S∞,
    ≥ 0: index of a stored S_{k|k} in Sck, −2: neither) and S0 = S_{0|0}."""
    Y: np.ndarray
    srow: np.ndarray
    Sck: np.ndarray
    S0: np.ndarray


class Pivots(NamedTuple):
    """What the log-determinant and its adjoint (docs/methods.md §7) need from each exact
    step of :func:`backward_filter`, by slot: ``M`` (room, n, n) ← M_k = S_{k|k} − S_{k|k}ΓwK_B
    (a single slot (1, n, n): M_k is not kept, that slot is overwritten),
    ``Ci`` (room, q, q) ← C_k⁻¹, ``ld`` (room,) ← ln|C_k|, and ``first`` (1,) ← the slot of
    the step whose gains froze (−1: none)."""
    M: np.ndarray
    Ci: np.ndarray
    ld: np.ndarray
    first: np.ndarray


class FrozenMaps(NamedTuple):
    """The frozen recursion's constants filled by :func:`backward_filter`: S∞, Fᵀ, F S∞ Γu."""
    Sinf: np.ndarray
    FT: np.ndarray
    FSGu: np.ndarray


class ChunkMaps(NamedTuple):
    """:func:`forward_states`' chunk-product maps A_sᵀ, ``UT``, ``MT``, ``XT`` and whether
    any sample froze."""
    AsT: np.ndarray
    UT: np.ndarray
    MT: np.ndarray
    XT: np.ndarray
    frozen: bool


class Trajectory(NamedTuple):
    """The forward kernels' outputs: x̂ (N, n), ŵ (N−1, q), λ (N, n), r (N, m)."""
    x: np.ndarray
    w: np.ndarray
    lam: np.ndarray
    r: np.ndarray


# -- small dense helpers (explicit loops; sizes are a few dozen at most) -----------------
# Also used by idbench/filtering.py and methods/em.py. numba's on-disk cache is keyed on the
# caller's own file: after editing these helpers, delete the __pycache__ folders (a fresh
# install or checkout has none).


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


@njit(cache=True)
def joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, out):
    """Joseph form P⁺ = (I − K H_s) P (I − K H_s)ᵀ + K R_ss Kᵀ, symmetrized, into ``out``
    (may be P itself). Kt is Kᵀ (ms rows), idx the ms measured channels; IKH, T (n×n) and
    KR (n×m) are work arrays. K R_ss first: O(n m²) instead of O(n² m²)."""
    n = P.shape[0]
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
        for b in range(ms):
            s = 0.0
            for a in range(ms):
                s += Kt[a, i] * R[idx[a], idx[b]]
            KR[i, b] = s
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for l in range(n):
                s += T[i, l] * IKH[j, l]
            for b in range(ms):
                s += KR[i, b] * Kt[b, j]
            out[i, j] = s
            out[j, i] = s


@njit(cache=True)
def covariance_predict(Phi, P, GQG, T, out):
    """P⁺ = Φ P Φᵀ + Γw Q Γwᵀ, symmetrized, into ``out`` (may be P); T (n×n) is work."""
    n = P.shape[0]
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
            out[i, j] = s
            out[j, i] = s


@njit(cache=True)
def riccati_converged(S, Sprev, tol, check, have_prev):
    """The freezing test of the backward Riccati recursions (:func:`backward_information`,
    :func:`backward_filter`): on a sample where it may freeze (``check``: all outputs
    measured, freezing allowed), has S_{k|k} changed by at most tol·max|S| since the
    previous such sample? Sprev takes S. Returns (converged, have_prev)."""
    if not check:
        return False, False
    converged = False
    if have_prev:
        diff = 0.0
        big = 0.0
        for i in range(S.shape[0]):
            for j in range(S.shape[1]):
                diff = max(diff, abs(S[i, j] - Sprev[i, j]))
                big = max(big, abs(S[i, j]))
        converged = diff <= tol * big
    Sprev[:, :] = S
    return converged, True


# -- backward information filter (docs/methods.md §2) ----------------------------------------------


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
def backward_information(dyn, info, rec, gains, freeze_tol):
    """Backward information filter of docs/methods.md §2 for k = N−1 … 0.

    Exact and time varying: C = Q⁻¹ + ΓwᵀS_{k|k}Γw, K_B(k−1) = C⁻¹ΓwᵀS_{k|k},
    w_B(k−1) = C⁻¹Γwᵀy_{k|k}, S_{k−1|k} = Φᵀ(S − SΓw K_B)Φ, y_{k−1|k} as :func:`_y_downdate`.
    With ``freeze_tol`` > 0 (time-invariant Φ), once S_{k|k} changes by less than
    freeze_tol·max|S| between two fully measured samples the gains are frozen (KBc, Kwc)
    and only y is propagated, O(n²) per sample, until a sample that is not fully measured
    (pattern ≠ ``full``) sends it back to the exact recursion. Gains of exact steps are
    stored in ``KB[slot[k]]``; ``slot[k]`` = −1 means the frozen gain. ``Phis`` is (1, n, n)
    or (N−1, n, n) with Φ(k) (the augmented smoother). ``pat[k]`` < 0: nothing measured.

    Returns (S_{0|0}, y_{0|0}, exact steps stored); −1 if ``KB`` ran out of room.
    ``dyn`` :class:`Dynamics`, ``info`` :class:`Information`, ``rec`` :class:`Record`,
    ``gains`` :class:`Gains` (filled; wB (N−1, q) by step).
    """
    Phis, Gu, Gw, Qinv = dyn.Phi, dyn.Gamma_u, dyn.Gamma_w, dyn.Qinv
    W, L, D, pat, full = info.W, info.L, info.D, info.pat, info.full
    u, z = rec.u, rec.z
    KB, wB, slot, KBc, Kwc = gains.KB, gains.wB, gains.slot, gains.KBc, gains.Kwc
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
        converged, have_prev = riccati_converged(S, Sprev, freeze_tol,
                                                 can_freeze and p == full, have_prev)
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
def forward_smoother(dyn, meas, rec, gains, x0, out):
    """Forward smoother and multipliers, docs/methods.md §2.

    ŵ_k = w_B(k) - K_B(k)(Φx̂_k + Γu u_k);  x̂_{k+1} = Φx̂_k + Γu u_k + Γw ŵ_k;
    r_k = R̃_p ν̂_k;  λ_k = Φᵀλ_{k+1} - Hᵀ r_k (λ_N = 0).  K_B(k) is KB[slot[k]], or the
    frozen gain KBc where slot[k] = −1; ``Phis``/``Hs`` with one slice are time invariant,
    else Φ(k), H(k).
    Returns ½Σŵᵀ Q⁻¹ŵ + ½Σν̂ᵀR⁻¹ν̂ (the x0 prior term is added by the caller).
    ``dyn`` :class:`Dynamics`, ``meas`` :class:`Measurement` (rdiag, rmode unused),
    ``rec`` :class:`Record`, ``gains`` :class:`Gains`, ``out`` :class:`Trajectory` (filled).
    """
    Phis, Gu, Gw, Qinv = dyn.Phi, dyn.Gamma_u, dyn.Gamma_w, dyn.Qinv
    Hs, D, Rt, pat = meas.H, meas.D, meas.Rt, meas.pat
    u, z = rec.u, rec.z
    KB, slot, KBc, wB = gains.KB, gains.slot, gains.KBc, gains.wB
    xs, ws, lam, r = out.x, out.w, out.lam, out.r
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
    KR = np.zeros((n, m))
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
            joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, P)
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
        covariance_predict(Phi, P, GQG, T, P)
    return quad, logdet, count



# -- time-invariant engine: recursions in loops, everything else BLAS on cached chunks ----
#
# Only y (backward), x̂ (forward) and λ on exact samples are recursions. Every other
# per-sample product is a matrix product over a chunk of CHUNK samples (numba's np.dot →
# BLAS dgemm) while the chunk is in cache: the increments d_k, the forward inputs g_k,
# ν_k, λ_k = S∞x̂_k − y_{k|k}, ŵ_k = −QΓwᵀλ_{k+1} and all gradient matrices at once.
# Flops per sample (n states, m outputs, nu inputs, q noises; a multiply-add counts 2;
# c_r = m for a diagonal R, 2m² otherwise; idbench.perf.flops uses the same formulas):
#
#   backward_filter       frozen: 2n² (recursion) + 2nm + 2n·nu (d_k)
#                         exact:  4n³ + 4n²q + 4nq² + q³/3 + 5n² + 4nq + 2n·nu + 2m·nu + 2nm
#   forward_states        all:    2nu(n+m) (u products) + 2n(m+n) (x̂ [Hᵀ | S∞]) + c_r + 2m
#                         frozen: + 2n² (recursion) + 2n² (g_k = (ΓwK_w) y_{k+1|k+1} part)
#                         exact:  + 2n² + 2n·nu + 4nq
#   multipliers_gradient  all:    2nq (ŵ) + 2(n+m)(n+nu+q) (G, one product)
#                         exact:  + 2n² + 2nm (λ recursion) or 2n² (anchor)


@njit(cache=True)
def _chol_solve_rows(L, q, B):
    """B ← (L Lᵀ)⁻¹ B for B (q, c): forward then back substitution, each row update one
    axpy over the c columns (vectorizable; c ≫ q here)."""
    c = B.shape[1]
    for i in range(q):
        for k in range(i):
            lik = L[i, k]
            for j in range(c):
                B[i, j] -= lik * B[k, j]
        d = 1.0 / L[i, i]
        for j in range(c):
            B[i, j] *= d
    for i in range(q - 1, -1, -1):
        for k in range(i + 1, q):
            lki = L[k, i]
            for j in range(c):
                B[i, j] -= lki * B[k, j]
        d = 1.0 / L[i, i]
        for j in range(c):
            B[i, j] *= d


@njit(cache=True)
def _exact_downdate(Phi, Gu, Gw, Qinv, S, y, u, k, KBs, wBs, Kw, SG, C, M, T, v, yp, gy, Ci=None,
                    KI=None):
    """One exact step k → k−1 of docs/methods.md §2, in place:

        C = Q⁻¹ + ΓwᵀSΓw (Cholesky);  K_B = C⁻¹ΓwᵀS → KBs;  w_B = C⁻¹Γwᵀy → wBs;
        y ← Φᵀ(I − ΓwK_B)ᵀ(y − SΓu u_{k−1});  S ← Φᵀ(S − SΓwK_B)Φ (symmetrized).

    ``Kw`` (q, n) receives C⁻¹Γwᵀ when it has rows (the frozen w_B map); ``Ci`` (q, q),
    when given, receives C⁻¹ (symmetrized), K_B and C⁻¹ from one solve with [ΓwᵀS | I] in
    ``KI`` (q, n + q) (the same K_B: the columns are solved independently); None (the
    default) compiles without that branch. On return C holds its Cholesky factor. Loops run
    with
    contiguous innermost axes (vectorizable); the matrix products are BLAS calls.
    Returns False if C is not positive definite.
    """
    n, q, nu = S.shape[0], Gw.shape[1], u.shape[1]
    if q > 0:
        np.dot(S, Gw, SG)             # S Γw
        np.dot(Gw.T, SG, C)           # Γwᵀ S Γw
    for a in range(q):
        for b in range(q):
            C[a, b] += Qinv[a, b]
        gy[a] = 0.0
    for j in range(n):
        yj = y[j]
        for a in range(q):
            gy[a] += Gw[j, a] * yj
    if q > 0:
        if not cholesky_inplace(C, q):
            return False
        if Ci is not None:
            for a in range(q):
                for j in range(n):
                    KI[a, j] = SG[j, a]
                for b in range(q):
                    KI[a, n + b] = 1.0 if a == b else 0.0
            _chol_solve_rows(C, q, KI)
            for a in range(q):
                for j in range(n):
                    KBs[a, j] = KI[a, j]
                for b in range(q):
                    Ci[a, b] = 0.5 * (KI[a, n + b] + KI[b, n + a])
        else:
            for a in range(q):
                for j in range(n):
                    KBs[a, j] = SG[j, a]
            _chol_solve_rows(C, q, KBs)
        for a in range(q):
            wBs[a] = gy[a]
        cholesky_solve_inplace(C, q, wBs)
        if Kw.shape[0] > 0:
            for a in range(q):
                for j in range(n):
                    Kw[a, j] = Gw[j, a]
            _chol_solve_rows(C, q, Kw)
    # y: yp = y − S Γu u_{k−1};  v = yp − K_Bᵀ(Γwᵀ yp);  y = Φᵀ v
    for j in range(n):
        s = 0.0
        for c in range(nu):
            s += Gu[j, c] * u[k - 1, c]
        v[j] = s
    for i in range(n):
        s = y[i]
        for j in range(n):
            s -= S[i, j] * v[j]
        yp[i] = s
    for a in range(q):
        s = 0.0
        for j in range(n):
            s += Gw[j, a] * yp[j]
        gy[a] = s
    for j in range(n):
        v[j] = yp[j]
    for a in range(q):
        ga = gy[a]
        for j in range(n):
            v[j] -= KBs[a, j] * ga
    for i in range(n):
        y[i] = 0.0
    for l in range(n):
        vl = v[l]
        for i in range(n):
            y[i] += Phi[l, i] * vl
    # S: M = S − SΓw K_B;  T = M Φ;  S = Φᵀ T
    if q > 0:
        np.dot(SG, KBs, M)
        for i in range(n):
            for j in range(n):
                M[i, j] = S[i, j] - M[i, j]
    else:
        M[:, :] = S
    np.dot(M, Phi, T)
    np.dot(Phi.T, T, S)
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = s
            S[j, i] = s
    return True


@njit(cache=True)
def _add_increment(L, D, p, z, u, k, e, y):
    """y += L_p(z_k − D u_k) (2m·nu + 2nm flops)."""
    m, n, nu = z.shape[1], y.shape[0], u.shape[1]
    for i in range(m):
        s = z[k, i]
        for c in range(nu):
            s -= D[i, c] * u[k, c]
        e[i] = s
    for j in range(m):
        ej = e[j]
        for i in range(n):
            y[i] += L[p, i, j] * ej


@njit(cache=True)
def backward_filter(dyn, info, rec, gains, rows, maps, freeze_tol, every, chunk, piv=None,
                    Sk=None):
    """Backward information filter of docs/methods.md §2, time-invariant matrices, k = N−1 … 0.

    Exact steps as :func:`_exact_downdate`, gains in KB[slot[k]], w_B(k) in wB[slot[k]];
    the increment y += L_p(z_k − D u_k), S += W_p of a measured sample. With
    ``freeze_tol`` > 0, once S_{k|k} changes by less than freeze_tol·max|S| between two
    fully measured samples the gains freeze (S∞, K_B, K_w = C⁻¹Γwᵀ, F = Φᵀ(I − ΓwK_B)ᵀ,
    F S∞ Γu: computed once, reused after later re-convergence; slot[k] = −1) and only

        y_{k|k} = F y_{k+1|k+1} + d_k,   d_k = L(z_k − D u_k) − F S∞ Γu u_k

    runs, d from two BLAS products per chunk (z Lᵀ − u (LD + FS∞Γu)ᵀ), until a sample that
    is not fully measured sends it back to the exact recursion. Writes Y[k] = y_{k|k}
    and srow[k]: −1 where S_{k|k} = S∞, the index of a stored S_{k|k} in Sck on every
    ``every``-th exact row and k = 0, −2 otherwise (see :func:`multipliers_gradient`).
    ``FT`` receives Fᵀ. S0 ← S_{0|0}.

    Returns (exact steps, checkpoints, 1 if any sample froze); first −1 when KB or Sck ran
    out of room, −2 when C is not positive definite. ``dyn`` :class:`Dynamics` (Φ (n, n)),
    ``info`` :class:`Information`, ``rec`` :class:`Record`; filled: ``gains``
    :class:`Gains` (wB by slot), ``rows`` :class:`Rows`, ``maps`` :class:`FrozenMaps` and,
    when given (the exact likelihood; None compiles without it), ``piv`` :class:`Pivots`
    (M_k is the step's own work matrix, C_k⁻¹ comes from the solve for K_B) and, likewise
    optional (the tangent pass), ``Sk`` (room, n, n) ← S_{k|k} of each exact step by slot.
    """
    Phi, Gu, Gw, Qinv = dyn.Phi, dyn.Gamma_u, dyn.Gamma_w, dyn.Qinv
    W, L, D, pat, full = info.W, info.L, info.D, info.pat, info.full
    u, z = rec.u, rec.z
    KB, wB, slot, KBc, Kwc = gains.KB, gains.wB, gains.slot, gains.KBc, gains.Kwc
    Y, srow, Sck, S0 = rows.Y, rows.srow, rows.Sck, rows.S0
    Sinf, FT, FSGu = maps.Sinf, maps.FT, maps.FSGu
    N, n = Y.shape
    q, nu, m = Gw.shape[1], u.shape[1], z.shape[1]
    S = np.zeros((n, n))
    y = np.zeros(n)
    SG = np.zeros((n, q))
    C = np.zeros((q, q))
    M = np.zeros((n, n))
    T = np.zeros((n, n))
    Sprev = np.zeros((n, n))
    Spred = np.zeros((n, n))      # frozen S_{k|k+1}
    yp = np.zeros(n)
    v = np.zeros(n)
    gy = np.zeros(q)
    e = np.zeros(m)
    nokw = np.zeros((0, n))
    KI = np.zeros((q, n + q))
    LT = np.zeros((m, n))
    GT = np.zeros((nu, n))
    dbuf = np.empty((chunk, n))
    tmp = np.empty((chunk, n))
    c0 = N
    can_freeze = freeze_tol > 0.0
    have_maps = False
    frozen = False
    pending = False               # frozen, y already holds y_{k|k+1} (exact downdate)
    any_frozen = 0
    have_prev = False
    used = 0
    nck = 0
    since = 0
    for k in range(N - 1, -1, -1):
        p = pat[k]
        if frozen:
            if p == full and not pending:
                if k < c0:        # d_k for the next chunk of samples, in cache
                    c1 = k + 1
                    c0 = max(0, c1 - chunk)
                    b = c1 - c0
                    np.dot(z[c0:c1], LT, dbuf[:b])
                    if nu > 0:
                        np.dot(u[c0:c1], GT, tmp[:b])
                        for r_ in range(b):
                            for i in range(n):
                                dbuf[r_, i] -= tmp[r_, i]
                for i in range(n):
                    yp[i] = dbuf[k - c0, i]
                for j in range(n):
                    yj = y[j]
                    for i in range(n):
                        yp[i] += FT[j, i] * yj
                for i in range(n):
                    y[i] = yp[i]
                    Y[k, i] = yp[i]
                srow[k] = -1
                slot[k] = -1
                since = 0
                if k == 0:
                    S0[:, :] = Sinf
                continue
            if not pending:       # y_{k|k+1} = F y_{k+1|k+1} − F S∞ Γu u_k
                for i in range(n):
                    s = 0.0
                    for c in range(nu):
                        s -= FSGu[i, c] * u[k, c]
                    yp[i] = s
                for j in range(n):
                    yj = y[j]
                    for i in range(n):
                        yp[i] += FT[j, i] * yj
                for i in range(n):
                    y[i] = yp[i]
                slot[k] = -1
            pending = False
            if p == full:         # first frozen sample after the converged exact step
                _add_increment(L, D, p, z, u, k, e, y)
                for i in range(n):
                    Y[k, i] = y[i]
                srow[k] = -1
                since = 0
                if k == 0:
                    S0[:, :] = Sinf
                continue
            frozen = False
            have_prev = False
            S[:, :] = Spred
        if p >= 0:
            _add_increment(L, D, p, z, u, k, e, y)
            for i in range(n):
                for j in range(n):
                    S[i, j] += W[p, i, j]
        for i in range(n):
            Y[k, i] = y[i]
        since += 1
        if since >= every or k == 0:
            if nck >= Sck.shape[0]:
                return -1, nck, any_frozen
            Sck[nck, :, :] = S
            srow[k] = nck
            nck += 1
            since = 0
        else:
            srow[k] = -2
        if k == 0:
            S0[:, :] = S
            break
        converged, have_prev = riccati_converged(S, Sprev, freeze_tol,
                                                 can_freeze and p == full, have_prev)
        if used >= KB.shape[0]:
            return -1, nck, any_frozen
        sl = used
        used += 1
        slot[k - 1] = sl
        first = converged and not have_maps
        if first:
            Sinf[:, :] = S
        if Sk is not None:
            Sk[sl, :, :] = S
        if piv is None:
            if not _exact_downdate(Phi, Gu, Gw, Qinv, S, y, u, k, KB[sl], wB[sl],
                                   Kwc if first else nokw, SG, C, M, T, v, yp, gy):
                return -2, nck, any_frozen
        else:
            if not _exact_downdate(Phi, Gu, Gw, Qinv, S, y, u, k, KB[sl], wB[sl],
                                   Kwc if first else nokw, SG, C,
                                   piv.M[min(sl, piv.M.shape[0] - 1)], T, v, yp, gy,
                                   piv.Ci[sl], KI):
                return -2, nck, any_frozen
            prod = 1.0                  # ln|C| = 2 ln Π L_aa (C holds its Cholesky factor)
            for a in range(q):
                prod *= C[a, a]
            if 1e-300 < prod < 1e300:
                piv.ld[sl] = 2.0 * np.log(prod)
            else:                       # the product would under- or overflow
                ld = 0.0
                for a in range(q):
                    ld += 2.0 * np.log(C[a, a])
                piv.ld[sl] = ld
            if first:
                piv.first[0] = sl
        if first:
            KBc[:, :] = KB[sl]
            _frozen_maps(Phi, Gu, Gw, KBc, Sinf, T, FSGu)
            for i in range(n):
                for j in range(n):
                    FT[j, i] = T[i, j]
            for i in range(m):          # d_k = z_k LT − u_k GT (row form)
                for j in range(n):
                    LT[i, j] = L[full, j, i]
            for c in range(nu):
                for j in range(n):
                    s = FSGu[j, c]
                    for i in range(m):
                        s += L[full, j, i] * D[i, c]
                    GT[c, j] = s
            Spred[:, :] = S
            have_maps = True
        if converged:
            frozen = True
            pending = True
            any_frozen = 1
    return used, nck, any_frozen


# How forward_states weighs the residuals, r_k = R̃ ν_k (module-level constants are frozen
# into the compiled kernel)
WEIGHT_DENSE = 0          # every sample has the same pattern; R̃ = Rt[0], dense
WEIGHT_DIAGONAL = 1       # the same pattern, R̃ diagonal: r_k = rdiag ∘ ν_k
WEIGHT_PER_PATTERN = 2    # samples differ in their measured outputs: R̃ = Rt[pat[k]]


@njit(cache=True)
def forward_states(dyn, meas, rec, gains, rows, maps, x0, chunk, out):
    """Forward smoother, docs/methods.md §2, chunk by chunk: the recursion, then BLAS per chunk:

        x̂_{k+1} = A_s x̂_k + g_k on frozen steps (slot[k] = −1),  A_s = (I − ΓwK_B)Φ,
                  g_k = (I − ΓwK_B)Γu u_k + ΓwK_w y_{k+1|k+1};
        x̂_{k+1} = Φx̂_k + Γu u_k + Γwŵ_k,  ŵ_k = w_B(k) − K_B(k)(Φx̂_k + Γu u_k) (exact steps);
        ν_k = z_k − Hx̂_k − Du_k,   r_k = R̃_p ν_k   (``rmode`` WEIGHT_DENSE: one pattern,
                  dense R̃ = Rt[0]; WEIGHT_DIAGONAL: one pattern, R̃ = diag(rdiag);
                  WEIGHT_PER_PATTERN: the pattern of each sample);
        λ_k = S∞x̂_k − y_{k|k}   (right where srow[k] = −1; :func:`multipliers_gradient`
                  overwrites the other rows).

    Three products per chunk: u [((I − ΓwK_B)Γu)ᵀ | Dᵀ] (``UT``; Γuᵀ in place of the first
    block when nothing froze), y_{k+1|k+1}(ΓwK_w)ᵀ (``MT``) before the recursion,
    x̂ [Hᵀ | S∞] (``XT``) after it; ``AsT`` = A_sᵀ.
    Writes X (x̂), R (r) and LAM (λ); returns ½Σ ν_kᵀr_k. ``dyn`` :class:`Dynamics`
    (Φ (n, n)), ``meas`` :class:`Measurement` (H, D unused: in ``XT``, ``UT``), ``rec``
    :class:`Record`, ``gains`` :class:`Gains` and ``rows`` :class:`Rows` of
    :func:`backward_filter`, ``maps`` :class:`ChunkMaps`, ``out`` :class:`Trajectory`
    (x, lam, r filled).
    """
    Phi, Gu, Gw = dyn.Phi, dyn.Gamma_u, dyn.Gamma_w
    Rt, pat, rdiag, rmode = meas.Rt, meas.pat, meas.rdiag, meas.rmode
    u, z = rec.u, rec.z
    KB, wB, slot = gains.KB, gains.wB, gains.slot
    Y, srow = rows.Y, rows.srow
    AsT, UT, MT, XT, frozen = maps.AsT, maps.UT, maps.MT, maps.XT, maps.frozen
    X, LAM, R = out.x, out.lam, out.r
    N = z.shape[0]
    n, nu, q, m = Phi.shape[0], u.shape[1], Gw.shape[1], z.shape[1]
    PhiT = np.ascontiguousarray(Phi.T)
    GwT = np.ascontiguousarray(Gw.T)
    x = x0.copy()
    a = np.zeros(n)
    t = np.zeros(n)
    w = np.zeros(q)
    g = np.zeros((chunk, n))
    cu = np.zeros((chunk, n + m))
    cx = np.empty((chunk, m + n))
    e = np.empty(m)
    acc = np.zeros(m)
    for k0 in range(0, N, chunk):
        k1 = min(N, k0 + chunk)
        b = k1 - k0
        ks = min(k1, N - 1)                     # steps k0 … ks−1 leave this chunk
        if nu > 0:
            np.dot(u[k0:k1], UT, cu[:b])
        if frozen and ks > k0:
            np.dot(Y[k0 + 1:ks + 1], MT, g[:ks - k0])
        for k in range(k0, k1):
            for i in range(n):
                X[k, i] = x[i]
            if k == N - 1:
                break
            sl = slot[k]
            if sl < 0:
                for i in range(n):
                    t[i] = g[k - k0, i] + cu[k - k0, i]
                for j in range(n):
                    xj = x[j]
                    for i in range(n):
                        t[i] += AsT[j, i] * xj
                for i in range(n):
                    x[i] = t[i]
                continue
            if frozen:                          # Γu u_k (else from the chunk product)
                for i in range(n):
                    s = 0.0
                    for c in range(nu):
                        s += Gu[i, c] * u[k, c]
                    a[i] = s
            else:
                for i in range(n):
                    a[i] = cu[k - k0, i]
            for j in range(n):                  # a = Φx̂_k + Γu u_k
                xj = x[j]
                for i in range(n):
                    a[i] += PhiT[j, i] * xj
            for b_ in range(q):                 # ŵ_k = w_B(k) − K_B(k) a
                s = wB[sl, b_]
                for j in range(n):
                    s -= KB[sl, b_, j] * a[j]
                w[b_] = s
            for i in range(n):
                x[i] = a[i]
            for b_ in range(q):                 # x̂_{k+1} = a + Γw ŵ_k
                wb = w[b_]
                for i in range(n):
                    x[i] += GwT[b_, i] * wb
        np.dot(X[k0:k1], XT, cx[:b])
        for r_ in range(b):
            k = k0 + r_
            for i in range(m):
                e[i] = z[k, i] - cx[r_, i] - cu[r_, n + i]
            if rmode == WEIGHT_DENSE:
                for i in range(m):
                    s = 0.0
                    for j in range(m):
                        s += Rt[0, i, j] * e[j]
                    R[k, i] = s
            elif rmode == WEIGHT_DIAGONAL:
                for i in range(m):
                    R[k, i] = rdiag[i] * e[i]
            else:
                p = pat[k]
                for i in range(m):
                    s = 0.0
                    if p >= 0:
                        for j in range(m):
                            s += Rt[p, i, j] * e[j]
                    R[k, i] = s
            for i in range(m):
                acc[i] += e[i] * R[k, i]
            if srow[k] == -1:
                for i in range(n):
                    LAM[k, i] = cx[r_, m + i] - Y[k, i]
    return 0.5 * np.sum(acc)


@njit(cache=True)
def multipliers_gradient(dyn, meas, rec, rows, Wmap, chunk, out, G):
    """Multipliers on the remaining rows, ŵ and all gradient matrices, k = N−1 … 0:

        λ_k = S_{k|k}x̂_k − y_{k|k}       where S_{k|k} is stored (srow[k] ≥ 0, anchors),
        λ_k = Φᵀλ_{k+1} − Hᵀr_k           where srow[k] = −2 (λ_N = 0);
        ŵ_k = −QΓwᵀλ_{k+1}                (``Wmap`` = −ΓwQ, one product per chunk);
        G = Σ_k [λ_{k+1}; r_k][x̂_k; u_k; ŵ_k]ᵀ   (λ_N = 0, ŵ_{N−1} = 0; the chunk is packed
                                             once and multiplied once: every gradient
                                             matrix of docs/methods.md §2 is a block of G).

    The anchors keep the adjoint recursion, unstable backwards when Φ is (|eig Φ| > 1),
    within rounding. ``dyn`` :class:`Dynamics` (Φ), ``meas`` :class:`Measurement` (H),
    ``rec`` :class:`Record` (u), ``rows`` :class:`Rows` (Y, srow, Sck); ``out``
    :class:`Trajectory`: reads x, r, fills lam (rows srow ≠ −1) and w; G filled."""
    Phi, H, u = dyn.Phi, meas.H, rec.u
    srow, Sck, Y = rows.srow, rows.Sck, rows.Y
    X, LAM, R, Wh = out.x, out.lam, out.r, out.w
    N, n = X.shape
    m, q, nu = H.shape[0], Wmap.shape[1], u.shape[1]
    t = np.zeros(n)
    A = np.empty((chunk, n + m))
    B = np.empty((chunk, n + nu + q))
    hr = np.empty((chunk, n))
    Gt = np.empty(G.shape)
    G[:, :] = 0.0
    k1 = N
    while k1 > 0:
        k0 = max(0, k1 - chunk)
        b = k1 - k0
        recursion = False
        for k in range(k0, k1):
            if srow[k] == -2:
                recursion = True
                break
        if recursion:                 # Hᵀr_k for the chunk: one product
            np.dot(R[k0:k1], H, hr[:b])
        for k in range(k1 - 1, k0 - 1, -1):
            c = srow[k]
            if c == -1:
                continue
            if c >= 0:
                for i in range(n):
                    s = -Y[k, i]
                    for j in range(n):
                        s += Sck[c, i, j] * X[k, j]
                    LAM[k, i] = s
                continue
            for i in range(n):
                t[i] = -hr[k - k0, i]
            if k < N - 1:
                for j in range(n):
                    lj = LAM[k + 1, j]
                    for i in range(n):
                        t[i] += Phi[j, i] * lj
            for i in range(n):
                LAM[k, i] = t[i]
        ks = min(k1, N - 1)
        if q > 0 and ks > k0:
            np.dot(LAM[k0 + 1:ks + 1], Wmap, Wh[k0:ks])
        for r_ in range(b):
            k = k0 + r_
            last = k == N - 1
            for i in range(n):
                A[r_, i] = 0.0 if last else LAM[k + 1, i]
                B[r_, i] = X[k, i]
            for i in range(m):
                A[r_, n + i] = R[k, i]
            for c in range(nu):
                B[r_, n + c] = u[k, c]
            for c in range(q):
                B[r_, n + nu + c] = 0.0 if last else Wh[k, c]
        np.dot(A[:b].T, B[:b], Gt)
        for i in range(G.shape[0]):
            for j in range(G.shape[1]):
                G[i, j] += Gt[i, j]
        k1 = k0


# -- RTS covariances (em, docs/methods.md §12) --------------------------------------------

@njit(cache=True)
def matmul_into(A, B, out):
    """out = A B (explicit loops)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for l in range(A.shape[1]):
                s += A[i, l] * B[l, j]
            out[i, j] = s


@njit(cache=True)
def rts_covariances(Phi, Gw, H, Q, R, mask, P0):
    """Forward Riccati (Joseph form, per-channel masks) and the RTS covariance recursion
    (Rauch, Tung & Striebel 1965; de Jong & MacKinnon 1988), J_k = P_{k|k}ΦᵀP_{k+1|k}⁻¹:

        P_k = P_{k|k} + J_k(P_{k+1} − P_{k+1|k})J_kᵀ,   P_{k+1,k} = P_{k+1}J_kᵀ,

    with Pp[k] = P_{k|k−1}, Pf[k] = P_{k|k}; returns (ok, Ps, Plag), Ps[k] = P_k (N, n, n),
    Plag[k] = P_{k+1,k} (N−1, n, n). A singular P_{k+1|k} (known x_0, low-rank ΓwQΓwᵀ) gets a
    jitter of 1e-12·tr/n (J_k then tends to the pseudo-inverse solution). ok is False if a
    covariance is not positive definite."""
    N, m = mask.shape
    n, q = Phi.shape[0], Gw.shape[1]
    Pp, Pf, Ps = np.empty((N, n, n)), np.empty((N, n, n)), np.empty((N, n, n))
    Plag = np.empty((max(N - 1, 0), n, n))
    GQG = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            for a in range(q):
                for b in range(q):
                    GQG[i, j] += Gw[i, a] * Q[a, b] * Gw[j, b]
    P, idx = P0.copy(), np.zeros(m, dtype=np.int64)
    S, Kt, KR = np.zeros((m, m)), np.zeros((m, n)), np.zeros((n, m))
    IKH, T, L, Jt = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for k in range(N):
        Pp[k] = P
        ms = 0
        for i in range(m):
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if ms > 0:
            matmul_into(H[idx[:ms]], P, Kt[:ms])    # Kᵀ ← H_s P, S = H_s P H_sᵀ + R_ss
            for a in range(ms):
                for b in range(ms):
                    s = R[idx[a], idx[b]]
                    for j in range(n):
                        s += Kt[a, j] * H[idx[b], j]
                    S[a, b] = s
            if not cholesky_inplace(S, ms):
                return False, Ps, Plag
            cholesky_solve_inplace(S, ms, Kt[:ms])  # Kᵀ = S⁻¹ H_s P
            joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, P)
        Pf[k] = P
        if k < N - 1:
            covariance_predict(Phi, P, GQG, T, P)
    Ps[N - 1] = Pf[N - 1]
    for k in range(N - 2, -1, -1):                  # backward: Jt = J_kᵀ = P_{k+1|k}⁻¹ Φ P_{k|k}
        scale, jitter = max(np.trace(Pp[k + 1]) / n, 1e-300), 0.0
        while True:
            L[:] = Pp[k + 1]
            for i in range(n):
                L[i, i] += jitter
            if cholesky_inplace(L, n):
                break
            jitter = 1e-12 * scale if jitter == 0.0 else 10.0 * jitter
            if jitter > 1e6 * scale:
                return False, Ps, Plag
        matmul_into(Phi, Pf[k], Jt)
        cholesky_solve_inplace(L, n, Jt)
        matmul_into(Jt.T, Ps[k + 1] - Pp[k + 1], T)  # T = J_k (P_{k+1} − P_{k+1|k})
        for i in range(n):
            for j in range(i, n):
                s = Pf[k, i, j]
                for l in range(n):
                    s += T[i, l] * Jt[l, j]
                Ps[k, i, j] = Ps[k, j, i] = s
        matmul_into(Ps[k + 1], Jt, Plag[k])
    return True, Ps, Plag


# -- simulation with given process noise (docs/methods.md §10 output error, §4 augmented) ---

# which of ∂Φ, ∂Γu, ∂H, ∂D are nonzero for a parameter: the bits of simulate_sensitivity's act
D_PHI, D_GAMMA_U, D_H, D_D = 1, 2, 4, 8


@njit(cache=True)
def affine_into(A, B, G, u, w, k, x, out):
    """out ← A x + B u_k + G w_k, summed in that order (out may not be x): the state advance
    x_{k+1} = Φx_k + Γu u_k + Γw w_k, or the output Hx_k + Du_k with G of no columns."""
    for i in range(out.size):
        s = 0.0
        for j in range(x.size):
            s += A[i, j] * x[j]
        for c in range(u.shape[1]):
            s += B[i, c] * u[k, c]
        for a in range(G.shape[1]):
            s += G[i, a] * w[k, a]
        out[i] = s


@njit(cache=True)
def simulate_states(Phi, Gu, Gw, u, w, x0, xs):
    """x_{k+1} = Φx_k + Γu u_k + Γw w_k from x_0 into xs (N, n), w (N, q) given."""
    xs[0] = x0
    for k in range(xs.shape[0] - 1):
        affine_into(Phi, Gu, Gw, u, w, k, xs[k], xs[k + 1])


@njit(cache=True)
def _tangent_into(A, dA, dB, with_a, with_b, X, x, u, k, out):
    """out ← A X (+ ∂A x if with_a) (+ ∂B u_k if with_b): one sensitivity recursion row set
    (∂x_{k+1} = Φ∂x_k + ∂Φx_k + ∂Γu u_k, or ∂ŷ_k = H∂x_k + ∂Hx_k + ∂Du_k)."""
    for i in range(out.size):
        s = 0.0
        for j in range(X.size):
            s += A[i, j] * X[j]
        if with_a:
            for j in range(x.size):
                s += dA[i, j] * x[j]
        if with_b:
            for c in range(u.shape[1]):
                s += dB[i, c] * u[k, c]
        out[i] = s


@njit(cache=True)
def _weigh(Rt, p, e, Re, cost):
    """Re = R̃_p e; returns cost + ½eᵀR̃_p e (added term by term)."""
    for i in range(e.size):
        s = 0.0
        for j in range(e.size):
            s += Rt[p, i, j] * e[j]
        Re[i] = s
        cost += 0.5 * e[i] * s
    return cost


@njit(cache=True)
def propagate_cost(Phi, Gu, Gw, H, D, Qinv, Rt, pat, u, z, x0, w, xs):
    """x_{k+1} = Φx_k + Γu u_k + Γw w_k from x_0 with the given w (N−1, q) into xs (N, n);
    returns ½Σ w_kᵀQ⁻¹w_k + ½Σ_{k∈M} ν_kᵀR̃_p ν_k, ν_k = z_k − Hx_k − Du_k (pat[k] < 0: not
    measured). With q = 0 it is output error's simulation cost (docs/methods.md §10)."""
    N, m = z.shape
    q = Gw.shape[1]
    e, Re = np.zeros(m), np.zeros(m)
    xs[0] = x0
    cost = 0.0
    for k in range(N):
        if pat[k] >= 0:
            for i in range(m):
                s = z[k, i]
                for j in range(xs.shape[1]):
                    s -= H[i, j] * xs[k, j]
                for c in range(u.shape[1]):
                    s -= D[i, c] * u[k, c]
                e[i] = s
            cost = _weigh(Rt, pat[k], e, Re, cost)
        if k == N - 1:
            break
        for a in range(q):
            s = 0.0
            for b in range(q):
                s += Qinv[a, b] * w[k, b]
            cost += 0.5 * w[k, a] * s
        affine_into(Phi, Gu, Gw, u, w, k, xs[k], xs[k + 1])
    return cost


@njit(cache=True)
def simulate_sensitivity(Phi, Gu, H, D, dPhi, dGu, dH, dD, act, Rt, pat, u, z, x0, dx0,
                         grad, info, ys):
    """The simulation x_{k+1} = Φx_k + Γu u_k and the p output sensitivities ∂ŷ_k in one
    sweep (docs/methods.md §10).

    ``act[i]`` flags which of ∂Φ, ∂Γu, ∂H, ∂D are nonzero for parameter i (D_PHI, D_GAMMA_U,
    D_H, D_D); ``dx0`` (p, n) the initial sensitivities. Accumulates grad = −Σ∂ŷᵀR̃ν and
    info = Σ∂ŷᵀR̃∂ŷ (both (p,), (p, p), zeroed here); ``ys`` (N, m) receives ŷ.
    Returns ½ΣνᵀR̃ν.
    """
    N, m = z.shape
    n, P = Phi.shape[0], dx0.shape[0]
    x, xn, X, Xn = x0.copy(), np.zeros(n), dx0.copy(), np.zeros((P, n))  # X: ∂x_k (P, n)
    Y, RY = np.zeros((P, m)), np.zeros((P, m))                           # ∂ŷ_k, R̃ ∂ŷ_k
    e, Re = np.zeros(m), np.zeros(m)
    none, w = np.zeros((max(n, m), 0)), np.zeros((N, 0))     # Γw and w of no columns
    grad[:] = 0.0
    info[:, :] = 0.0
    cost = 0.0
    for k in range(N):
        p = pat[k]
        affine_into(H, D, none, u, w, k, x, ys[k])
        if p >= 0:
            for i in range(m):
                e[i] = z[k, i] - ys[k, i]
            cost = _weigh(Rt, p, e, Re, cost)
            for a in range(P):
                _tangent_into(H, dH[a], dD[a], act[a] & D_H, act[a] & D_D, X[a], x, u, k, Y[a])
            for a in range(P):
                g = 0.0
                for i in range(m):
                    g += Y[a, i] * Re[i]
                    s = 0.0
                    for j in range(m):
                        s += Rt[p, i, j] * Y[a, j]
                    RY[a, i] = s
                grad[a] -= g
            for a in range(P):
                for b in range(a + 1):
                    s = 0.0
                    for i in range(m):
                        s += Y[a, i] * RY[b, i]
                    info[a, b] += s
        if k == N - 1:
            break
        for a in range(P):
            _tangent_into(Phi, dPhi[a], dGu[a], act[a] & D_PHI, act[a] & D_GAMMA_U, X[a], x, u, k,
                          Xn[a])
        X[:, :] = Xn
        affine_into(Phi, Gu, none, u, w, k, x, xn)
        x[:] = xn
    for a in range(P):
        for b in range(a):
            info[b, a] = info[a, b]
    return cost


# -- the augmented smoother's linearization (docs/methods.md §4, the paper's eq. 35) ---------

@njit(cache=True)
def augmented_linearization(Gu, D, dPhi, dGu, dGw, dH, dD, theta, x, u, w, z, mask, Rt, pat,
                            Phis, ua, Hs, zt, L, W):
    """The θ columns of the augmented Jacobians along a trajectory (x, w) at θ, and what the
    (n+p)-dimensional smoother needs of them (Phis, Hs: Φ and H blocks already in place; ua
    zero):

        Phis[k][:n, n:] = F_θ(k) = ∂Φ/∂θ x_k + ∂Γu/∂θ u_k + ∂Γw/∂θ w_k,   ua_k = Γu u_k − F_θ(k)θ,
        Hs[k][:, n:] = H_θ(k) = ∂H/∂θ x_k + ∂D/∂θ u_k,   z̃_k = z_k − D u_k + H_θ(k)θ (0 if missing),
        L_k = Hs[k]ᵀR̃_{pat[k]},   W_k = L_k Hs[k]   (L, W of an unmeasured sample: 0)."""
    N, n = x.shape
    p, m, nu, q = theta.size, z.shape[1], u.shape[1], w.shape[1]
    for k in range(N):
        for i in range(m):
            t = 0.0
            for a in range(p):
                s1, s2 = 0.0, 0.0
                for j in range(n):
                    s1 += dH[a, i, j] * x[k, j]
                for c in range(nu):
                    s2 += dD[a, i, c] * u[k, c]
                Hs[k, i, n + a] = s1 + s2
                t += Hs[k, i, n + a] * theta[a]
            s = z[k, i]
            for c in range(nu):
                s -= D[i, c] * u[k, c]
            zt[k, i] = s + t if mask[k, i] else 0.0
        P = pat[k]
        for a in range(n + p):
            for i in range(m):
                s = 0.0
                if P >= 0:
                    for j in range(m):
                        s += Hs[k, j, a] * Rt[P, j, i]
                L[k, a, i] = s
        for a in range(n + p):
            for b in range(n + p):
                s = 0.0
                for i in range(m):
                    s += L[k, a, i] * Hs[k, i, b]
                W[k, a, b] = s
        if k == N - 1:
            break
        for i in range(n):
            t = 0.0
            for a in range(p):
                s1, s2, s3 = 0.0, 0.0, 0.0
                for j in range(n):
                    s1 += dPhi[a, i, j] * x[k, j]
                for c in range(nu):
                    s2 += dGu[a, i, c] * u[k, c]
                for c in range(q):
                    s3 += dGw[a, i, c] * w[k, c]
                Phis[k, i, n + a] = s1 + s2 + s3
                t += Phis[k, i, n + a] * theta[a]
            s = 0.0
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            ua[k, i] = s - t
