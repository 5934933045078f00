"""The exact negative log-likelihood from the smoother's backward information filter, and
its exact gradient (docs/methods.md).

With s = (x_0, w_0 … w_{N−2}) and the smoother's cost J(s) = ½‖A s − b‖² (whitened rows),
the Gaussian negative log-likelihood of the measured outputs of one maneuver is

    NLL(θ) = J* + L(θ),
    L(θ)   = ½ ln|AᵀA| − ½ ln|P_0⁻¹| + ½(N−1) ln|Q| + ½ Σ_{k∈M} ln|R_s(k)| + ½ n_z ln 2π,
    ln|AᵀA| = Σ_{k=1}^{N−1} ln|C_k| + ln|S_{0|0} + P_0⁻¹|,

J* the smoother's concentrated cost, C_k = Q⁻¹ + ΓwᵀS_{k|k}Γw the pivots of the backward
information filter (S_{N−1|N} = 0; S_{k|k} = S_{k|k+1} + H_sᵀR_s⁻¹H_s; S_{k−1|k} =
Φᵀ(I − ΓwK_B)ᵀS_{k|k}Φ, K_B = C_k⁻¹ΓwᵀS_{k|k}), R_s(k) the covariance of the channels
present at sample k and n_z the number of scalar measurements.

Initial state:

* proper P_0: as above;
* x_0 known (P_0 = 0): no x_0 block, ln|AᵀA| = Σ ln|C_k|, no P_0 terms;
* diffuse (``P0inv`` None or all zero) and partly diffuse (P_0⁻¹ singular): −½ ln|P_0⁻¹| is
  −½ ln pdet(P_0⁻¹), the log pseudo-determinant (product of the non-zero eigenvalues;
  1 when P_0⁻¹ = 0). This *defines* the (partly) diffuse likelihood: it is the limit, as
  ε → 0, of NLL(P_0⁻¹ + εVVᵀ) + ½ ln|εVᵀV| for V an orthonormal basis of the null space
  of P_0⁻¹; equivalently −ln ∫ p(z | x_0 = x̄_0 + a + Vb) N(a; 0, P_0) (2π)^{−d/2} db with
  Lebesgue measure on the d flat coordinates b (so ½ n_z ln 2π stays the only 2π term).

L does not depend on the data z (only on which samples and channels are present), so
∇NLL = ∇J* (the smoother's envelope-theorem gradient matrices) + ∇L, and ∇L comes from
reverse mode (the adjoint) of the backward Riccati recursion: one backward sweep that
stores M_k = S_{k|k}(I − ΓwK_B), K_B and C_k⁻¹ of every exact step, then one sweep forward
in k over n×n adjoints,

    Ŝ_0 = ½(S_{0|0} + P_0⁻¹)⁻¹,   M̂_k = ΦŜ_{k−1}Φᵀ,
    Ŝ_k = (I − ΓwK_B)M̂_k(I − ΓwK_B)ᵀ + ½ΓwC_k⁻¹Γwᵀ,
    ∂L/∂Φ  = Σ 2M_kΦŜ_{k−1},   ∂L/∂Γw = Σ (K_Bᵀ − 2M_kM̂_kK_Bᵀ),
    ∂L/∂Q⁻¹ = Σ (½C_k⁻¹ + K_BM̂_kK_Bᵀ),   ∂L/∂W_p = Σ_{k: pattern p} Ŝ_k,

and W_p = HᵀR̃_pH (R̃_p = R_s⁻¹ embedded) gives ∂L/∂H = Σ_p 2R̃_pH(∂L/∂W_p),
∂L/∂R = Σ_p (−R̃_pH(∂L/∂W_p)HᵀR̃_p + ½ c_p R̃_p), c_p the samples of pattern p.

``steady``: once S_{k|k} has converged (relative change below
:data:`idbench.smoother.FREEZE_TOL` between two fully measured samples) the steps freeze:
each adds ln|C∞|, and the adjoint over a frozen run is the Stein recursion
Ŝ_k = FŜ_{k−1}Fᵀ + E (F = (I − ΓwK∞)Φ, E = ½ΓwC∞⁻¹Γwᵀ), whose sums over the run follow
from two discrete Lyapunov equations (X∞ = FX∞Fᵀ + E, Y = FYFᵀ + (Ŝ_start − X∞)):

    Σ_{j=0}^{n−1} X_j = nX∞ + Y − FⁿYFⁿᵀ,   X_n = X∞ + Fⁿ(X_0 − X∞)Fⁿᵀ,

so the cost after the transient does not grow with N. A sample that is not fully
measured sends the recursion back to exact steps (as the smoother does).
Frozen runs shorter than :data:`LYAPUNOV_MIN` steps, and every run when F is not stable,
are looped instead. Memory: N(n² + qn + q²) floats for the exact steps (all of them
without ``steady``; the transient and the steps around gaps with it).

Symmetric matrices (Q, R, P_0⁻¹): the gradient G_X returned is the symmetric matrix with
dL = ⟨G_X, dX⟩_F for every *symmetric* perturbation dX. Perturbing one off-diagonal pair
X_ij = X_ji by h therefore changes L by 2·G_ij·h, a diagonal entry by G_ii·h.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve, solve_discrete_lyapunov

from .kernels import _chol_solve_rows, cholesky_inplace, riccati_converged
from .smoother import FREEZE_TOL, STEADY_ROOM, gradient_matrices, pattern_matrices, smooth

LN2PI = float(np.log(2.0 * np.pi))
LYAPUNOV_MIN = 64   # frozen runs at least this long are summed by Lyapunov equations
                    # (shorter ones by the loop: a few n³ each, cheaper than two solves)
STABLE_RHO = 1.0 - 1e-9   # spectral radius of F below which the closed form is used
FLUSH = 1e-200            # relative size below which adjoint entries are set to zero


@njit(cache=True)
def _symmetrize(A):
    """A ← ½(A + Aᵀ) in place."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = s
            A[j, i] = s


