"""Adjoint (reverse-mode) gradient of the filter-error maximum-likelihood cost
(docs/methods.md §3), hand-written on the engine.

One maneuver, k = 0 … N−1: x_{k+1} = Φx_k + Γu u_k + Γw w_k, w ~ N(0, Q);
z_k = Hx_k + Du_k + v_k on the channels present at k, v ~ N(0, R); x_0 ~ N(x̄_0, P_0).
Both costs are filter-error-ml's (docs/methods.md §3), without the prior term:

* :func:`tv_cost_gradient` — the exact time-varying Kalman filter from (x̄_0, P_0),
  J = ½Σ_k(e_kᵀΣ_k⁻¹e_k + ln|Σ_k|) over the measured channels;
* :func:`steady_cost_gradient` — P from the filter DARE, R̄ = HPHᵀ + R, at a sample with
  outputs s present the gain K_s = PH_sᵀR̄_ss⁻¹ with the same P, the predictor-form filter
  from x̄_0, J = ½Σν_kᵀR̄_ss⁻¹ν_k + ½Σ ln|R̄_ss| (``steady_state=true``,
  ``innovation_covariance=riccati``).

Each returns (J, G) with G[X] = ∂J/∂X for X in Phi, Gamma_u, Gamma_w, H, D, Q, R in the
Frobenius convention dJ = ⟨G_X, dX⟩_F (G_Q, G_R symmetric: valid for symmetric
perturbations), "x0bar" and, time varying, "P0" (symmetric). :func:`dataset_gradient` sums
the α-weighted G over maneuvers and pulls them back to θ once (Model.pull_back).

Algorithm: ONE forward pass, then ONE backward (adjoint) sweep, whatever the number of
parameters (the exact filter's forward quantities are recomputed once, segment by segment:
checkpointing, below).

*Steady state.* The filter is the recursion x̄_{k+1} = A_p x̄_k + ΦK_p c_k + Γu u_k with
A_p = Φ(I − K_pH) and c_k = z_k − Du_k on the present channels; its adjoint
a_k = ∂J/∂x̄_k is a_{N−1} = −Hᵀr_{N−1}, a_k = A_pᵀa_{k+1} − Hᵀr_k (r_k = R̄_ss⁻¹ν_k). Both
recursions are compiled loops (O(n²) per sample); every other per-sample product (ν, r,
and all the sums Σa_{k+1}[x̄_k; u_k; ν_k]ᵀ, Σr_k[x̄_k; u_k; r_k]ᵀ) is one matrix product over
the record (BLAS), per measurement pattern. With b_k = Φᵀa_{k+1} and g_k = r_k + K_pᵀb_k:

    G_Φ = Σa_{k+1}x̂_kᵀ,  G_Γu = Σa_{k+1}u_kᵀ,  G_H = −Σg_kx̄_kᵀ,  G_D = −Σg_ku_kᵀ,
    G_{K_p} = Σ_{k∈p} b_kν_kᵀ,  G_{R̄_ss} = −½Σr_kr_kᵀ + ½N_p R̄_ss⁻¹,

then through K_s = PH_sᵀR̄_ss⁻¹ (M = G_{K_s}R̄_ss⁻¹: G_P += MH_s, G_{H_s} += MᵀP,
G_{R̄_ss} −= K_sᵀM) and R̄ = HPHᵀ + R (G_P += HᵀG_R̄H, G_H += 2G_R̄HP, G_R += G_R̄). The
adjoint of the DARE solution is ONE discrete Lyapunov equation, Λ = A_fᵀΛA_f + G_P
(A_f = Φ(I − KH)), independent of N and p, after which

    G_Φ += 2ΛΦP_u,  G_H −= 2KᵀΦᵀΛΦP_u,  G_Γw = 2ΛΓwQ,  G_Q = ΓwᵀΛΓw,  G_R += KᵀΦᵀΛΦK.

*Time varying.* A sample with pattern p enters through H_p (H with zero rows for the missing
channels), R_p (R_ss, and 1 on the diagonal of a missing channel) and e = 0 on missing
channels: Σ = H_pPH_pᵀ + R_p is then Σ_ss and an identity block, K and w vanish on the
missing channels, ln|Σ| and eᵀΣ⁻¹e are those of the present ones, and every per-sample
array keeps the shape of a full sample. Per sample: e = z − Du − H_px, Σ = LLᵀ
(Cholesky), Σ⁻¹ = L⁻ᵀL⁻¹, K = PH_pᵀΣ⁻¹, w = Σ⁻¹e, x̂ = x + Ke, P_u = P − KH_pP (= P − KΣKᵀ),
T = ΦP_u, x' = Φx̂ + Γu u, P' = sym(TΦᵀ) + ΓwQΓwᵀ. The backward sweep needs x, x̂, T, Kᵀ,
Σ⁻¹, w of every sample; it carries α = ∂J/∂x_k and Π = ∂J/∂P_k (symmetric) through the
adjoint of the Riccati recursion, O(n³) per sample: with α', Π' those of sample k+1,
β = Φᵀα', Π_u = ΦᵀΠ'Φ,

    g_e = w + Kᵀβ,   α = β − H_pᵀg_e,
    G_Σ = KᵀΠ_uK + ½Σ⁻¹ − ½wwᵀ − sym(Kᵀβwᵀ)          (present channel pairs only),
    Π  = sym(Π_u + H_pᵀ(G_ΣH_p − 2KᵀΠ_u) + βwᵀH_p),
    G_H += Z_kP_k − g_exᵀ with Z_k = wβᵀ − 2KᵀΠ_u + 2G_ΣH_p,   G_R += G_Σ,
    G_Φ += α'x̂ᵀ + 2Π'T,   G_Γu += α'uᵀ,   G_D −= g_euᵀ,   G_Γw = 2(ΣΠ')ΓwQ,  G_Q = Γwᵀ(ΣΠ')Γw,

and ∂J/∂x̄_0 = α_0, ∂J/∂P_0 = Π_0. The sums Σ2Π'T and ΣZ_kP_k (P_k = T_{k−1}Φᵀ + ΓwQΓwᵀ)
are matrix products over chunks of CHUNK samples, the outer products one product per
segment; the per-sample n×n products call BLAS dgemm directly.

*Checkpointing.* A record whose forward quantities fit in STORE_BUDGET (512 MiB: N up to
≈ 140 000 samples for BO-105) is one segment, stored whole, nothing recomputed. A longer
one is cut into segments of S = SEGMENT samples from its end (the first segment takes the
remainder). The forward
pass runs the filter segment by segment and keeps only (x_k, P_k, T_{k−1}) at each
segment's first sample; the backward sweep, from the last segment to the first, reruns the
same forward kernel from that checkpoint (the same arithmetic: J and the recomputed
quantities are those of one uninterrupted pass, bit for bit) into one buffer of S samples
and sweeps it back at once (the last segment's quantities are still there). S is a multiple
of CHUNK, so the chunk sums are those of the one-segment sweep; G differs from it by the
rounding of the per-segment outer products (~1e-15 relative). Each sample is filtered twice
and swept back once: on BO-105 (n = 12, m = 11) about 1.3× the time of storing the whole
record at N = 1e4 and 1e5 (hence the budget), the same time per sample at 1e6 (where
storing took 2.6× more, tools/adjoint_checkpoint.py); S from 1024 to 3072 samples within
3 % of each other, 4096 8 % slower at N = 1e6 (the buffer outgrows the cache), 2048
chosen.
Memory: S(n² + mn + m² + 4n + 3m) doubles for the buffer (≈ 3.8 KB per sample; S = N up
to the budget, then 7.8 MB for BO-105) and 2n² + n per segment for the checkpoints
(≈ 1.2 B per sample of the record), on top of the record itself.

Covariance entries below TINY in magnitude (1e-200) are set to zero in both sweeps, so
that states whose variance decays to nothing (noise-free lags; BO-105 with its proper P_0)
cannot drive the loops into subnormal arithmetic, a slowdown of about ten; the effect on J
and G is far below rounding.
"""
from __future__ import annotations

