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
reverse mode (the adjoint) of the backward Riccati recursion. That recursion is the
smoother's own: its backward pass (:func:`idbench.kernels.backward_filter`, asked for its
pivots) also keeps M_k = S_{k|k}(I − ΓwK_B) (its work matrix), C_k⁻¹ (from the same solve
as K_B) and ln|C_k| of every exact step, beside the K_B it keeps anyway; one compiled sweep
forward in k over n×n adjoints follows (:func:`_reverse`),

    Ŝ_0 = ½(S_{0|0} + P_0⁻¹)⁻¹,   M̂_k = ΦŜ_{k−1}Φᵀ,
    Ŝ_k = (I − ΓwK_B)M̂_k(I − ΓwK_B)ᵀ + ½ΓwC_k⁻¹Γwᵀ,
    ∂L/∂Φ  = Σ 2M_kΦŜ_{k−1},   ∂L/∂Γw = Σ (K_Bᵀ − 2M_kM̂_kK_Bᵀ),
    ∂L/∂Q⁻¹ = Σ (½C_k⁻¹ + K_BM̂_kK_Bᵀ),   ∂L/∂W_p = Σ_{k: pattern p} Ŝ_k,

and W_p = HᵀR̃_pH (R̃_p = R_s⁻¹ embedded) gives ∂L/∂H = Σ_p 2R̃_pH(∂L/∂W_p),
∂L/∂R = Σ_p (−R̃_pH(∂L/∂W_p)HᵀR̃_p + ½ c_p R̃_p), c_p the samples of pattern p. Only the
Ŝ recursion is sequential; the M_k-products of ∂L/∂Φ and ∂L/∂Γw are summed ADJ_CHUNK steps
at a time as one BLAS product each.

``steady``: once S_{k|k} has converged (relative change below
:data:`idbench.smoother.FREEZE_TOL` between two fully measured samples) the steps freeze:
each adds ln|C∞|, and the adjoint over a frozen run is the Stein recursion
Ŝ_k = FŜ_{k−1}Fᵀ + E (F = (I − ΓwK∞)Φ, E = ½ΓwC∞⁻¹Γwᵀ), whose sums over the run follow
from two discrete Lyapunov equations (X∞ = FX∞Fᵀ + E, Y = FYFᵀ + (Ŝ_start − X∞)):

    Σ_{j=0}^{n−1} X_j = nX∞ + Y − FⁿYFⁿᵀ,   X_n = X∞ + Fⁿ(X_0 − X∞)Fⁿᵀ,

so the cost after the transient does not grow with N. A sample that is not fully
measured sends the recursion back to exact steps (as the smoother does).
Frozen runs shorter than :data:`LYAPUNOV_MIN` steps, and every run when F is not stable,
are looped instead. Memory: N(n² + q² + 1) floats for the exact steps beyond the
smoother's own (all of them without ``steady``; the transient and the steps around gaps
with it), lent by the smoother's workspace.

Symmetric matrices (Q, R, P_0⁻¹): the gradient G_X returned is the symmetric matrix with
dL = ⟨G_X, dX⟩_F for every *symmetric* perturbation dX. Perturbing one off-diagonal pair
X_ij = X_ji by h therefore changes L by 2·G_ij·h, a diagonal entry by G_ii·h.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve, solve_discrete_lyapunov

from .smoother import gradient_matrices, pattern_matrices, smooth

LN2PI = float(np.log(2.0 * np.pi))
LYAPUNOV_MIN = 64   # frozen runs at least this long are summed by Lyapunov equations
                    # (shorter ones by the loop: a few n³ each, cheaper than two solves)
STABLE_RHO = 1.0 - 1e-9   # spectral radius of F below which the closed form is used
FLUSH = 1e-200            # relative size below which adjoint entries are set to zero
FLUSH_EVERY = 8           # adjoint steps between two such flushes
ADJ_CHUNK = 64            # exact steps per BLAS product of the adjoint's M_k-terms


# -- reverse sweep: the adjoint, forward in k -------------------------------------------