# -- backward sweep: the Riccati recursion, its pivots, what the adjoint needs ----------


@njit(cache=True)
def _backward_logdet(Phi, Gw, Qinv, W, pat, full, freeze_tol, Mst, Kst, Cst, slot,
                     S00, Sinf, Minf, Kinf, Cinf):
    """Backward information filter on S only, k = N−1 … 0 (module doc).

    Exact step k (k ≥ 1, slot[k] = sl ≥ 0): C = Q⁻¹ + ΓwᵀSΓw (Cholesky), ln|C|,
    K_B = C⁻¹ΓwᵀS → Kst[sl], C⁻¹ → Cst[sl], M = S − SΓwK_B → Mst[sl], S ← ΦᵀMΦ.
    With ``freeze_tol`` > 0, once S_{k|k} changes by less than freeze_tol·max|S| between two
    fully measured samples (pattern ``full``) the step freezes: S∞ = S_{k|k} and that step's
    M, K_B, C⁻¹, ln|C| → Sinf, Minf, Kinf, Cinf (first convergence; reused after a later
    re-convergence); following fully measured samples are frozen steps (slot[k] = −1) until
    a sample that is not sends the recursion back to S_{k|k+1} = S∞_pred and exact steps.
    S00 ← S_{0|0}.

    Returns (status, exact steps, frozen steps, Σ ln|C_k|, ln|C∞|); status −1: Mst ran out
    of room, −2: C not positive definite.
    """
    N, n, q = pat.shape[0], Phi.shape[0], Gw.shape[1]
    S = np.zeros((n, n))
    SG = np.zeros((n, q))
    C = np.zeros((q, q))
    T = np.zeros((n, n))
    Sprev = np.zeros((n, n))
    Spred = np.zeros((n, n))
    can_freeze = freeze_tol > 0.0
    have_maps = False
    frozen = False
    have_prev = False
    ldsum = 0.0
    ldinf = 0.0
    used = 0
    nfrozen = 0
    for k in range(N - 1, -1, -1):
        p = pat[k]
        if frozen:
            if p == full:
                if k == 0:
                    S00[:, :] = Sinf
                    break
                slot[k] = -1
                ldsum += ldinf
                nfrozen += 1
                continue
            frozen = False
            have_prev = False
            S[:, :] = Spred
        if p >= 0:
            for i in range(n):
                for j in range(n):
                    S[i, j] += W[p, i, j]
        if k == 0:
            S00[:, :] = S
            break
        converged, have_prev = riccati_converged(S, Sprev, freeze_tol,
                                                 can_freeze and p == full, have_prev)
        if used >= Mst.shape[0]:
            return -1, used, nfrozen, ldsum, ldinf
        sl = used
        used += 1
        slot[k] = sl
        K, Ci, M = Kst[sl], Cst[sl], Mst[sl]
        ld = 0.0
        if q > 0:
            np.dot(S, Gw, SG)                   # SΓw
            np.dot(Gw.T, SG, C)                 # C = Q⁻¹ + ΓwᵀSΓw
            for a in range(q):
                for b in range(q):
                    C[a, b] += Qinv[a, b]
            if not cholesky_inplace(C, q):
                return -2, used, nfrozen, ldsum, ldinf
            for a in range(q):
                ld += 2.0 * np.log(C[a, a])
                for j in range(n):
                    K[a, j] = SG[j, a]
                for b in range(q):
                    Ci[a, b] = 1.0 if a == b else 0.0
            _chol_solve_rows(C, q, K)           # K_B = C⁻¹ΓwᵀS
            _chol_solve_rows(C, q, Ci)          # C⁻¹
            _symmetrize(Ci)
            np.dot(SG, K, M)                    # M = S − SΓwK_B
            for i in range(n):
                for j in range(n):
                    M[i, j] = S[i, j] - M[i, j]
        else:
            M[:, :] = S
        ldsum += ld
        _symmetrize(M)
        np.dot(M, Phi, T)                       # S_{k−1|k} = ΦᵀMΦ
        np.dot(Phi.T, T, S)
        _symmetrize(S)
        if converged and not have_maps:
            Sinf[:, :] = Sprev
            Minf[:, :] = M
            Kinf[:, :] = K
            Cinf[:, :] = Ci
            ldinf = ld
            Spred[:, :] = S
            have_maps = True
        if converged:
            frozen = True
    return 0, used, nfrozen, ldsum, ldinf