import numpy as np
import llvmlite.binding as _llvm
from numba import njit, types
from numba.extending import get_cython_function_address
from scipy.linalg import cho_solve, solve_discrete_lyapunov

from . import filtering as flt
from .kernels import cholesky_inplace as _chol
from .linalg import sym

KEYS = ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")
TINY = 1e-200          # covariance entries below this magnitude are flushed to zero
CHUNK = 64             # samples per BLAS product in the time-varying backward sweep
SEGMENT = 32 * CHUNK   # samples per checkpoint segment of the time-varying adjoint
STORE_BUDGET = 512 * 2 ** 20   # bytes of stored forward quantities before checkpointing


# -- helpers ------------------------------------------------------------------------------


def _groups(pat, npat):
    """(pattern, rows) for each measured pattern: rows a slice when every sample has it."""
    N = pat.shape[0]
    if npat == 1 and (N == 0 or pat.min() == 0):
        return [(0, slice(None))]
    out = []
    for p in range(npat):
        rows = np.flatnonzero(pat == p)
        if rows.size:
            out.append((p, rows))
    return out


# -- small matrix products: BLAS dgemm called directly ------------------------------------
# numba's np.dot costs ~25 ns of argument handling per call on top of dgemm; the exact filter
# makes a dozen 12×12 products per sample, so its kernels call scipy's BLAS dgemm (the one
# np.dot ends in) through an external symbol, which numba's on-disk cache keeps by name.

_llvm.add_symbol("idbench_adjoint_dgemm",
                 get_cython_function_address("scipy.linalg.cython_blas", "dgemm"))
_dgemm = types.ExternalFunction("idbench_adjoint_dgemm", types.void(*([types.voidptr] * 13)))