@njit(cache=True)
def _adjoint_step(Phi, PhiT, Gw, GwT, K, Ci, Shat, T, KMt, w, Qhat, Ksum, What, p, flush):
    """One adjoint step k (module doc), from Ŝ = Ŝ_{k−1} to Ŝ_k in place:

        T = ΦŜ,  M̂ = TΦᵀ,  E = K_BM̂K_Bᵀ + ½C⁻¹,  D = ½EΓwᵀ − K_BM̂,
        Ŝ_k = M̂ + ΓwD + (ΓwD)ᵀ   (= (I − ΓwK_B)M̂(I − ΓwK_B)ᵀ + ½ΓwC⁻¹Γwᵀ, symmetrized),

    Qhat += E, Ksum += K_B, What[p] += Ŝ_k (p ≥ 0). T and KMt = M̂K_Bᵀ stay for the caller,
    which adds 2M_kT to ∂L/∂Φ and −2M_kKMt to ∂L/∂Γw. ``w`` = (M̂, K_BM̂, E, EΓwᵀ, D, ΓwD)
    work arrays; ``PhiT``, ``GwT`` contiguous Φᵀ, Γwᵀ (BLAS is ~2× slower on transposed
    operands at this size). With ``flush``, entries of Ŝ_k below FLUSH·max|Ŝ_k| are set to
    zero: directions that the dynamics damp decay geometrically into subnormal numbers,
    whose arithmetic is ~100× slower (every FLUSH_EVERY steps is enough: no entry falls
    from FLUSH·max|Ŝ| to the subnormal range in so few steps)."""
    Mh, KM, E, EG, Dm, GD = w
    n, q = Phi.shape[0], Gw.shape[1]
    np.dot(Phi, Shat, T)
    np.dot(T, PhiT, Mh)
    if q > 0:
        np.dot(K, Mh, KM)
        for a in range(q):
            for j in range(n):
                KMt[j, a] = KM[a, j]
                Ksum[a, j] += K[a, j]
        np.dot(K, KMt, E)
        for a in range(q):
            for b in range(a, q):
                e = 0.5 * (E[a, b] + E[b, a] + Ci[a, b])
                E[a, b] = e
                E[b, a] = e
            for b in range(q):
                Qhat[a, b] += E[a, b]
        np.dot(E, GwT, EG)
        for a in range(q):
            for j in range(n):
                Dm[a, j] = 0.5 * EG[a, j] - KM[a, j]
        np.dot(Gw, Dm, GD)
    big = 0.0
    for i in range(n):
        for j in range(i, n):
            s = 0.5 * (Mh[i, j] + Mh[j, i])
            if q > 0:
                s += GD[i, j] + GD[j, i]
            Shat[i, j] = s
            Shat[j, i] = s
            big = max(big, abs(s))
    if flush:
        tiny = big * FLUSH
        for i in range(n):
            for j in range(n):
                if abs(Shat[i, j]) < tiny:
                    Shat[i, j] = 0.0
    if p >= 0:
        for i in range(n):
            for j in range(n):
                What[p, i, j] += Shat[i, j]


@njit(cache=True)
def _chunk_products(Mst, top, c, TB, ZB, P1, P2, Phat, Ghat):
    """∂L/∂Φ += 2Σ M_kT_k, ∂L/∂Γw −= 2Σ M_kKMt_k over the c exact steps with slots
    top−c+1 … top (T_k, KMt_k in the last c rows of TB, ZB, in the same order): one BLAS
    product each, Σ_k M_kᵀX_k = [M…]ᵀ[X…] (M_k symmetric)."""
    if c == 0:
        return
    n, q, ch = Mst.shape[1], ZB.shape[2], TB.shape[0]
    A = Mst[top - c + 1:top + 1].reshape(c * n, n)
    np.dot(A.T, TB[ch - c:].reshape(c * n, n), P1)
    for i in range(n):
        for j in range(n):
            Phat[i, j] += 2.0 * P1[i, j]
    if q > 0:
        np.dot(A.T, ZB[ch - c:].reshape(c * n, q), P2)
        for i in range(n):
            for a in range(q):
                Ghat[i, a] -= 2.0 * P2[i, a]


@njit(cache=True)
def _reverse(Phi, Gw, pat, slot, Mst, Kst, Cst, Minf, Kinf, Cinf, k_start, lyap_min,
             Shat, Phat, Ghat, Qhat, What):
    """Adjoint steps k = k_start … N−1 (Ŝ = Ŝ_{k_start−1} on entry). Step k is the
    smoother's downdate k → k−1: slot[k−1] ≥ 0 its stored M_k (Mst), K_B (Kst), C_k⁻¹ (Cst),
    −1 frozen (Minf, Kinf, Cinf). The M_k-products of runs of exact steps are taken
    ADJ_CHUNK steps at a time (:func:`_chunk_products`); those of frozen steps through
    Σ T_k, Σ KMt_k. Frozen runs shorter than ``lyap_min`` are looped; at a longer one the
    sweep stops and returns its (first, last) step for the Lyapunov sums; (N, N) when
    done."""
    N, n, q = pat.shape[0], Phi.shape[0], Gw.shape[1]
    ch = ADJ_CHUNK
    TB, ZB = np.empty((ch, n, n)), np.empty((ch, n, q))
    T, KMt = np.empty((n, n)), np.empty((n, q))
    w = (np.empty((n, n)), np.empty((q, n)), np.empty((q, q)), np.empty((q, n)),
         np.empty((q, n)), np.empty((n, n)))
    PhiT, GwT = np.ascontiguousarray(Phi.T), np.ascontiguousarray(Gw.T)
    P1, P2 = np.empty((n, n)), np.empty((n, q))
    Tsum, Zsum, Ksum = np.zeros((n, n)), np.zeros((n, q)), np.zeros((q, n))
    top = -1
    c = 0
    b = N
    k = k_start
    while k < N:
        sl = slot[k - 1]
        if sl >= 0:
            if c == ch or (c > 0 and sl != top - c):
                _chunk_products(Mst, top, c, TB, ZB, P1, P2, Phat, Ghat)
                c = 0
            if c == 0:
                top = sl
            r = ch - 1 - c
            _adjoint_step(Phi, PhiT, Gw, GwT, Kst[sl], Cst[sl], Shat, TB[r], ZB[r], w, Qhat,
                          Ksum, What, pat[k], k % FLUSH_EVERY == 0)
            c += 1
            k += 1
            continue
        b = k
        while b + 1 < N and slot[b] == -1:
            b += 1
        if b - k + 1 >= lyap_min:
            break
        for j_ in range(k, b + 1):
            _adjoint_step(Phi, PhiT, Gw, GwT, Kinf, Cinf, Shat, T, KMt, w, Qhat, Ksum, What,
                          pat[j_], j_ % FLUSH_EVERY == 0)
            for i in range(n):
                for j in range(n):
                    Tsum[i, j] += T[i, j]
                for a in range(q):
                    Zsum[i, a] += KMt[i, a]
        k = b + 1
    _chunk_products(Mst, top, c, TB, ZB, P1, P2, Phat, Ghat)
    np.dot(Minf, Tsum, P1)
    for i in range(n):
        for j in range(n):
            Phat[i, j] += 2.0 * P1[i, j]
    if q > 0:
        np.dot(Minf, Zsum, P2)
        for i in range(n):
            for a in range(q):
                Ghat[i, a] += Ksum[a, i] - 2.0 * P2[i, a]
    if k < N:
        return k, b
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