# -- reverse sweep: the adjoint, forward in k -------------------------------------------


@njit(cache=True)
def _adjoint_step(Phi, Gw, M, K, Ci, Shat, T, Mh, KM, E, GKM, GE, Phat, Ghat, Qhat):
    """Ŝ ← Ŝ_k from Ŝ = Ŝ_{k−1} through step k (module doc), accumulating ∂L/∂Φ, ∂L/∂Γw,
    ∂L/∂Q⁻¹ into Phat, Ghat, Qhat."""
    n, q = Phi.shape[0], Gw.shape[1]
    np.dot(Phi, Shat, T)            # T = ΦŜ_{k−1}
    np.dot(T, Phi.T, Mh)            # M̂ = ΦŜΦᵀ
    _symmetrize(Mh)
    np.dot(M, T, GKM)               # ∂Φ += 2 M T
    for i in range(n):
        for j in range(n):
            Phat[i, j] += 2.0 * GKM[i, j]
    if q == 0:
        Shat[:, :] = Mh
        _flush_tiny(Shat)
        return
    np.dot(K, Mh, KM)               # K M̂ (q×n)
    np.dot(KM, K.T, E)              # K M̂ Kᵀ
    for a in range(q):
        for b in range(q):
            E[a, b] += 0.5 * Ci[a, b]
    _symmetrize(E)
    for a in range(q):
        for b in range(q):
            Qhat[a, b] += E[a, b]
    np.dot(M, KM.T, GE)             # ∂Γw += Kᵀ − 2 M (K M̂)ᵀ
    for i in range(n):
        for a in range(q):
            Ghat[i, a] += K[a, i] - 2.0 * GE[i, a]
    np.dot(Gw, KM, GKM)             # Γw K M̂
    np.dot(Gw, E, GE)               # Γw E
    np.dot(GE, Gw.T, T)             # Γw E Γwᵀ
    for i in range(n):              # Ŝ_k = M̂ − ΓwKM̂ − (ΓwKM̂)ᵀ + Γw E Γwᵀ
        for j in range(n):
            Shat[i, j] = Mh[i, j] - GKM[i, j] - GKM[j, i] + T[i, j]
    _symmetrize(Shat)
    _flush_tiny(Shat)