@njit(cache=True)
def _mm(A, tA, B, tB, C, iw, cw, dw):
    """C = op(A)op(B) for C-contiguous A, B, C; op transposes where tA, tB are 1. Work
    arrays: iw int32 (6), cw = [ord('N'), ord('T')] uint8, dw = [1.0, 0.0]. Row-major C is
    column-major Cᵀ = op(B)ᵀop(A)ᵀ: one column-major dgemm with the operands swapped."""
    n, p = C.shape
    iw[0] = p
    iw[1] = n
    iw[2] = A.shape[0] if tA else A.shape[1]
    iw[3] = B.shape[1]
    iw[4] = A.shape[1]
    iw[5] = p
    _dgemm(cw[tB:].ctypes, cw[tA:].ctypes, iw[0:].ctypes, iw[1:].ctypes, iw[2:].ctypes,
           dw[0:].ctypes, B.ctypes, iw[3:].ctypes, A.ctypes, iw[4:].ctypes, dw[1:].ctypes,
           C.ctypes, iw[5:].ctypes)


# -- steady state: the two recursions -------------------------------------------------------


@njit(cache=True)
def _steady_forward(AT, slot, F, x0, X):
    """X[0] = x̄_0, X[k+1] = A_{p_k}X[k] + F[k]; ``AT`` holds A_pᵀ, ``slot[k]`` its index."""
    N, n = X.shape
    x = x0.copy()
    xn = np.empty(n)
    for k in range(N):
        for i in range(n):
            X[k, i] = x[i]
        if k == N - 1:
            break
        A = AT[slot[k]]
        for i in range(n):
            xn[i] = F[k, i]
        for l in range(n):
            xl = x[l]
            for i in range(n):
                xn[i] += xl * A[l, i]
        for i in range(n):
            x[i] = xn[i]


@njit(cache=True)
def _steady_backward(A, slot, E, Aadj):
    """a_{N−1} = −E[N−1], a_k = A_{p_k}ᵀa_{k+1} − E[k] (the adjoint of _steady_forward)."""
    N, n = Aadj.shape
    a = np.zeros(n)
    an = np.empty(n)
    for k in range(N - 1, -1, -1):
        for i in range(n):
            an[i] = -E[k, i]
        if k < N - 1:
            M = A[slot[k]]
            for l in range(n):
                al = a[l]
                for i in range(n):
                    an[i] += al * M[l, i]
        for i in range(n):
            a[i] = an[i]
            Aadj[k, i] = an[i]


def _buffer(workspace, role, shape):
    """A record-length array: from the caller's idbench.smoother.Workspace (one per role and
    shape, reused by the next call) or fresh."""
    if workspace is None:
        return np.empty(shape)
    return workspace.take("adjoint." + role, shape)