def _log_det(system, maneuver, P0inv, x0_known=False, steady=False, bp=None):
    """(L, G, LogDetInfo) from the smoother's backward pass ``bp`` with pivots (one is run
    when None: it reads z, but L does not depend on it)."""
    if bp is None:
        n = system.Phi.shape[0]
        bp = smooth(system, maneuver, np.zeros(n), P0inv, steady=steady, x0_known=x0_known,
                    pivots=True).backward
    Phi = np.ascontiguousarray(system.Phi, dtype=float)
    Gw = np.ascontiguousarray(system.Gamma_w, dtype=float)
    H = np.ascontiguousarray(system.H, dtype=float)
    Q, R = np.asarray(system.Q, dtype=float), np.asarray(system.R, dtype=float)
    N, n, q = maneuver.N, Phi.shape[0], Gw.shape[1]
    pat, masks = maneuver.patterns
    _, _, Rt = pattern_matrices(H, R, masks)
    full = _full_pattern(masks)
    Qinv = _spd_inv(Q) if q else np.zeros((0, 0))
    steps = max(N - 1, 0)
    piv, S00 = bp.pivots, bp.S0
    used = piv.M.shape[0]
    nfrozen = int(np.count_nonzero(bp.slot == -1))
    first = int(piv.first[0])
    ldsum = float(np.sum(piv.ld))
    if first >= 0:
        Minf, Kinf, Cinf = piv.M[first], bp.KBc, piv.Ci[first]
        ldsum += nfrozen * float(piv.ld[first])
    else:
        Minf, Kinf, Cinf = np.zeros((n, n)), np.zeros((q, n)), np.zeros((q, q))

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
        a, b = _reverse(Phi, Gw, pat, bp.slot, piv.M, bp.KB, piv.Ci, Minf, Kinf, Cinf, k,
                        lyap_min, Shat, Phat, Ghat, Qhat, What)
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
    ∂L/∂θ. Runs one smoothing pass for its pivots (L does not depend on z).
    """
    L, G, _ = _log_det(system, maneuver, P0inv, x0_known, steady)
    return L, G


def negative_log_likelihood(system, maneuver, x0bar, P0inv, x0_known=False, steady=False,
                            keep=None, workspace=None):
    """NLL = J* + L of one maneuver and its gradient matrices (module doc).

    J* and its envelope gradients come from one :func:`idbench.smoother.smooth` pass
    (Φ, Γu, Γw, H, D: :func:`idbench.smoother.gradient_matrices`; Q: −½Σ Q⁻¹ŵ_kŵ_kᵀQ⁻¹;
    R: −½Σ r_kr_kᵀ, r_k = R̃ν̂_k; P_0⁻¹: ½(x̂_0 − x̄_0)(x̂_0 − x̄_0)ᵀ), L and its gradient
    (:func:`log_det_terms`) from the pivots that pass keeps and one adjoint sweep. Returns
    (NLL, G) with G keyed "Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R" (+ "P0inv" as
    :func:`log_det_terms`), same conventions. ``keep``: a list that receives the smoothed
    x̂_0; ``workspace``: see :class:`idbench.smoother.Workspace`.
    """
    sm = smooth(system, maneuver, x0bar, P0inv, steady=steady, x0_known=x0_known,
                workspace=workspace, pivots=True)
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
    L, GL, _ = _log_det(system, maneuver, P0inv, x0_known, steady, bp=sm.backward)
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