@njit(cache=True)
def _flush_tiny(A):
    """Entries below FLUSH·max|A| → 0. Directions of Ŝ that the dynamics damp decay
    geometrically into subnormal numbers, whose arithmetic is ~100× slower."""
    n = A.shape[0]
    big = 0.0
    for i in range(n):
        for j in range(n):
            big = max(big, abs(A[i, j]))
    tiny = big * FLUSH
    for i in range(n):
        for j in range(n):
            if abs(A[i, j]) < tiny:
                A[i, j] = 0.0


@njit(cache=True)
def _reverse(Phi, Gw, pat, slot, Mst, Kst, Cst, Minf, Kinf, Cinf, k_start, lyap_min,
             Shat, Phat, Ghat, Qhat, What):
    """Adjoint steps k = k_start … N−1 (Ŝ = Ŝ_{k_start−1} on entry), What[p(k)] += Ŝ_k.

    Frozen runs shorter than ``lyap_min`` are looped with the frozen M, K_B, C⁻¹; at a
    longer one the sweep stops and returns its (first, last) step for the Lyapunov sums;
    (N, N) when done."""
    N, n, q = pat.shape[0], Phi.shape[0], Gw.shape[1]
    T = np.zeros((n, n))
    Mh = np.zeros((n, n))
    KM = np.zeros((q, n))
    E = np.zeros((q, q))
    GKM = np.zeros((n, n))
    GE = np.zeros((n, q))
    k = k_start
    while k < N:
        sl = slot[k]
        if sl >= 0:
            _adjoint_step(Phi, Gw, Mst[sl], Kst[sl], Cst[sl], Shat, T, Mh, KM, E, GKM, GE,
                          Phat, Ghat, Qhat)
            p = pat[k]
            if p >= 0:
                for i in range(n):
                    for j in range(n):
                        What[p, i, j] += Shat[i, j]
            k += 1
            continue
        b = k
        while b + 1 < N and slot[b + 1] == -1:
            b += 1
        if b - k + 1 >= lyap_min:
            return k, b
        for j_ in range(k, b + 1):
            _adjoint_step(Phi, Gw, Minf, Kinf, Cinf, Shat, T, Mh, KM, E, GKM, GE,
                          Phat, Ghat, Qhat)
            p = pat[j_]
            for i in range(n):
                for j in range(n):
                    What[p, i, j] += Shat[i, j]
        k = b + 1
    return N, N


# -- Python layer -------------------------------------------------------------------------


@dataclass(frozen=True)
class LogDetInfo:
    """What :func:`log_det_terms` did: exact and frozen steps, frozen runs summed by
    Lyapunov equations, S_{0|0}."""
    exact_steps: int
    frozen_steps: int
    lyapunov_runs: int
    S00: np.ndarray


def _chol_logdet(A):
    c, low = cho_factor(A, lower=True)
    return 2.0 * float(np.sum(np.log(np.diag(c)))), (c, low)


def _spd_inv(A):
    out = cho_solve(cho_factor(A), np.eye(A.shape[0]))
    return 0.5 * (out + out.T)