def steady_cost_gradient(system, maneuver, x0bar, workspace=None):
    """(J, G) of the steady-state filter-error cost of one maneuver (docs/methods.md §3):
    J as filter-error-ml's ``filter_pass`` with steady_state=true, innovation_covariance=
    riccati (no prior term), G = ∂J/∂{Phi, Gamma_u, Gamma_w, H, D, Q, R, x0bar}.

    One forward pass, one backward sweep, one discrete Lyapunov equation. ``workspace``
    (idbench.smoother.Workspace) lends the record-length arrays. Raises
    idbench.filtering.FilterError where the DARE has no stabilizing solution or R̄_ss is not
    positive definite."""
    Phi, Gu, Gw, H, D, Q = (system.Phi, system.Gamma_u, system.Gamma_w, system.H, system.D,
                            system.Q)
    n, m, nu = Phi.shape[0], H.shape[0], Gu.shape[1]
    u, z, mask = maneuver.u, maneuver.z, maneuver.mask
    N = z.shape[0]
    pat, masks = maneuver.patterns
    npat = masks.shape[0]
    ss = flt.steady_gains(system)
    P, K = ss.P, ss.K
    Kp = flt.pattern_gains(ss, H, masks)               # (npat, n, m), zero missing columns
    groups = _groups(pat, npat)
    single = len(groups) == 1 and isinstance(groups[0][1], slice)
    # per pattern: R̄_ss (Cholesky, ln|R̄_ss|, R̄_ss⁻¹ embedded), ΦK_p, A_p = Φ − ΦK_pH
    chol, logdet, Rt = {}, np.zeros(npat), np.zeros((npat, m, m))
    PhiK = np.einsum("ij,pjk->pik", Phi, Kp)
    Aall = np.empty((npat + 1, n, n))                  # slot npat: nothing measured
    Aall[:npat] = Phi[None] - PhiK @ H
    Aall[npat] = Phi
    ATall = np.ascontiguousarray(np.swapaxes(Aall, 1, 2))
    for p, _ in groups:
        idx = np.flatnonzero(masks[p])
        try:
            Lc = np.linalg.cholesky(ss.Rbar[np.ix_(idx, idx)])
        except np.linalg.LinAlgError:
            raise flt.FilterError("innovation covariance not positive definite") from None
        chol[p] = (idx, Lc)
        logdet[p] = 2.0 * np.sum(np.log(np.diag(Lc)))
        Rt[p][np.ix_(idx, idx)] = sym(cho_solve((Lc, True), np.eye(idx.size)))
    slot = np.where(pat >= 0, pat, npat).astype(np.int64)
    counts = np.array([np.count_nonzero(pat == p) for p in range(npat)], dtype=float)
    # forward: F_k = ΦK_p(z_k − Du_k) + Γu u_k (K_p's missing columns are zero), the
    # recursion x̄_{k+1} = A_px̄_k + F_k into XU = [x̄ | u], ν = (z − [H D]XUᵀ) on present
    # channels, r = R̄_ss⁻¹ν
    XU = _buffer(workspace, "XU", (N, n + nu))
    XU[:, n:] = u
    F = _buffer(workspace, "F", (N, n))
    tmp = _buffer(workspace, "tmp", (N, n))
    if single:
        np.matmul(u, (Gu - PhiK[0] @ D).T, out=F)
        np.matmul(z, PhiK[0].T, out=tmp)
        F += tmp
    else:
        np.matmul(u, Gu.T, out=F)
        for p, rows in groups:
            F[rows] += z[rows] @ PhiK[p].T - u[rows] @ (PhiK[p] @ D).T
    _steady_forward(ATall, slot, F, np.asarray(x0bar, dtype=float), XU[:, :n])
    V = _buffer(workspace, "V", (N, m))
    np.matmul(XU, np.hstack([H, D]).T, out=V)
    np.subtract(z, V, out=V)
    if not mask.all():
        V *= mask
    Rr = _buffer(workspace, "Rr", (N, m))
    if single:
        np.matmul(V, Rt[0], out=Rr)
    else:
        Rr[:] = 0.0
        for p, rows in groups:
            Rr[rows] = V[rows] @ Rt[p]
    quad = 0.5 * float(np.einsum("ij,ij->", V, Rr))
    J = quad + 0.5 * float(counts @ logdet)
    # backward: a_k = A_pᵀa_{k+1} − Hᵀr_k
    E = tmp
    np.matmul(Rr, H, out=E)
    Aadj = _buffer(workspace, "Aadj", (N, n))
    _steady_backward(Aall, slot, E, Aadj)
    A1 = Aadj[1:]
    AXU = A1.T @ XU[:-1]                      # Σa_{k+1}[x̄_k; u_k]ᵀ
    RXU = Rr.T @ XU                           # Σr_k[x̄_k; u_k]ᵀ
    GPhi = AXU[:, :n].copy()
    GH = -RXU[:, :n]
    GD = -RXU[:, n:]
    GRbar = -0.5 * (Rr.T @ Rr)
    GK = np.zeros((npat, n, m))
    for p, rows in groups:
        if single:
            AXUp, AVp = AXU, A1.T @ V[:-1]
        else:
            r1 = rows[rows < N - 1]
            Ap = Aadj[r1 + 1]
            AXUp, AVp = Ap.T @ XU[r1], Ap.T @ V[r1]
        GPhi += AVp @ Kp[p].T                     # Σa_{k+1}(x̂_k − x̄_k)ᵀ
        GH -= PhiK[p].T @ AXUp[:, :n]             # −ΣK_pᵀb_k x̄_kᵀ, b_k = Φᵀa_{k+1}
        GD -= PhiK[p].T @ AXUp[:, n:]
        GK[p] = Phi.T @ AVp                       # Σb_kν_kᵀ
    # through K_s = PH_sᵀR̄_ss⁻¹ and R̄ = HPHᵀ + R
    GP = np.zeros((n, n))
    for p, _ in groups:
        idx, Lc = chol[p]
        Ks = Kp[p][:, idx]
        Ms = cho_solve((Lc, True), GK[p][:, idx].T).T                  # G_K R̄_ss⁻¹
        GP += Ms @ H[idx]
        GH[idx] += Ms.T @ P
        GRbar[np.ix_(idx, idx)] += -Ks.T @ Ms
        GRbar += 0.5 * counts[p] * Rt[p]
    GRbar = sym(GRbar)
    GP = sym(GP + H.T @ GRbar @ H)
    GH += 2.0 * GRbar @ H @ P
    GR = GRbar.copy()
    # the DARE: one discrete Lyapunov equation for its adjoint
    Lam = sym(solve_discrete_lyapunov(ss.Af.T, GP))
    LPhi = Lam @ Phi
    GPhi += 2.0 * LPhi @ ss.Pu
    PLP = Phi.T @ LPhi
    GH -= 2.0 * K.T @ PLP @ ss.Pu
    GR += K.T @ PLP @ K
    G = {"Phi": GPhi, "Gamma_u": AXU[:, n:].copy(), "Gamma_w": 2.0 * Lam @ Gw @ Q,
         "H": GH, "D": GD, "Q": sym(Gw.T @ Lam @ Gw), "R": sym(GR),
         "x0bar": Aadj[0].copy() if N else np.zeros(n)}
    return float(J), G


# -- exact time-varying filter ---------------------------------------------------------------


