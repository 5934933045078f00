"""The tangent pass: the exact Hessian of the concentrated cost J*(θ) (docs/methods.md §9).

With s = (x_0, w_0 … w_{N−2}) and J(s, θ) = ½‖A(θ)s − b(θ)‖², the smoother gives
ŝ(θ) = argmin_s J and J*(θ) = J(ŝ, θ), its gradient by the envelope theorem (paper eq. 7,
:func:`idbench.smoother.gradient_matrices`), and

    ∇²J* = J_θθ − J_θs (AᵀA)⁻¹ J_sθ   at ŝ,      ∂ŝ/∂θ = −(AᵀA)⁻¹ J_sθ.

In state-space form ½dθᵀ∇²J*dθ is the minimum of the second variation of the smoother's
Lagrangian — a smoothing problem with the *same* Φ, Γw, H, Q, R, P_0 (the same AᵀA, hence
the same backward-information-filter gains) and new data, linear in dθ (rows: one per
parameter i):

    X_{k+1} = Φ X_k + Γw δw_k + F_k,        F_k = ∂_iΦ x̂_k + ∂_iΓu u_k + ∂_iΓw ŵ_k,
    ½X_0ᵀP_0⁻¹X_0 + ½Σ δw_kᵀQ⁻¹δw_k + ½Σ (H X_k + E_k)ᵀR̃_k(H X_k + E_k)
        + Σ ℓx_kᵀX_k + ℓw_kᵀδw_k + ½Σ_X ⟨G_X, ∂²X[dθ, dθ]⟩,
    E_k = ∂_iH x̂_k + ∂_iD u_k,   ℓx_k = ∂_iΦᵀλ_{k+1} − ∂_iHᵀr_k,   ℓw_k = ∂_iΓwᵀλ_{k+1},

(λ_N = 0) whose minimizer is X = ∂x̂/∂θ·dθ, δw = ∂ŵ/∂θ·dθ. Its value follows from the
backward information filter alone, V_k(X) = ½XᵀS_kX − Y_kᵀX + ½dθᵀΠ_kdθ, Y_k (n × p) and
Π_k (p × p) carried along with the nominal gains (:func:`_sweep`):

    ∇²J* = Π_0 − Y_0ᵀ(S_0 + P_0⁻¹)⁻¹Y_0 + Σ_X ⟨G_X, ∂²X⟩       (Y_0 term absent, x_0 known).

Without ℓx, ℓw (and the ∂²X term) the same recursion gives the variable-projection
Gauss–Newton matrix J_redᵀJ_red, J_red = (I − A(AᵀA)⁻¹Aᵀ)∂_θr (the value of
min ½‖Aδs + ∂_θr dθ‖², positive semi-definite): the sweep carries 2p columns, [exact |
Gauss–Newton]. ∂x̂/∂θ, ∂ŵ/∂θ come from one forward pass over the stored Y when asked for.

Cost: one Riccati recursion, the smoother's own (:func:`idbench.smoother.backward_pass`
with ``store_S``, its steady-state freezing rule included: K_B, S_{k|k} and C_k⁻¹ stored
per exact step, one set for all frozen steps), from which K_BΦ, T_k = Φᵀ(I − ΓwK_B)ᵀ and
ΓwL_k (C_k⁻¹ = L_kL_kᵀ) follow batched over the stored steps, outside any loop; then
one backward sweep whose only sequential part is Y_k = Y_{k+1}T_kᵀ + B_k — one
(p × n)(n × n + q) product per sample; the right-hand sides B_k (from the nominal signals
and the jacobians, premultiplied by the frozen gains), the whitened innovations and every
sum over time are matrix products over chunks of the record (BLAS 3). Memory O(chunk·p·n)
besides the stored gains (the smoother's K_B, S, C⁻¹, M_k and K_BΦ, [Tᵀ | ΓwL] per exact
step) and N·p·n for the tangents when asked for.

The second derivatives of the model matrices (:func:`second_term`) are exact: expression
Hessians of the parse trees and, in continuous time, the second Fréchet derivative of the
zero-order hold (block Fréchet derivatives, all parameters at once).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve, expm_frechet

from .expr import affine_form
from .linalg import expm_frechet_many, positive_definite
from .smoother import gradient_matrices, pattern_matrices, smooth

CHUNK = 128                 # samples per block of matrix products (in cache: 128 beat 256 by
                            # 15–25 % on BO-105 and the scalar model at 1e5, 64 lost on the latter)
MANY_PATTERNS = 32          # more measurement patterns: Σ E R̃ Eᵀ by chunks, not by pattern
MATS = ("Phi", "Gamma_u", "Gamma_w", "H", "D")


# -- compiled loops --------------------------------------------------------------------

@njit(cache=True)
def _chain_backward(M, slots, add, badd, out, wb):
    """Backward over a chunk, t = c−1 … 0 (``out`` has c+1 rows, the last one given):
    V = out[t+1] @ M[slots[t]] with M = [T_kᵀ | ΓwL_k] (C_k⁻¹ = L_kL_kᵀ), then

        out[t] = V[:, :n] + add[t]          (Y_k = Y_{k+1}T_kᵀ + B_k),
        wb[:, t] = V[:, n:] + badd[t]       (β_kL_k, the whitened innovations)."""
    c, P, n = add.shape
    w = M.shape[2]
    V = np.empty((P, w))
    for t in range(c - 1, -1, -1):
        np.dot(out[t + 1], M[slots[t]], V)
        for j in range(P):
            for i in range(n):
                out[t, j, i] = V[j, i] + add[t, j, i]
            for i in range(n, w):
                wb[j, t, i - n] = V[j, i] + badd[t, j, i - n]


@njit(cache=True)
def _chain_forward(M, slots, add, out):
    """out[t+1] = out[t] @ M[slots[t]] + add[t] for t = 0 … c−1 (out has c+1 rows)."""
    c, P, n = add.shape
    V = np.empty((P, n))
    for t in range(c):
        np.dot(out[t], M[slots[t]], V)
        for j in range(P):
            for i in range(n):
                out[t + 1, j, i] = V[j, i] + add[t, j, i]


# -- products over a chunk -------------------------------------------------------------

def _rmul(X, mats, slots):
    """X[t] @ mats[slots[t]] for every row t of the chunk: one product when the slot is
    the same throughout (frozen gains, one measurement pattern), batched otherwise."""
    c, r, k = X.shape
    if c == 0:
        return np.zeros((0, r, mats.shape[2]))
    s0 = slots[0]
    if np.all(slots == s0):
        return (X.reshape(c * r, k) @ mats[s0]).reshape(c, r, -1)
    return np.matmul(X, mats[slots])


@dataclass(frozen=True)
class Curvature:
    """J*, its gradient, exact Hessian and Gauss–Newton matrix (docs/methods.md §9).

    ``G`` the gradient matrices (``Phi`` … ``D``) of the cost (α-weighted sums for a
    dataset); ``dx`` (p, N, n) = ∂x̂/∂θ_i and ``dw`` (p, N−1, q) = ∂ŵ/∂θ_i when asked for
    (one maneuver). Unpacks as ``J, grad, hessian, gauss_newton``.
    """
    cost: float
    grad: np.ndarray
    hessian: np.ndarray
    gauss_newton: np.ndarray
    G: dict = field(repr=False)
    dx: np.ndarray | None = field(default=None, repr=False)
    dw: np.ndarray | None = field(default=None, repr=False)
    initial_states: tuple = ()       # the smoothed x̂_0 of each maneuver

    def __iter__(self):
        return iter((self.cost, self.grad, self.hessian, self.gauss_newton))

    def newton(self):
        """(matrix, name) for a Newton step: the exact Hessian where it is positive
        definite (Cholesky succeeds), otherwise the Gauss–Newton matrix."""
        if positive_definite(self.hessian):
            return self.hessian, "hessian"
        if self.gauss_newton is None:
            raise np.linalg.LinAlgError("Hessian not positive definite, no Gauss–Newton matrix")
        return self.gauss_newton, "gauss-newton"


def _pull(jac, G):
    """Σ_X ⟨G_X, ∂X/∂θ_i⟩ with dense jacobians (p, rows, cols)."""
    return sum(np.tensordot(jac[k], G[k], axes=([1, 2], [0, 1])) for k in MATS)


class _Gains:
    """The smoother's Riccati quantities by slot, arranged for the row-vector sweeps.

    From its backward pass (:func:`idbench.smoother.backward_pass` with ``store_S``: K_B,
    S_{k|k}, C_k⁻¹ of every exact step) — transition k uses the slot of its exact step, a
    frozen transition the slot of the step whose gains froze (the smoother's own frozen
    gains, reused after every re-convergence) — and, per slot, by batched products
    outside any loop (docs/methods.md §9):

        S = S_{k+1|k+1},  C⁻¹ = LLᵀ,  K_BΦ,  [Tᵀ | ΓwL],  Tᵀ = (I − ΓwK_B)Φ.

    ``tslot[k]`` the slot of transition k (the last sample, without one, repeats k = N−2);
    ``S0`` = S_{0|0}."""

    def __init__(self, bp, Phi, Gw):
        n, q = Phi.shape[0], Gw.shape[1]
        KB, S, Ci = bp.KB, bp.Sk, bp.pivots.Ci
        used = KB.shape[0]
        if used == 0:                    # one sample, no transition: one idle slot
            KB, S, Ci = np.zeros((1, q, n)), np.zeros((1, n, n)), np.eye(q)[None]
            used = 1
        self.S, self.Ci, self.KB = S, Ci, KB
        self.KBPhi = (KB.reshape(used * q, n) @ Phi).reshape(used, q, n)
        self.Lc = np.linalg.cholesky(Ci) if q else Ci                # C⁻¹ = L Lᵀ
        TG = np.empty((used, n, n + q))
        TG[:, :, :n] = Phi - np.tensordot(Gw, self.KBPhi, axes=([1], [1])).transpose(1, 0, 2)
        TG[:, :, n:] = np.tensordot(Gw, self.Lc, axes=([1], [1])).transpose(1, 0, 2)
        self.TG = TG
        self.Tt = TG[:, :, :n]
        self.Gw = Gw
        N = bp.slot.shape[0] + 1
        tsl = np.zeros(N, dtype=np.int64)
        tsl[:-1] = np.where(bp.slot >= 0, bp.slot, bp.pivots.first[0])
        if N > 1:
            tsl[-1] = tsl[-2]
        self.tslot = tsl
        self.S0 = bp.S0

    def forward_maps(self):
        """T, (K_BΦ)ᵀ, K_Bᵀ = SΓwC⁻¹, (C⁻¹Γwᵀ)ᵀ by slot: what the forward pass needs."""
        tr = (0, 2, 1)
        return (np.ascontiguousarray(self.Tt.transpose(tr)),
                np.ascontiguousarray(self.KBPhi.transpose(tr)),
                np.ascontiguousarray(self.KB.transpose(tr)), np.matmul(self.Gw, self.Ci))


def hessian(system, jacobians, maneuver, x0bar, P0inv, x0_known=False, steady=False,
            second=None, gauss_newton=True, tangents=False, exact=True):
    """J*, ∇θJ*, the exact Hessian ∇²J* and the Gauss–Newton matrix of one maneuver.

    ``jacobians``: the dict of ``model.system(θ, jacobians=True)`` (∂X/∂θ, (p, rows, cols)
    for X = Phi, Gamma_u, Gamma_w, H, D). ``second``: optional callable G ↦ (p, p) adding
    Σ_X ⟨G_X, ∂²X/∂θ_i∂θ_j⟩ (:func:`second_term`; None: matrices affine in θ).
    ``gauss_newton`` False skips the Gauss–Newton matrix, ``exact`` False the exact Hessian
    (half the columns each; None in the result). ``tangents`` (with ``exact``): also return
    ∂x̂/∂θ and ∂ŵ/∂θ (one forward sweep more). x̄_0, P_0⁻¹ (None: diffuse), ``x0_known``
    and ``steady`` as :func:`idbench.smoother.smooth`; no prior on θ here
    (:func:`dataset_hessian` adds it). Cost: one smoother pass (whose Riccati recursion
    gives every gain of the sweep) and one backward sweep with p (2p) columns
    (docs/methods.md §9). Returns a :class:`Curvature`.
    """
    sm = smooth(system, maneuver, x0bar, P0inv, steady=steady, x0_known=x0_known,
                store_S=True)
    G = gradient_matrices(sm, maneuver.u)
    jac = {k: np.asarray(jacobians[k], dtype=float) for k in MATS}
    grad = _pull(jac, G)
    if tangents and not exact:
        raise ValueError("the tangents come with the exact columns")
    Hs, GN, dx, dw = _sweep(system, jac, maneuver, sm, P0inv, x0_known, gauss_newton,
                            tangents, exact)
    if second is not None and exact:
        S2 = second(G)
        Hs = Hs + 0.5 * (S2 + S2.T)
    return Curvature(float(sm.cost), grad, Hs, GN, G, dx, dw, (sm.x[0].copy(),))


def _sweep(system, jac, maneuver, sm, P0inv, x0_known, gauss_newton, tangents, exact=True):
    """The tangent problems' backward sweep and the value of the second variation
    (module docstring): H = Π_0 − Y_0(S_0 + P_0⁻¹)⁻¹Y_0ᵀ, accumulated as

        Π = Σ_k F_kS_{k+1}F_kᵀ − Y_{k+1}F_kᵀ − F_kY_{k+1}ᵀ − β_kC_k⁻¹β_kᵀ + Σ_k E_kR̃_kE_kᵀ,
        β_k = (Y_{k+1} − F_kS_{k+1})Γw − ℓw_k       (rows: one per parameter),

    the sums over k as products over chunks of the record. Columns 0…p−1 carry the data of
    the exact Hessian (F, E, ℓx, ℓw), columns p…2p−1 those of the Gauss–Newton matrix
    (F, E). A chunk whose gains are frozen and whose samples share one measurement pattern
    takes its right-hand sides straight from the nominal signals (jacobians premultiplied
    by the frozen gains); the others form F, E, ℓ first."""
    Phi, Gw, H = system.Phi, system.Gamma_w, system.H
    u = maneuver.u
    N, n, q, m, nu = u.shape[0], Phi.shape[0], Gw.shape[1], H.shape[0], u.shape[1]
    p = jac["Phi"].shape[0]
    kinds = ("exact",) * exact + ("gauss-newton",) * bool(gauss_newton)   # column groups
    groups = len(kinds)
    P = groups * p
    nz = n + nu + q
    pat, masks = maneuver.patterns
    Rt = pattern_matrices(H, system.R, masks)[2]
    gains = _Gains(sm.backward, Phi, Gw)          # the smoother's gains (one Riccati)
    # R̃_p and R̃_pH by pattern, with a zero slot (the last) for samples without data
    Rz = np.concatenate([Rt, np.zeros((1, m, m))])
    RH = np.matmul(Rz, H)
    psl = np.where(pat >= 0, pat, Rz.shape[0] - 1).astype(np.int64)

    # nominal rows: z_k = [x̂ u ŵ], [x̂ u], λ_{k+1}, [λ_{k+1} r_k]  (λ_N = 0, ŵ_{N−1} = 0)
    Z = np.zeros((N, nz))
    Z[:, :n], Z[:, n:n + nu], Z[:N - 1, n + nu:] = sm.x, u, sm.w
    XU = Z[:, :n + nu]
    L1 = np.zeros((N, n))
    L1[:N - 1] = sm.lam[1:]
    LR = np.concatenate([L1, sm.r], axis=1)
    # jacobians arranged so that each piece of data is one product per chunk:
    # F_k = z_k JF, E_k = [x̂ u]_k JE, ℓx_k = [λ_{k+1} r_k] JLx, ℓw_k = λ_{k+1} JLw (rows)
    dPhi, dGu, dGw, dH, dD = (jac[k] for k in MATS)
    JF3 = np.ascontiguousarray(np.concatenate([dPhi, dGu, dGw], axis=2).transpose(2, 0, 1))
    JE3 = np.ascontiguousarray(np.concatenate([dH, dD], axis=2).transpose(2, 0, 1))
    JLx3 = np.ascontiguousarray(np.concatenate([dPhi, -dH], axis=1).transpose(1, 0, 2))
    JLw3 = np.ascontiguousarray(dGw.transpose(1, 0, 2))
    JF, JE = JF3.reshape(nz, p * n), JE3.reshape(n + nu, p * m)
    JLx, JLw = JLx3.reshape(n + m, p * n), JLw3.reshape(n, p * q)

    def data(k0, k1):
        c = k1 - k0
        Fr = (Z[k0:k1] @ JF).reshape(c, p, n)
        if k1 == N:
            Fr[-1] = 0.0                       # no transition after the last sample
        Er = (XU[k0:k1] @ JE).reshape(c, p, m)
        Lx = (LR[k0:k1] @ JLx).reshape(c, p, n)
        Lw = (L1[k0:k1] @ JLw).reshape(c, p, q)
        return Fr, Er, Lx, Lw

    bounds = list(range(0, N, CHUNK)) + [N]
    chunks = list(zip(bounds[:-1], bounds[1:]))
    patterns = np.unique(psl)
    many = patterns.size > MANY_PATTERNS
    ZLR = np.concatenate([Z, LR], axis=1)
    ZL1 = np.concatenate([Z, L1], axis=1)
    fast = {}

    def frozen_maps(s0, pid):
        """Frozen gains, one pattern: B_k = [z_k λ_{k+1} r_k] JBf (exact columns), z_k JBa
        (Gauss–Newton columns); (β_k − Y_{k+1}Γw)L = [z_k λ_{k+1}] J0f, z_k J0a."""
        key = (int(s0), int(pid))
        if key not in fast:
            JFS = np.matmul(JF3, gains.S[s0])                        # F S = z (JF S)
            JBa = -np.matmul(JFS, gains.Tt[s0])
            JBa[:n + nu] -= np.matmul(JE3, RH[pid])
            JBc = -JLx3.copy()
            JBc[:n] += np.matmul(JLw3, gains.KBPhi[s0])
            Lc = gains.Lc[s0]
            J0a = -np.matmul(JFS, Gw @ Lc).reshape(nz, p * q)
            JLwL = np.matmul(JLw3, Lc).reshape(n, p * q)
            JBa = JBa.reshape(nz, p * n)
            JER = np.matmul(JE3, Rz[pid]).reshape(n + nu, p * m) if many else None
            fast[key] = (np.concatenate([JBa, JBc.reshape(n + m, p * n)]), JBa,
                         np.concatenate([J0a, -JLwL]), J0a, JER, JFS, np.zeros((nz, nz)))
        return fast[key]

    AzY = np.zeros((nz, P * n))            # Σ z_k ⊗ Y_{k+1}
    AzFS = np.zeros((nz, p * n))           # Σ z_k ⊗ F_kS_{k+1} (chunks not frozen)
    AxER = np.zeros((n + nu, p * m)) if many else None   # Σ [x̂ u]_k ⊗ E_kR̃_k
    Gb = np.zeros((groups, p, p))          # Σ β_kC_k⁻¹β_kᵀ
    Yf = np.empty((N + 1, p, n)) if tangents else None
    Ynext = np.zeros((P, n))
    for k0, k1 in reversed(chunks):
        c = k1 - k0
        ts = gains.tslot[k0:k1]
        ps = psl[k0:k1]
        B = np.empty((c, P, n))
        badd = np.empty((c, P, q))
        B2, b2 = B.reshape(c, P * n), badd.reshape(c, P * q)
        if k1 < N and np.all(ts == ts[0]) and np.all(ps == ps[0]):
            JBf, JBa, J0f, J0a, JER, _, Gzz = frozen_maps(ts[0], ps[0])
            for g, kind in enumerate(kinds):
                bc, wc = slice(g * p * n, (g + 1) * p * n), slice(g * p * q, (g + 1) * p * q)
                if kind == "exact":
                    np.matmul(ZLR[k0:k1], JBf, out=B2[:, bc])
                    np.matmul(ZL1[k0:k1], J0f, out=b2[:, wc])
                else:
                    np.matmul(Z[k0:k1], JBa, out=B2[:, bc])
                    np.matmul(Z[k0:k1], J0a, out=b2[:, wc])
            Gzz += Z[k0:k1].T @ Z[k0:k1]
            if many:
                AxER += XU[k0:k1].T @ (XU[k0:k1] @ JER)
        else:
            Fr, Er, Lx, Lw = data(k0, k1)
            FS = _rmul(Fr, gains.S, ts)
            common = -_rmul(FS, gains.Tt, ts) - _rmul(Er, RH, ps)
            FSG = (FS.reshape(c * p, n) @ Gw).reshape(c, p, q)
            for g, kind in enumerate(kinds):
                cols = slice(g * p, (g + 1) * p)
                if kind == "exact":
                    B[:, cols] = common + _rmul(Lw, gains.KBPhi, ts) - Lx
                    badd[:, cols] = _rmul(-FSG - Lw, gains.Lc, ts)
                else:
                    B[:, cols] = common
                    badd[:, cols] = _rmul(-FSG, gains.Lc, ts)
            AzFS += Z[k0:k1].T @ FS.reshape(c, p * n)
            if many:
                AxER += XU[k0:k1].T @ _rmul(Er, Rz, ps).reshape(c, p * m)
        Y = np.empty((c + 1, P, n))
        Y[c] = Ynext
        wb = np.empty((P, c, q))
        _chain_backward(gains.TG, ts, B, badd, Y, wb)
        for g in range(groups):
            a = wb[g * p:(g + 1) * p].reshape(p, c * q)
            Gb[g] += a @ a.T
        AzY += Z[k0:k1].T @ Y[1:].reshape(c, P * n)
        if tangents:
            Yf[k0 + 1:k1 + 1] = Y[1:, :p]
        Ynext = Y[0].copy()
    Y0 = Ynext
    if tangents:
        Yf[0] = Y0[:p]

    # Π_0 from the accumulated sums, then the value at the optimal initial state
    FSF = np.tensordot(JF3, AzFS.reshape(nz, p, n), axes=([0, 2], [0, 2]))
    for *_, JFS, Gzz in fast.values():
        FSF += np.tensordot(JF3, np.tensordot(Gzz, JFS, axes=([1], [0])),
                            axes=([0, 2], [0, 2]))
    if many:
        ERE = np.tensordot(JE3, AxER.reshape(n + nu, p, m), axes=([0, 2], [0, 2]))
    else:
        ERE = np.zeros((p, p))
        for pid in patterns:
            if pid == Rz.shape[0] - 1:
                continue
            rows = XU[psl == pid]
            K = np.tensordot(rows.T @ rows, JE3, axes=([1], [0])) @ Rz[pid]
            ERE += np.tensordot(JE3, K, axes=([0, 2], [0, 2]))
    YF = np.tensordot(AzY.reshape(nz, P, n), JF3, axes=([0, 2], [0, 2]))   # (P, p)
    if x0_known:
        A0f = None
    else:
        A0 = gains.S0 + (P0inv if P0inv is not None else 0.0)
        try:
            A0f = cho_factor(0.5 * (A0 + A0.T))
        except np.linalg.LinAlgError:
            raise np.linalg.LinAlgError("initial state not determined by the data "
                                        "(diffuse prior and S_{0|0} singular)") from None
    out = []
    for g in range(groups):
        cols = slice(g * p, (g + 1) * p)
        Pi = FSF + ERE - YF[cols] - YF[cols].T - Gb[g]
        if A0f is not None:
            Pi -= Y0[cols] @ cho_solve(A0f, Y0[cols].T)
        out.append(0.5 * (Pi + Pi.T))
    Hs = out[kinds.index("exact")] if exact else None
    GN = out[kinds.index("gauss-newton")] if gauss_newton else None
    dx = dw = None
    if tangents:
        X0 = np.zeros((p, n)) if A0f is None else cho_solve(A0f, Y0[:p].T).T
        dx, dw = _forward(gains, Gw, data, chunks, Yf, X0, N, p, n, q)
    return Hs, GN, dx, dw


def _forward(gains, Gw, data, chunks, Yf, Xc, N, p, n, q):
    """∂x̂/∂θ and ∂ŵ/∂θ from the tangent problems' Y (the smoother's forward pass):
    Ω_k = K_w Y_{k+1} − K_B F_k − C⁻¹ℓw_k, δw_k = Ω_k − K_BΦ X_k, X_{k+1} = ΦX_k + Γwδw_k + F_k."""
    dx = np.empty((N, p, n))
    dw = np.empty((max(N - 1, 0), p, q))
    GwT = np.ascontiguousarray(Gw.T)
    T, KBPhit, KBt, Kwt = gains.forward_maps()
    for k0, k1 in chunks:
        c = k1 - k0
        Fr, _, _, Lw = data(k0, k1)
        ct = min(k1, N - 1) - k0               # transitions k0 … k0+ct−1 in this chunk
        ts = gains.tslot[k0:k0 + ct]
        Om = (_rmul(Yf[k0 + 1:k0 + ct + 1], Kwt, ts) - _rmul(Fr[:ct], KBt, ts)
              - _rmul(Lw[:ct], gains.Ci, ts))
        g = (Om.reshape(ct * p, q) @ GwT).reshape(ct, p, n) + Fr[:ct]
        X = np.empty((c + 1, p, n))
        X[0] = Xc
        _chain_forward(T, ts, g, X[:ct + 1])
        Xc = X[c]
        dx[k0:k1] = X[:c]
        dw[k0:k0 + ct] = Om - _rmul(X[:ct], KBPhit, ts)
    return (np.ascontiguousarray(dx.transpose(1, 0, 2)),
            np.ascontiguousarray(dw.transpose(1, 0, 2)))


# -- second derivatives of the model matrices -------------------------------------------

def _eval2(node, values):
    """Value, gradient {a: ∂} and Hessian {(a, b): ∂²} of an expression tree (exact)."""
    kind = node[0]
    if kind == "num":
        return node[1], {}, {}
    if kind == "name":
        return float(values[node[1]]), {node[1]: 1.0}, {}
    if kind == "neg":
        v, g, h = _eval2(node[1], values)
        return -v, {k: -d for k, d in g.items()}, {k: -d for k, d in h.items()}
    a, ga, ha = _eval2(node[1], values)
    b, gb, hb = _eval2(node[2], values)
    if kind in "+-":
        s = 1.0 if kind == "+" else -1.0
        return a + s * b, _lin(ga, 1.0, gb, s), _lin(ha, 1.0, hb, s)
    if kind == "*":
        h = _lin(ha, b, hb, a)
        _outer_add(h, ga, gb, 1.0)
        return a * b, _lin(ga, b, gb, a), h
    if b == 0.0:
        raise ZeroDivisionError("division by zero in a matrix entry")
    g = _lin(ga, 1.0 / b, gb, -a / b ** 2)
    h = _lin(ha, 1.0 / b, hb, -a / b ** 2)
    _outer_add(h, ga, gb, -1.0 / b ** 2)
    _outer_add(h, gb, gb, a / b ** 3)     # 2a/b³ gb gbᵀ, split over the two orders
    return a / b, g, h


def _lin(x, wx, y, wy):
    out = {k: wx * d for k, d in x.items()}
    for k, d in y.items():
        out[k] = out.get(k, 0.0) + wy * d
    return out


def _outer_add(h, g1, g2, w):
    """h += w (g1 g2ᵀ + g2 g1ᵀ)."""
    for a, da in g1.items():
        for b, db in g2.items():
            h[(a, b)] = h.get((a, b), 0.0) + w * da * db
            h[(b, a)] = h.get((b, a), 0.0) + w * da * db


def _expression_second(model, theta, weights):
    """Σ over the non-affine entries of the expression matrices of weight · ∂²X_rc/∂θ∂θ,
    with ``weights`` the gradient of the cost by expression matrix (name → array)."""
    p = model.p
    index = {name: i for i, name in enumerate(model.names)}
    values = dict(zip(model.names, (float(t) for t in theta)))
    out = np.zeros((p, p))
    for key, mat in model.matrices.items():
        Wk = weights.get(key)
        if Wk is None:
            continue
        for r, c, ex in mat.entries:
            if affine_form(ex) is not None or Wk[r, c] == 0.0:
                continue
            _, _, h = _eval2(ex.tree, values)
            for (a, b), d in h.items():
                out[index[a], index[b]] += Wk[r, c] * d
    return out


def second_term(model, theta):
    """The callable G ↦ Σ_X ⟨G_X, ∂²X/∂θ_i∂θ_j⟩ (p × p) for :func:`hessian` at θ, exact.

    Discrete time: the Hessians of the non-affine expression entries. Continuous time,
    E = expm(Mc) (the zero-order hold): ⟨G_E, ∂²E⟩ = ⟨G_E, L²(Mc; ∂_iMc, ∂_jMc)⟩ +
    ⟨L(Mcᵀ, G_E), ∂²Mc⟩, with the first term ⟨∂_j L(Mcᵀ, G_E), ∂_iMc⟩: the derivative of
    the Fréchet adjoint is the upper right block of the Fréchet derivative of expm at
    [[Mcᵀ, G_E], [0, Mcᵀ]] in the direction diag(∂_jMcᵀ, ∂_jMcᵀ), all parameters in one
    :func:`idbench.linalg.expm_frechet_many`.
    """
    theta = np.asarray(theta, dtype=float).copy()

    def term(G):
        if model.time != "continuous":
            return _expression_second(model, theta, G)
        ev = model.evaluate(theta)
        n, nu, p = model.n, len(model.inputs), model.p
        Mc = ev.Mc
        s = Mc.shape[0]
        GE = np.zeros((s, s))
        GE[:n, :n], GE[:n, n:n + nu], GE[:n, n + nu:] = G["Phi"], G["Gamma_u"], G["Gamma_w"]
        # the block wanted is linear in G_E: G_E/c (c a power of two, so exact) keeps the
        # squarings at those of ‖Mc‖ — ‖G_E‖ (4e5 at BO-105's answer) would add 17 and
        # cost 2e-10 relative accuracy and 2.3× the time
        top = float(np.abs(GE).max())
        c = 2.0 ** np.round(np.log2(top)) if top > 0 else 1.0
        Bm = np.zeros((2 * s, 2 * s))
        Bm[:s, :s] = Bm[s:, s:] = Mc.T
        Bm[:s, s:] = GE / c
        dM = model.augmented_derivatives({k: ev.jacobian(k, p) for k in ("A", "B", "B_w")})
        live = np.flatnonzero(np.any(dM.reshape(p, -1), axis=1))
        Db = np.zeros((live.size, 2 * s, 2 * s))
        Db[:, :s, :s] = Db[:, s:, s:] = dM[live].transpose(0, 2, 1)
        Gam = expm_frechet_many(Bm, Db)[:, :s, s:] * c           # (live, s, s)
        out = np.zeros((p, p))
        out[:, live] = dM.reshape(p, s * s) @ Gam.reshape(live.size, s * s).T
        Lc = expm_frechet(Mc.T, GE, compute_expm=False) * model.dt
        weights = {"A": Lc[:n, :n], "B": Lc[:n, n:n + nu], "B_w": Lc[:n, n + nu:],
                   "H": G["H"], "D": G["D"]}
        return out + _expression_second(model, theta, weights)

    return term


# -- several maneuvers ------------------------------------------------------------------

def dataset_hessian(model, theta, dataset, x0bar, P0inv, x0_known=False, steady=False,
                    prior=None, gauss_newton=True, second=True, exact=True):
    """J_T = prior + Σ_j α_j J*_j with its gradient, exact Hessian and Gauss–Newton matrix.

    As :func:`idbench.methods.smoothing_id.cost_and_gradient`: ``prior`` None takes the
    model's prior (½Σ w_i(θ_i − θ̄_i)², weights 1/σ², 0 without one: what
    ``Problem.prior_term`` adds), False leaves it out, a pair (mean, weight) gives it. The
    α-weighted gradient matrices are summed first, so the second-derivative term of the
    model matrices is evaluated once for all maneuvers. ``gauss_newton``, ``exact`` as
    :func:`hessian`. ``second`` False leaves that term out (the Hessian of the tangent
    problems alone; :func:`add_second_term` completes it later from the result's G).
    Returns a :class:`Curvature`.
    """
    theta = np.asarray(theta, dtype=float)
    system, jac = model.system(theta, jacobians=True)
    p = model.p
    J, grad = 0.0, np.zeros(p)
    Hs = np.zeros((p, p)) if exact else None
    GN = np.zeros((p, p)) if gauss_newton else None
    Gtot, x0s = None, []
    for man, alpha in zip(dataset.maneuvers, dataset.weights):
        cv = hessian(system, jac, man, x0bar, P0inv, x0_known=x0_known, steady=steady,
                     gauss_newton=gauss_newton, exact=exact)
        x0s += cv.initial_states
        J += alpha * cv.cost
        grad = grad + alpha * cv.grad
        if exact:
            Hs = Hs + alpha * cv.hessian
        if gauss_newton:
            GN = GN + alpha * cv.gauss_newton
        Gtot = ({k: alpha * v for k, v in cv.G.items()} if Gtot is None else
                {k: Gtot[k] + alpha * v for k, v in cv.G.items()})
    if second and exact:
        Hs = Hs + _symmetric_second(model, theta, Gtot)
    if prior is None:
        prior = model.prior()
    if prior is not False:
        mean, weight = (np.asarray(a, dtype=float) for a in prior)
        d = theta - mean
        J += 0.5 * float(np.sum(weight * d * d))
        grad = grad + weight * d
        if exact:
            Hs = Hs + np.diag(weight)
        if gauss_newton:
            GN = GN + np.diag(weight)
    return Curvature(float(J), grad, Hs, GN, Gtot, initial_states=tuple(x0s))


def _symmetric_second(model, theta, G):
    S2 = second_term(model, theta)(G)
    return 0.5 * (S2 + S2.T)


def add_second_term(model, theta, hessian, G):
    """``hessian`` + Σ_X ⟨G_X, ∂²X/∂θ_i∂θ_j⟩ (symmetrized): the exact Hessian from one
    computed with ``second=False`` and its gradient matrices G, at the same θ."""
    return hessian + _symmetric_second(model, np.asarray(theta, dtype=float), G)


def problem_hessian(problem, theta, steady=False, gauss_newton=True, second=True,
                    exact=True):
    """:func:`dataset_hessian` on an :class:`idbench.problem.Problem` (its x̄_0, P_0⁻¹,
    known x_0 and prior): the curvature of the cost of smoothing identification (``second``,
    ``exact`` as :func:`dataset_hessian`). Counts
    one ``smoother`` and one ``tangent`` pass per maneuver in ``problem.passes``."""
    cv = dataset_hessian(problem.model, theta, problem.dataset, problem.x0bar,
                         problem.P0inv, problem.x0_known, steady,
                         prior=(problem.prior_mean, problem.prior_weight),
                         gauss_newton=gauss_newton, second=second, exact=exact)
    problem.passes["smoother"] += len(problem.dataset.maneuvers)
    problem.passes["tangent"] += len(problem.dataset.maneuvers)
    return cv