def prior_pseudo(P0inv):
    """(ln pdet(P_0⁻¹), pinv(P_0⁻¹)) on the non-zero eigen-directions (eigenvalues above
    n·ε·max eigenvalue, numpy's rank tolerance); (0, 0) for a zero (diffuse) P_0⁻¹."""
    P = 0.5 * (P0inv + P0inv.T)
    lam, V = np.linalg.eigh(P)
    top = float(np.max(np.abs(lam))) if lam.size else 0.0
    keep = lam > top * P.shape[0] * np.finfo(float).eps
    if top == 0.0 or not keep.any():
        return 0.0, np.zeros_like(P)
    Vk = V[:, keep]
    return float(np.sum(np.log(lam[keep]))), (Vk / lam[keep]) @ Vk.T


def _full_pattern(masks):
    full = np.flatnonzero(masks.all(axis=1))
    return int(full[0]) if full.size else -2


def _log_det(system, maneuver, P0inv, x0_known=False, steady=False):
    Phi = np.ascontiguousarray(system.Phi, dtype=float)
    Gw = np.ascontiguousarray(system.Gamma_w, dtype=float)
    H = np.ascontiguousarray(system.H, dtype=float)
    Q, R = np.asarray(system.Q, dtype=float), np.asarray(system.R, dtype=float)
    N, n, q = maneuver.N, Phi.shape[0], Gw.shape[1]
    pat, masks = maneuver.patterns
    W, _, Rt = pattern_matrices(H, R, masks)
    full = _full_pattern(masks)
    Qinv = _spd_inv(Q) if q else np.zeros((0, 0))
    steps = max(N - 1, 0)
    room = min(steps, STEADY_ROOM) if steady else steps
    S00, Sinf, Minf = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    Kinf, Cinf = np.zeros((q, n)), np.zeros((q, q))
    while True:
        Mst, Kst, Cst = np.empty((room, n, n)), np.empty((room, q, n)), np.empty((room, q, q))
        slot = np.full(N, -2, dtype=np.int64)
        status, used, nfrozen, ldsum, ldinf = _backward_logdet(
            Phi, Gw, Qinv, W, pat, full, FREEZE_TOL if steady else 0.0, Mst, Kst, Cst, slot,
            S00, Sinf, Minf, Kinf, Cinf)
        if status == -2:
            raise np.linalg.LinAlgError("Q⁻¹ + ΓwᵀSΓw not positive definite")
        if status == 0:
            break
        room = steps        # slow convergence or many gaps: keep every exact step

    # value: everything of the NLL but J*
    L = 0.5 * ldsum
    G = {}
    if x0_known:
        Shat = np.zeros((n, n))
    else:
        P = np.zeros((n, n)) if P0inv is None else np.asarray(P0inv, dtype=float)
        A0 = 0.5 * (S00 + S00.T) + 0.5 * (P + P.T)
        try:
            ld0, _ = _chol_logdet(A0)
        except np.linalg.LinAlgError:
            raise np.linalg.LinAlgError("initial state not determined by the data (diffuse "
                                        "prior and S_{0|0} singular)") from None
        L += 0.5 * ld0
        Shat = 0.5 * _spd_inv(A0)
        if P0inv is not None:
            lpd, pinv = prior_pseudo(P)
            L -= 0.5 * lpd
            G["P0inv"] = Shat - 0.5 * pinv
    if q:
        L += 0.5 * steps * _chol_logdet(Q)[0]
    counts = np.bincount(pat[pat >= 0], minlength=masks.shape[0]).astype(float)
    nz = 0.0
    for p, sel in enumerate(masks):
        idx = np.flatnonzero(sel)
        if counts[p] and idx.size:
            L += 0.5 * counts[p] * _chol_logdet(R[np.ix_(idx, idx)])[0]
            nz += counts[p] * idx.size
    L += 0.5 * nz * LN2PI

    # reverse sweep
    Shat = np.ascontiguousarray(Shat)
    Phat, Ghat, Qhat = np.zeros((n, n)), np.zeros((n, q)), np.zeros((q, q))
    What = np.zeros((masks.shape[0], n, n))
    if N and pat[0] >= 0:
        What[pat[0]] += Shat
    runs = 0
    lyap_min = LYAPUNOV_MIN
    F = Xinf = None
    if nfrozen:
        F = Phi - Gw @ (Kinf @ Phi)
        if np.max(np.abs(np.linalg.eigvals(F))) >= STABLE_RHO:
            lyap_min = N + 1                       # no fixed point: loop every step
    k = 1
    while k < N:
        a, b = _reverse(Phi, Gw, pat, slot, Mst, Kst, Cst, Minf, Kinf, Cinf, k, lyap_min,
                        Shat, Phat, Ghat, Qhat, What)
        if a >= N:
            break
        if Xinf is None:
            E = 0.5 * Gw @ Cinf @ Gw.T
            Xinf = solve_discrete_lyapunov(F, 0.5 * (E + E.T))
            Xinf = 0.5 * (Xinf + Xinf.T)
        _frozen_run(Phi, F, Xinf, Minf, Kinf, Cinf, b - a + 1, Shat, Phat, Ghat, Qhat,
                    What[full])
        runs += 1
        k = b + 1

    G["Phi"] = Phat
    G["Gamma_u"] = np.zeros_like(system.Gamma_u, dtype=float)
    G["Gamma_w"] = Ghat
    GH = np.zeros_like(H)
    GR = np.zeros_like(R)
    for p in range(masks.shape[0]):
        if not counts[p]:
            continue
        RH = Rt[p] @ H
        GH += 2.0 * RH @ What[p]
        GR += -RH @ What[p] @ RH.T + 0.5 * counts[p] * Rt[p]
    G["H"] = GH
    G["D"] = np.zeros_like(system.D, dtype=float)
    if q:
        GQ = -Qinv @ Qhat @ Qinv + 0.5 * steps * Qinv
        G["Q"] = 0.5 * (GQ + GQ.T)
    else:
        G["Q"] = np.zeros((0, 0))
    G["R"] = 0.5 * (GR + GR.T)
    return float(L), G, LogDetInfo(used, nfrozen, runs, S00.copy())