@njit(cache=True)
def _tv_forward(Phi, PhiT, GQG, pat, Hpb, HpTb, Rpb, C, GU, x, P, last, tiny, acc,
                X, Xh, Tst, Kst, Sst, Wst):
    """Time-varying Kalman filter over one segment (see the module docstring) storing x_k,
    x̂_k, T_k = ΦP_u,k, Kᵀ_k = Σ_k⁻¹H_pP_k, Σ_k⁻¹ and w_k = Σ_k⁻¹e_k (Σ⁻¹ = L⁻ᵀL⁻¹ from the
    Cholesky factor L) for its samples (local index k).

    ``x``, ``P`` hold x_k, P_k of the segment's first sample on entry and those of the sample
    after it on exit (unchanged after the record's last sample: ``last``, whose T is 0);
    ``acc`` = [½Σe_kᵀw_k, Σ ln|Σ_k|] is carried on from the previous segment, so that
    running the record in segments is the same arithmetic as in one.

    Pattern p = pat[k] (< 0: nothing measured) enters as H_p (H with zero rows for its
    missing channels), R_p (R_ss, and 1 on the diagonal of a missing channel) and
    e_k = 0 on missing channels: Σ is then R_ss's block and an identity block, so Kᵀ and w
    vanish on missing channels and every array keeps the shape of a full sample (dgemm on
    fixed shapes, :func:`_mm`). Returns False where some Σ_k is not positive definite."""
    N, m = C.shape
    n = Phi.shape[0]
    iw = np.zeros(6, dtype=np.int32)
    cw = np.array([78, 84], dtype=np.uint8)
    dw = np.array([1.0, 0.0])
    Pu = np.zeros((n, n))
    Pn = np.zeros((n, n))
    HP = np.zeros((m, n))
    L = np.zeros((m, m))
    Li = np.zeros((m, m))
    xh = np.zeros(n)
    e = np.zeros(m)
    quad = acc[0]
    logdet = acc[1]
    for k in range(N):
        for i in range(n):
            X[k, i] = x[i]
        p = pat[k]
        if p >= 0:
            Hp = Hpb[p]
            Rp = Rpb[p]
            Kt = Kst[k]
            S = Sst[k]
            w = Wst[k]
            _mm(Hp, 0, P, 0, HP, iw, cw, dw)  # H_pP
            _mm(HP, 0, HpTb[p], 0, L, iw, cw, dw)  # Σ = H_pPH_pᵀ + R_p (lower triangle)
            for a in range(m):
                s = C[k, a]                        # e = z − Du − H_px (0 where missing)
                for j in range(n):
                    s -= Hp[a, j] * x[j]
                e[a] = s
                for b in range(m):
                    L[a, b] += Rp[a, b]
            if not _chol(L, m):
                return False
            for a in range(m):                     # L⁻¹ by forward substitution
                for j in range(m):
                    Li[a, j] = 0.0
                Li[a, a] = 1.0
                for t in range(a):
                    lat = L[a, t]
                    if lat != 0.0:
                        for j in range(t + 1):
                            Li[a, j] -= lat * Li[t, j]
                d = L[a, a]
                logdet += 2.0 * np.log(d)
                for j in range(a + 1):
                    Li[a, j] /= d
            _mm(Li, 1, Li, 0, S, iw, cw, dw)  # Σ⁻¹ = L⁻ᵀL⁻¹
            _mm(S, 0, HP, 0, Kt, iw, cw, dw)  # Kᵀ = Σ⁻¹H_pP
            for i in range(n):
                xh[i] = x[i]
            for a in range(m):                     # w = Σ⁻¹e, x̂ = x + Ke
                s = 0.0
                for b in range(m):
                    s += S[a, b] * e[b]
                w[a] = s
                quad += 0.5 * e[a] * s
                ea = e[a]
                for i in range(n):
                    xh[i] += Kt[a, i] * ea
            _mm(HP, 1, Kt, 0, Pn, iw, cw, dw)  # P_u = P − PH_pᵀKᵀ
            for i in range(n):
                for j in range(n):
                    Pu[i, j] = P[i, j] - Pn[i, j]
        else:
            for i in range(n):
                xh[i] = x[i]
                for j in range(n):
                    Pu[i, j] = P[i, j]
        for i in range(n):
            Xh[k, i] = xh[i]
        T = Tst[k]
        if last and k == N - 1:
            for i in range(n):
                for j in range(n):
                    T[i, j] = 0.0
            break
        for i in range(n):                         # x' = Φx̂ + Γu u
            x[i] = GU[k, i]
        for l in range(n):
            xl = xh[l]
            for i in range(n):
                x[i] += xl * PhiT[l, i]
        _mm(Phi, 0, Pu, 0, T, iw, cw, dw)  # T = ΦP_u
        _mm(T, 0, PhiT, 0, Pn, iw, cw, dw)  # P' = TΦᵀ + ΓwQΓwᵀ, symmetrized
        for i in range(n):
            for j in range(n):
                s = GQG[i, j] + 0.5 * (Pn[i, j] + Pn[j, i])
                if -tiny < s < tiny:
                    s = 0.0
                P[i, j] = s
    acc[0] = quad
    acc[1] = logdet
    return True


@njit(cache=True)
def _tv_backward(Phi, PhiT, pat, pmm, Hpb, HpTb, P0, Tst, Kst, Sst, Wst, chunk, tiny,
                 first, last, alpha, Pi, Aadj, Ge, GR, G1, GZ, GZ0, SZ, SPi):
    """Adjoint sweep of :func:`_tv_forward` over one segment (see the module docstring;
    ``pmm`` the 0/1 matrix of present channel pairs per pattern; local index k). ``Tst`` has
    one more row than the segment: Tst[0] = T of the sample before it (unused when
    ``first``: the record's first segment), Tst[k + 1] = T_k. ``alpha``, ``Pi`` hold α, Π of
    the sample after the segment on entry (unused when ``last``: it ends the record) and
    α, Π of its first sample on exit. Writes α_k (Aadj), g_e,k (Ge); accumulates G_R (GR),
    Σ Π_{k+1}T_k (G1), Σ_{k≥1} Z_kT_{k−1} (GZ), Z_0P_0 (GZ0), Σ_{k≥1} Z_kᵀ (SZ),
    Σ Π_{k+1} (SPi). The n×n products call dgemm (:func:`_mm`), the chunk sums np.dot over
    chunks aligned on the segment's end."""
    N, m = Ge.shape
    n = Phi.shape[0]
    iw = np.zeros(6, dtype=np.int32)
    cw = np.array([78, 84], dtype=np.uint8)
    dw = np.array([1.0, 0.0])
    W = np.zeros((n, n))
    Pu = np.zeros((n, n))
    Dm = np.zeros((n, n))
    beta = np.zeros(n)
    hvec = np.zeros(n)
    Q1 = np.zeros((m, n))
    K = np.zeros((n, m))
    KPK = np.zeros((m, m))
    GS = np.zeros((m, m))
    GH = np.zeros((m, n))
    kb = np.zeros(m)
    Pib = np.zeros((chunk, n, n))
    Ztb = np.zeros((chunk, n, m))
    k1 = N
    while k1 > 0:
        k0 = max(0, k1 - chunk)
        for k in range(k1 - 1, k0 - 1, -1):
            jb = k - k0
            Pk = Pib[jb]
            Zt = Ztb[jb]
            if not (last and k == N - 1):
                for i in range(n):
                    for j in range(n):
                        Pk[i, j] = Pi[i, j]
                _mm(Pi, 0, Phi, 0, W, iw, cw, dw)  # Π_u = ΦᵀΠ'Φ
                _mm(PhiT, 0, W, 0, Pu, iw, cw, dw)
                for j in range(n):                 # β = Φᵀα'
                    beta[j] = 0.0
                for l in range(n):
                    al = alpha[l]
                    for j in range(n):
                        beta[j] += al * Phi[l, j]
            else:
                for i in range(n):
                    beta[i] = 0.0
                    for j in range(n):
                        Pu[i, j] = 0.0
                        Pk[i, j] = 0.0
            p = pat[k]
            if p < 0:
                for a in range(m):
                    Ge[k, a] = 0.0
                    for i in range(n):
                        Zt[i, a] = 0.0
                for i in range(n):
                    alpha[i] = beta[i]
                    for j in range(i, n):
                        s = 0.5 * (Pu[i, j] + Pu[j, i])
                        if -tiny < s < tiny:
                            s = 0.0
                        Pi[i, j] = s
                        Pi[j, i] = s
            else:
                HpT = HpTb[p]
                mm = pmm[p]
                Kt = Kst[k]
                S = Sst[k]
                w = Wst[k]
                _mm(Kt, 0, Pu, 0, Q1, iw, cw, dw)  # Q1 = KᵀΠ_u
                for a in range(m):
                    s = 0.0
                    for j in range(n):
                        K[j, a] = Kt[a, j]
                        s += Kt[a, j] * beta[j]
                    kb[a] = s                      # Kᵀβ
                    Ge[k, a] = w[a] + s            # g_e = w + Kᵀβ
                _mm(Q1, 0, K, 0, KPK, iw, cw, dw)  # KᵀΠ_uK
                for a in range(m):                 # G_Σ = KᵀΠ_uK + ½Σ⁻¹ − ½wwᵀ − sym(Kᵀβwᵀ)
                    wa = w[a]
                    ka = kb[a]
                    for b in range(m):
                        s = (KPK[a, b] + 0.5 * S[a, b]
                             - 0.5 * (wa * w[b] + ka * w[b] + wa * kb[b])) * mm[a, b]
                        GS[a, b] = s
                        GR[a, b] += s
                for j in range(n):                 # α = β − H_pᵀg_e, h = H_pᵀw
                    s = beta[j]
                    t = 0.0
                    for a in range(m):
                        s -= HpT[j, a] * Ge[k, a]
                        t += HpT[j, a] * w[a]
                    alpha[j] = s
                    hvec[j] = t
                _mm(GS, 0, Hpb[p], 0, GH, iw, cw, dw)  # G_ΣH_p
                for a in range(m):                 # Zᵀ = (wβᵀ − 2Q1 + 2G_ΣH_p)ᵀ; Q1 ← G_ΣH_p − 2Q1
                    wa = w[a]
                    for j in range(n):
                        q1 = Q1[a, j]
                        gh = GH[a, j]
                        Zt[j, a] = wa * beta[j] - 2.0 * q1 + 2.0 * gh
                        Q1[a, j] = gh - 2.0 * q1
                _mm(HpT, 0, Q1, 0, Dm, iw, cw, dw)  # H_pᵀ(G_ΣH_p − 2KᵀΠ_u)
                for i in range(n):                 # Π = sym(Π_u + Dm + βhᵀ)
                    bi = beta[i]
                    for j in range(n):
                        Dm[i, j] += Pu[i, j] + bi * hvec[j]
                for i in range(n):
                    for j in range(n):
                        s = 0.5 * (Dm[i, j] + Dm[j, i])
                        if -tiny < s < tiny:
                            s = 0.0
                        Pi[i, j] = s
            for i in range(n):
                Aadj[k, i] = alpha[i]
            if first and k == 0:
                GZ0 += np.dot(Zt.T, P0)            # Z_0P_0
        b = k1 - k0                                # the chunk's sums and BLAS products
        for jb in range(b):
            Pk = Pib[jb]
            for i in range(n):
                for j in range(n):
                    SPi[i, j] += Pk[i, j]
        s0 = 1 if first and k0 == 0 else 0
        for jb in range(s0, b):
            Zt = Ztb[jb]
            for i in range(n):
                for a in range(m):
                    SZ[i, a] += Zt[i, a]
        P2 = Pib[:b].reshape(b * n, n)
        T2 = Tst[k0 + 1:k1 + 1].reshape(b * n, n)
        G1 += np.dot(P2.T, T2)
        if b > s0:
            Z2 = Ztb[s0:b].reshape((b - s0) * n, m)
            T3 = Tst[k0 + s0:k1].reshape((b - s0) * n, n)
            GZ += np.dot(Z2.T, T3)
        k1 = k0