def _frozen_run(Phi, F, Xinf, Minf, Kinf, Cinf, nf, Shat, Phat, Ghat, Qhat, Wfull):
    """The adjoint over ``nf`` frozen steps in closed form (module doc): Ŝ_k = FŜ_{k−1}Fᵀ + E
    summed by Lyapunov equations; Ŝ ← its value after the run."""
    X0 = Shat.copy()
    D0 = X0 - Xinf
    Y = solve_discrete_lyapunov(F, D0)
    Y = 0.5 * (Y + Y.T)
    Fn = np.linalg.matrix_power(F, nf)
    sum0 = nf * Xinf + Y - Fn @ Y @ Fn.T           # Σ Ŝ_{k−1} over the run
    sum0 = 0.5 * (sum0 + sum0.T)
    Xn = Xinf + Fn @ D0 @ Fn.T
    Xn = 0.5 * (Xn + Xn.T)
    Mh = Phi @ sum0 @ Phi.T                         # Σ M̂_k
    Mh = 0.5 * (Mh + Mh.T)
    Phat += 2.0 * Minf @ Phi @ sum0
    KM = Kinf @ Mh
    Qhat += 0.5 * nf * Cinf + KM @ Kinf.T
    Ghat += nf * Kinf.T - 2.0 * Minf @ KM.T
    Wfull += sum0 - X0 + Xn                         # Σ Ŝ_k over the run
    Shat[:, :] = Xn


def log_det_terms(system, maneuver, P0inv, x0_known=False, steady=False):
    """L = NLL − J* of one maneuver (module doc) and its gradient matrices.

    ``system``: an :class:`idbench.model.System`; ``P0inv`` P_0⁻¹ (None: diffuse; singular:
    partly diffuse, pseudo-determinant); ``x0_known``: P_0 = 0 (P0inv ignored); ``steady``:
    freeze the converged steps and sum their adjoint by Lyapunov equations.

    Returns (L, G), G = {"Phi", "Gamma_u" (zeros), "Gamma_w", "H", "D" (zeros), "Q", "R"}
    (+ "P0inv" when P0inv is given and x_0 is not known), ∂L/∂X with dL = ⟨G_X, dX⟩_F
    (symmetric X: for symmetric dX, G_X symmetric); ``model.pull_back(theta, G)`` maps G to
    ∂L/∂θ.
    """
    L, G, _ = _log_det(system, maneuver, P0inv, x0_known, steady)
    return L, G