def _padded_patterns(H, R, masks):
    """Per measurement pattern: H_p (zero rows for missing channels), H_pᵀ, R_p (R_ss and
    1 on the diagonal of a missing channel) and the 0/1 matrix of present channel pairs."""
    npat, m = masks.shape
    sel = masks.astype(float)
    Hp = np.ascontiguousarray(H[None] * sel[:, :, None])
    HpT = np.ascontiguousarray(np.swapaxes(Hp, 1, 2))
    pair = sel[:, :, None] * sel[:, None, :]
    Rp = R[None] * pair + np.eye(m)[None] * (1.0 - sel)[:, None, :]
    return Hp, HpT, np.ascontiguousarray(Rp), pair


def segment_length(N, n, m):
    """Samples per checkpoint segment of the exact adjoint for a record of N samples with n
    states and m outputs: N itself (one segment, nothing recomputed) while the stored
    forward quantities, N(n² + mn + m² + 4n + 3m) doubles, fit in STORE_BUDGET bytes or
    N ≤ SEGMENT; else SEGMENT (a multiple of CHUNK, so that the backward sweep's chunks are
    the one-segment sweep's)."""
    per_sample = 8 * (n * n + m * n + m * m + 4 * n + 3 * m)
    if N <= SEGMENT or N * per_sample <= STORE_BUDGET:
        return max(N, 1)
    return SEGMENT


def tv_cost_gradient(system, maneuver, x0bar, P0, workspace=None, *, segment=None):
    """(J, G) of the exact time-varying filter-error cost of one maneuver from (x̄_0, P_0)
    (docs/methods.md §3): J = ½Σ(e_kᵀΣ_k⁻¹e_k + ln|Σ_k|), as idbench.smoother.kalman's
    quad + ½ logdet; G = ∂J/∂{Phi, Gamma_u, Gamma_w, H, D, Q, R, x0bar, P0}.

    One forward pass keeping (x_k, P_k, T_{k−1}) at the start of each segment of
    ``segment`` samples (default :func:`segment_length`; the first segment takes the
    remainder), then the backward sweep through the adjoint of the Riccati recursion,
    segment by segment from the last: each segment's forward quantities are recomputed from
    its checkpoint by the same kernel (the same arithmetic) into one segment-sized buffer
    just before it is swept back (the last segment's are still there from the forward
    pass). ``workspace`` (idbench.smoother.Workspace) lends the arrays. Raises
    idbench.filtering.FilterError when some Σ_k is not positive definite."""
    Phi, Gu, Gw, H, D, Q, R = (np.ascontiguousarray(a, dtype=float) for a in
                               (system.Phi, system.Gamma_u, system.Gamma_w, system.H,
                                system.D, system.Q, system.R))
    n, m = Phi.shape[0], H.shape[0]
    u, z, mask = maneuver.u, maneuver.z, maneuver.mask
    N = z.shape[0]
    pat, masks = maneuver.patterns
    Hp, HpT, Rp, pair = _padded_patterns(H, R, masks)
    if P0 is None:
        raise ValueError("the exact time-varying filter needs a proper P0 (None: diffuse)")
    P0 = sym(np.asarray(P0, dtype=float))
    x0bar = np.asarray(x0bar, dtype=float)
    GQG = sym(Gw @ Q @ Gw.T)
    PhiT = np.ascontiguousarray(Phi.T)
    S = segment_length(N, n, m) if segment is None else int(segment)
    nseg = max(1, -(-N // S))
    bounds = [0] + [N - (nseg - j) * S for j in range(1, nseg)] + [N]
    masked = not mask.all()
    # checkpoints and the segment buffers
    ckx, ckP, ckT = (_buffer(workspace, "tv.ckx", (nseg, n)),
                     _buffer(workspace, "tv.ckP", (nseg, n, n)),
                     _buffer(workspace, "tv.ckT", (nseg, n, n)))
    Cb, GUb = _buffer(workspace, "tv.C", (S, m)), _buffer(workspace, "tv.GU", (S, n))
    X, Xh = _buffer(workspace, "tv.X", (S, n)), _buffer(workspace, "tv.Xh", (S, n))
    Tb = _buffer(workspace, "tv.T", (S + 1, n, n))
    Kb, Sb = _buffer(workspace, "tv.K", (S, m, n)), _buffer(workspace, "tv.S", (S, m, m))
    Wb, Geb = _buffer(workspace, "tv.w", (S, m)), _buffer(workspace, "tv.Ge", (S, m))
    Ab = _buffer(workspace, "tv.Aadj", (S + 1, n))

    def forward(j, x, P, acc):
        """Segment j's forward quantities into the buffers, from x, P (advanced in place)."""
        k0, k1 = bounds[j], bounds[j + 1]
        b = k1 - k0
        C = Cb[:b]                                 # z − Du, 0 on missing channels
        np.matmul(u[k0:k1], D.T, out=C)
        np.subtract(z[k0:k1], C, out=C)
        if masked:
            C *= mask[k0:k1]
        np.matmul(u[k0:k1], Gu.T, out=GUb[:b])
        if not _tv_forward(Phi, PhiT, GQG, pat[k0:k1], Hp, HpT, Rp, C, GUb[:b], x, P,
                           k1 == N, TINY, acc, X[:b], Xh[:b], Tb[1:b + 1], Kb[:b], Sb[:b],
                           Wb[:b]):
            raise flt.FilterError("innovation covariance not positive definite")

    acc = np.zeros(2)                              # [½Σe_kᵀw_k, Σ ln|Σ_k|]
    x, P = x0bar.copy(), P0.copy()
    ckT[0] = 0.0
    for j in range(nseg):
        ckx[j], ckP[j] = x, P
        if j:
            ckT[j] = Tb[bounds[j] - bounds[j - 1]]   # T of the sample before segment j
        forward(j, x, P, acc)
    J = acc[0] + 0.5 * acc[1]
    GR, G1, GZ, GZ0, SZt = (np.zeros((m, m)), np.zeros((n, n)), np.zeros((m, n)),
                            np.zeros((m, n)), np.zeros((n, m)))
    SPi, Pi, alpha = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
    AXh, AU = np.zeros((n, n)), np.zeros((n, u.shape[1]))
    GeX, GeU = np.zeros((m, n)), np.zeros((m, u.shape[1]))
    for j in range(nseg - 1, -1, -1):
        k0, k1 = bounds[j], bounds[j + 1]
        b = k1 - k0
        if j < nseg - 1:
            forward(j, ckx[j].copy(), ckP[j].copy(), np.zeros(2))
        Tb[0] = ckT[j]
        Ab[b] = alpha                              # α of the sample after the segment
        _tv_backward(Phi, PhiT, pat[k0:k1], pair, Hp, HpT, P0, Tb[:b + 1], Kb[:b], Sb[:b],
                     Wb[:b], CHUNK, TINY, j == 0, j == nseg - 1, alpha, Pi, Ab[:b],
                     Geb[:b], GR, G1, GZ, GZ0, SZt, SPi)
        h = b - 1 if k1 == N else b                # Σα_{k+1}[x̂_k; u_k]ᵀ over k < N − 1
        if h > 0:
            AXh += Ab[1:h + 1].T @ Xh[:h]
            AU += Ab[1:h + 1].T @ u[k0:k0 + h]
        GeX += Geb[:b].T @ X[:b]
        GeU += Geb[:b].T @ u[k0:k1]
    G = {"Phi": AXh + 2.0 * G1, "Gamma_u": AU,
         "Gamma_w": 2.0 * SPi @ Gw @ Q, "H": GZ0 + GZ @ Phi.T + SZt.T @ GQG - GeX,
         "D": -GeU, "Q": sym(Gw.T @ SPi @ Gw), "R": sym(GR),
         "x0bar": alpha.copy() if N else np.zeros(n), "P0": sym(Pi)}
    return float(J), G


# -- several maneuvers, pulled back to θ --------------------------------------------------------


def dataset_gradient(model, theta, dataset, x0bar, P0=None, steady=False, workspace=None):
    """(Σ_j α_j J_j, ∇θ) over the maneuvers of ``dataset`` (docs/methods.md §3; no prior
    term): the α-weighted G matrices are summed, then pulled back to θ once
    (Model.pull_back: continuous-time models through one Fréchet adjoint, noise
    parameters through G_Q, G_R). ``P0`` is used by the time-varying cost only;
    ``workspace`` (idbench.smoother.Workspace, e.g. Problem.workspace) lends the
    record-length arrays."""
    theta = np.asarray(theta, dtype=float)
    system = model.system(theta)
    total, J = None, 0.0
    for man, alpha in zip(dataset.maneuvers, dataset.weights):
        if steady:
            Jj, G = steady_cost_gradient(system, man, x0bar, workspace)
        else:
            Jj, G = tv_cost_gradient(system, man, x0bar, P0, workspace)
        J += alpha * Jj
        total = ({k: alpha * G[k] for k in KEYS} if total is None else
                 {k: total[k] + alpha * G[k] for k in KEYS})
    return J, model.pull_back(theta, total)