def negative_log_likelihood(system, maneuver, x0bar, P0inv, x0_known=False, steady=False,
                            keep=None, workspace=None):
    """NLL = J* + L of one maneuver and its gradient matrices (module doc).

    J* and its envelope gradients come from one :func:`idbench.smoother.smooth` pass
    (Φ, Γu, Γw, H, D: :func:`idbench.smoother.gradient_matrices`; Q: −½Σ Q⁻¹ŵ_kŵ_kᵀQ⁻¹;
    R: −½Σ r_kr_kᵀ, r_k = R̃ν̂_k; P_0⁻¹: ½(x̂_0 − x̄_0)(x̂_0 − x̄_0)ᵀ), L from
    :func:`log_det_terms`. Returns (NLL, G) with G keyed "Phi", "Gamma_u", "Gamma_w", "H",
    "D", "Q", "R" (+ "P0inv" as :func:`log_det_terms`), same conventions. ``keep``: a list
    that receives the smoothed x̂_0; ``workspace``: see :class:`idbench.smoother.Workspace`.
    """
    sm = smooth(system, maneuver, x0bar, P0inv, steady=steady, x0_known=x0_known,
                workspace=workspace)
    if keep is not None:
        keep.append(sm.x[0].copy())
    G = gradient_matrices(sm, maneuver.u)
    q = system.Gamma_w.shape[1]
    # the smoother's record-length arrays are reused by its next call: use them now
    GR = -0.5 * (sm.r.T @ sm.r)
    if q:
        Qinv = _spd_inv(np.asarray(system.Q, dtype=float))
        GQ = -0.5 * (Qinv @ (sm.w.T @ sm.w) @ Qinv)
    else:
        GQ = np.zeros((0, 0))
    d = sm.x[0] - np.asarray(x0bar, dtype=float)
    cost = sm.cost
    L, GL, _ = _log_det(system, maneuver, P0inv, x0_known, steady)
    out = {k: G[k] + GL[k] for k in ("Phi", "Gamma_u", "Gamma_w", "H", "D")}
    out["Q"] = 0.5 * (GQ + GQ.T) + GL["Q"]
    out["R"] = 0.5 * (GR + GR.T) + GL["R"]
    if "P0inv" in GL:
        out["P0inv"] = 0.5 * np.outer(d, d) + GL["P0inv"]
    return cost + L, out


def dataset_nll(model, theta, dataset, x0bar, P0inv, x0_known=False, steady=False,
                keep=None, workspace=None):
    """Σ_j α_j NLL_j(θ) over the maneuvers of ``dataset`` (weights α_j) and its gradient
    ∂/∂θ: the α-weighted gradient matrices (Φ, Γu, Γw, H, D, Q, R) are summed first, then
    pulled back once with ``model.pull_back`` (Q and R count where they hold noise
    parameters). ``keep`` receives each maneuver's smoothed x̂_0."""
    theta = np.asarray(theta, dtype=float)
    system = model.system(theta)
    total, Gsum = 0.0, None
    keys = ("Phi", "Gamma_u", "Gamma_w", "H", "D") + tuple(model.noise)
    for man, alpha in zip(dataset.maneuvers, dataset.weights):
        nll, G = negative_log_likelihood(system, man, x0bar, P0inv, x0_known, steady, keep,
                                         workspace)
        total += alpha * nll
        Gsum = ({k: alpha * G[k] for k in keys} if Gsum is None else
                {k: Gsum[k] + alpha * G[k] for k in keys})
    return total, model.pull_back(theta, Gsum)
