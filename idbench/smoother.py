"""The smoothing engine in Python: patterns, steady state, gradient matrices
(docs/methods.md §2)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from . import kernels
from .kernels import (ChunkMaps, Dynamics, FrozenMaps, Gains, Information, Measurement,
                      Pivots, Record, Rows, Trajectory)
from .linalg import spd_inverse, spd_solve, sym
from .data import measurement_patterns as patterns  # noqa: F401  (re-exported)


@dataclass(frozen=True)
class Smoothed:
    """Smoothed solution of one maneuver at fixed θ (docs/methods.md §2).

    x (N, n) smoothed states; w (N-1, q) smoothed process noise; lam (N, n) multipliers
    λ_k = ∇V_k(x̂_k); r (N, m) weighted residuals R⁻¹ν̂_k (0 where missing); cost J*.
    The time-invariant engine also leaves ``G`` = Σ_k [λ_{k+1}; r_k][x̂_k; u_k; ŵ_k]ᵀ, whose
    blocks are every gradient matrix for the input ``u`` (:func:`gradient_matrices`).
    ``backward``: the :class:`BackwardPass` when its pivots or S_{k|k} were asked for (the
    exact likelihood, idbench.likelihood; the tangent pass, idbench.tangent).
    """
    x: np.ndarray
    w: np.ndarray
    lam: np.ndarray
    r: np.ndarray
    cost: float
    G: np.ndarray | None = field(default=None, repr=False, compare=False)
    u: np.ndarray | None = field(default=None, repr=False, compare=False)
    backward: BackwardPass | None = field(default=None, repr=False, compare=False)


def pattern_matrices(H, R, masks):
    """W_p = H_sᵀR_s⁻¹H_s, L_p = HᵀR̃_p, R̃_p (R_s⁻¹ embedded), for each mask (Cholesky)."""
    Rt = pattern_weights(R.tobytes(), R.shape[0], masks.tobytes(), masks.shape[0])
    if Rt.shape[0] == 1:
        L = (H.T @ Rt[0])[None]
        return L @ H, L, Rt
    L = np.einsum("ji,pjk->pik", H, Rt)
    return np.einsum("pik,kj->pij", L, H), L, Rt


@lru_cache(maxsize=256)
def pattern_weights(R_bytes, m, mask_bytes, P):
    """R̃_p = R_s⁻¹ embedded in m×m for each measurement pattern (θ-independent: cached)."""
    R = np.frombuffer(R_bytes).reshape(m, m)
    masks = np.frombuffer(mask_bytes, dtype=bool).reshape(P, m)
    Rt = np.zeros((P, m, m))
    for p, sel in enumerate(masks):
        idx = np.flatnonzero(sel)
        if idx.size:
            Rt[p][np.ix_(idx, idx)] = spd_inverse(R[np.ix_(idx, idx)])
    Rt.setflags(write=False)
    return Rt


def _spd_inverse(A):
    """A⁻¹ of a symmetric positive definite matrix by Cholesky (cached: Q is θ-independent)."""
    return _spd_inverse_cached(A.tobytes(), A.shape[0])


@lru_cache(maxsize=64)
def _spd_inverse_cached(raw, n):
    out = spd_inverse(np.frombuffer(raw).reshape(n, n))
    out.setflags(write=False)
    return out


def smooth(system, maneuver, x0bar, P0inv, steady=False, x0_known=False, workspace=None,
           pivots=False, store_S=False):
    """Backward information filter + forward smoother of docs/methods.md §2 on one maneuver.

    ``P0inv`` None is a diffuse prior; ``x0_known`` fixes x̂_0 = x̄_0 (P_0 = 0). ``steady``
    freezes the gains where the backward Riccati recursion has converged (see
    :func:`backward_pass`): the same result to ~1e-13, at O(n²) per sample on long records.
    ``workspace``: a :class:`Workspace` whose arrays the result may occupy (see there).
    ``pivots``: also keep what the log-determinant needs (:func:`backward_pass`), in the
    result's ``backward``; ``store_S`` that and S_{k|k} of every exact step (the tangent
    pass's gains).
    """
    pat, masks = maneuver.patterns
    W, L, Rt = pattern_matrices(system.H, system.R, masks)
    full = np.flatnonzero(masks.all(axis=1))
    return smooth_arrays(system.Phi[None], system.Gamma_u, system.Gamma_w, system.H[None],
                         system.D, system.Q, W, L, Rt, pat, maneuver.u, maneuver.z,
                         x0bar, P0inv, steady=steady, x0_known=x0_known,
                         full=int(full[0]) if full.size else -2, workspace=workspace,
                         pivots=pivots, store_S=store_S)


@dataclass(frozen=True)
class BackwardPass:
    """What the backward information filter leaves for the forward pass (docs/methods.md §2):
    S_{0|0}, y_{0|0}, the gains K_B(k) = KB[slot[k]] (KBc where slot[k] = −1), w_B(k).

    Time-varying Φ(k) (the augmented smoother): ``wB`` (N−1, q) holds w_B(k) of every step.
    Time invariant (:func:`kernels.backward_filter`): ``wB`` holds w_B of the exact steps
    only (by slot), ``Y`` (N, n) is y_{k|k}, ``srow``/``Sck`` tell where S_{k|k} is S∞
    (``Sinf``) or stored (anchors of λ), ``Kwc`` is the frozen map K_w = C⁻¹Γwᵀ
    (w_B(k) = K_w y_{k+1|k+1}), ``frozen`` whether any sample froze, ``pivots`` the
    exact steps' M_k, C_k⁻¹, ln|C_k| (:class:`kernels.Pivots`, trimmed to the steps used;
    M None when only ``store_S`` asked for them) and ``Sk`` their S_{k|k} (by slot) when
    asked for.
    """
    S0: np.ndarray
    y0: np.ndarray
    KB: np.ndarray
    slot: np.ndarray
    KBc: np.ndarray
    wB: np.ndarray
    Qinv: np.ndarray
    Y: np.ndarray | None = None
    srow: np.ndarray | None = None
    Sck: np.ndarray | None = None
    Sinf: np.ndarray | None = None
    Kwc: np.ndarray | None = None
    Q: np.ndarray | None = None
    frozen: bool = False
    pivots: Pivots | None = None
    Sk: np.ndarray | None = None

    @property
    def exact_steps(self):
        return int(np.count_nonzero(self.slot >= 0))


class Workspace:
    """Record-length arrays that one caller lends to successive smoothing passes.

    Fresh arrays of a few MB are page-faulted in on first touch, which on long records
    costs as much as the arithmetic (measured on the 12-state BO-105 model, one steady pass
    with all gradients: 28.5 ms with a workspace against 36.2 ms without at N = 10⁵; 215 vs
    235 ms exact). A :class:`Smoothed` computed with a workspace holds views into it and is
    valid until the next pass with the same workspace; without one (``None``) every pass
    allocates its own arrays. One array is kept per role and shape.
    """

    def __init__(self):
        self._held = {}

    def take(self, role, shape, dtype=float):
        key = (role, shape, np.dtype(dtype).str)
        arr = self._held.get(key)
        if arr is None:
            arr = self._held[key] = np.empty(shape, dtype=dtype)
        return arr


def _take(workspace, role, shape, dtype=float):
    return np.empty(shape, dtype=dtype) if workspace is None else workspace.take(role, shape,
                                                                                 dtype)


FREEZE_TOL = 1e-13      # relative change of S_{k|k} below which the gains are frozen
STEADY_ROOM = 4096      # room for exact steps kept by the steady-state smoother at first
ANCHOR_EVERY = 8        # exact rows between stored S_{k|k} (anchors of the λ recursion)
CHUNK = 1024            # samples per BLAS product in the time-invariant kernels (in cache)
SHORT_RECORD = 128      # up to this length the plain loop kernels are faster (no BLAS
                        # set-up per chunk): the paper's 31-sample example lives here


def backward_pass(Phis, Gu, Gw, Q, W, L, pat, full, D, u, z, steady=False, workspace=None,
                  pivots=False, store_S=False):
    """Backward information filter on raw arrays; Φ may be time varying, (N-1, n, n).

    ``steady``: freeze the gains once the backward Riccati recursion has converged (to
    FREEZE_TOL) on fully measured samples — exact to that tolerance, O(n²) per frozen
    sample, O(N(n+q)) memory; otherwise every step is exact and stored, O(N q n).

    Time invariant (Φ one slice) and longer than SHORT_RECORD: :func:`kernels.backward_filter`,
    whose frozen samples cost one n×n product in the loop plus BLAS products over chunks of
    the record; short records and time-varying Φ(k): :func:`kernels.backward_information`.
    ``pivots`` (time-invariant Φ, any length): :func:`kernels.backward_filter` also stores
    M_k, C_k⁻¹ and ln|C_k| of every exact step for the log-determinant (docs/methods.md §7),
    in arrays lent by ``workspace``; ``store_S`` S_{k|k}, C_k⁻¹ and ln|C_k| of every exact
    step (M_k only with ``pivots`` too: the tangent pass never reads it, N n² doubles), so
    that the tangent pass (docs/methods.md §9) takes all its gains from this one Riccati
    recursion.
    """
    N = z.shape[0]
    n, q = Phis.shape[1], Gw.shape[1]
    keep_M = pivots
    pivots = pivots or store_S
    Qinv = _spd_inverse(Q) if q else np.zeros((0, 0))
    steps = max(N - 1, 0)
    slot = np.full(steps, -1, dtype=np.int64)
    KBc, Kwc = np.zeros((q, n)), np.zeros((q, n))
    room = min(steps, STEADY_ROOM) if steady else steps
    dyn, info, rec = Dynamics(Phis, Gu, Gw, Qinv), Information(W, L, D, pat, full), Record(u, z)
    if Phis.shape[0] > 1 or (N <= SHORT_RECORD and not pivots):
        wB = np.zeros((steps, q))
        while True:
            KB = np.zeros((room, q, n))
            S0, y0, used = kernels.backward_information(
                dyn, info, rec, Gains(KB, wB, slot, KBc, Kwc), FREEZE_TOL if steady else 0.0)
            if used >= 0:
                return BackwardPass(S0, y0, KB[:used], slot, KBc, wB, Qinv, Kwc=Kwc)
            room = steps  # slow convergence or many gaps: keep every exact step
    Y = _take(workspace, "y", (N, n))
    srow = np.empty(N, dtype=np.int64)
    S0, Sinf = np.zeros((n, n)), np.zeros((n, n))
    maps = FrozenMaps(Sinf, np.zeros((n, n)), np.zeros((n, Gu.shape[1])))
    dyn = dyn._replace(Phi=Phis[0])
    while True:
        KB = np.empty((room, q, n))
        wB = np.empty((room, q))
        Sck = np.empty(((room + 1) // ANCHOR_EVERY + 2, n, n))
        piv = _pivots(workspace, room if keep_M else 1, room, n, q) if pivots else None
        Sk = _take(workspace, "S_kk", (room, n, n)) if store_S else None
        used, nck, frozen = kernels.backward_filter(
            dyn, info, rec, Gains(KB, wB, slot, KBc, Kwc), Rows(Y, srow, Sck, S0), maps,
            FREEZE_TOL if steady else 0.0, ANCHOR_EVERY, CHUNK, piv, Sk)
        if used == -2:
            raise np.linalg.LinAlgError("Q⁻¹ + ΓwᵀSΓw not positive definite")
        if used >= 0:
            return BackwardPass(S0, Y[0].copy(), KB[:used], slot, KBc, wB[:used], Qinv,
                                Y=Y, srow=srow, Sck=Sck[:nck], Sinf=Sinf, Kwc=Kwc, Q=Q,
                                frozen=bool(frozen),
                                pivots=Pivots(piv.M[:used] if keep_M else None,
                                              piv.Ci[:used], piv.ld[:used],
                                              piv.first) if pivots else None,
                                Sk=Sk[:used] if store_S else None)
        room = steps  # slow convergence or many gaps: keep every exact step


def _pivots(workspace, room_M, room, n, q):
    """:class:`kernels.Pivots` with room for ``room`` exact steps (``room_M`` of M_k: 1 when
    it is not kept, the kernel then overwrites that one slot)."""
    return Pivots(_take(workspace, "pivot_M", (room_M, n, n)),
                  _take(workspace, "pivot_Ci", (room, q, q)), _take(workspace, "pivot_ld", (room,)),
                  np.full(1, -1, dtype=np.int64))


def initial_state(bp, x0bar, P0inv, x0_known=False):
    """x̂_0 = (S_{0|0} + P_0⁻¹)⁻¹ (y_{0|0} + P_0⁻¹ x̄_0) (Cholesky); x̄_0 when known."""
    if x0_known:
        return np.array(x0bar, dtype=float)
    A = bp.S0 + (P0inv if P0inv is not None else 0.0)
    b = bp.y0 + (P0inv @ x0bar if P0inv is not None else 0.0)
    try:
        return spd_solve(sym(A), b)
    except np.linalg.LinAlgError:
        raise np.linalg.LinAlgError("initial state not determined by the data (diffuse "
                                    "prior and S_{0|0} singular)") from None


def forward_pass(bp, Phis, Gu, Gw, Hs, D, Rt, pat, u, z, x0, x0bar=None, P0inv=None,
                 workspace=None):
    """Forward smoother from x̂_0; J* includes ½(x̂_0−x̄_0)ᵀP_0⁻¹(x̂_0−x̄_0) when P0inv given.

    Time invariant (``bp`` from the time-invariant backward pass): the recursion x̂_{k+1} =
    A_s x̂_k + g_k and, per chunk of samples in cache, ν_k, r_k = R̃_pν_k, λ_k = S∞x̂_k −
    y_{k|k} (:func:`kernels.forward_states`); then λ on the exact rows, ŵ_k = −QΓwᵀλ_{k+1}
    and all gradient matrices G (:func:`kernels.multipliers_gradient`), so that

        J* = ½Σ ν_kᵀr_k + ½Σ ŵ_kᵀQ⁻¹ŵ_k,   ½Σ ŵ_kᵀQ⁻¹ŵ_k = −½⟨Γw, G_Γw⟩_F   (docs/methods.md §2).
    """
    if bp.Y is None:
        return _forward_pass_tv(bp, Phis, Gu, Gw, Hs, D, Rt, pat, u, z, x0, x0bar, P0inv)
    if Hs.shape[0] != 1:
        raise ValueError("time-varying H needs a time-varying backward pass (Φ(k))")
    Phi, H = Phis[0], Hs[0]
    N, n, q, m, nu = z.shape[0], Phi.shape[0], Gw.shape[1], z.shape[1], u.shape[1]
    X, LAM, R = (_take(workspace, "x", (N, n)), _take(workspace, "lam", (N, n)),
                 _take(workspace, "r", (N, m)))
    Wh = _take(workspace, "w", (max(N - 1, 0), q))
    UT = np.zeros((nu, n + m))         # u_k [((I − ΓwK_B)Γu)ᵀ | Dᵀ]
    UT[:, n:] = D.T
    XT = np.zeros((n, m + n))          # x̂_k [Hᵀ | S∞]
    XT[:, :m] = H.T
    if bp.frozen:   # A_s = (I − ΓwK_B)Φ;  g_k = (I − ΓwK_B)Γu u_k + Γw K_w y_{k+1|k+1}
        IGK = np.eye(n) - Gw @ bp.KBc
        AsT = np.ascontiguousarray((IGK @ Phi).T)
        UT[:, :n] = (IGK @ Gu).T
        MT = np.ascontiguousarray((Gw @ bp.Kwc).T)
        XT[:, m:] = bp.Sinf
    else:           # every step exact: the chunk product gives Γu u_k
        AsT, MT = np.zeros((n, n)), np.zeros((n, n))
        UT[:, :n] = Gu.T
    single = Rt.shape[0] == 1 and (pat.size == 0 or pat.min() >= 0)
    rdiag = np.diag(Rt[0]).copy()    # writable for every m: one compiled signature
    rmode = (kernels.WEIGHT_PER_PATTERN if not single else kernels.WEIGHT_DIAGONAL
             if not np.any(Rt[0] - np.diag(rdiag)) else kernels.WEIGHT_DENSE)
    dyn, meas, rec = (Dynamics(Phi, Gu, Gw, bp.Qinv), Measurement(H, D, Rt, pat, rdiag, rmode),
                      Record(u, z))
    rows, out = Rows(bp.Y, bp.srow, bp.Sck, bp.S0), Trajectory(X, Wh, LAM, R)
    cost = kernels.forward_states(dyn, meas, rec, _gains(bp), rows,
                                  ChunkMaps(AsT, UT, MT, XT, bp.frozen),
                                  np.asarray(x0, dtype=float), CHUNK, out)
    G = np.empty((n + m, n + nu + q))
    kernels.multipliers_gradient(dyn, meas, rec, rows, np.ascontiguousarray(-(Gw @ bp.Q)),
                                 CHUNK, out, G)
    cost -= 0.5 * float(np.sum(Gw * G[:n, n + nu:]))
    if P0inv is not None:
        d = X[0] - x0bar
        cost += 0.5 * d @ P0inv @ d
    return Smoothed(X, Wh, LAM, R, float(cost), G=G, u=u)


def _gains(bp):
    """The backward pass's gains as the forward kernels take them (:class:`kernels.Gains`)."""
    return Gains(bp.KB, bp.wB, bp.slot, bp.KBc, bp.KBc if bp.Kwc is None else bp.Kwc)


def _forward_pass_tv(bp, Phis, Gu, Gw, Hs, D, Rt, pat, u, z, x0, x0bar=None, P0inv=None):
    """Forward smoother with time-varying Φ(k), H(k) (:func:`kernels.forward_smoother`)."""
    N, n, q, m = z.shape[0], Phis.shape[1], Gw.shape[1], z.shape[1]
    xs = np.empty((N, n))
    ws = np.empty((max(N - 1, 0), q))
    lam = np.empty((N, n))
    r = np.empty((N, m))
    meas = Measurement(Hs, D, Rt, pat, np.zeros(0), kernels.WEIGHT_PER_PATTERN)
    cost = kernels.forward_smoother(Dynamics(Phis, Gu, Gw, bp.Qinv), meas, Record(u, z),
                                    _gains(bp), x0, Trajectory(xs, ws, lam, r))
    if P0inv is not None:
        d = xs[0] - x0bar
        cost += 0.5 * d @ P0inv @ d
    return Smoothed(xs, ws, lam, r, float(cost))


def smooth_arrays(Phis, Gu, Gw, Hs, D, Q, W, L, Rt, pat, u, z, x0bar, P0inv, steady=False,
                  x0_known=False, full=-2, workspace=None, pivots=False, store_S=False):
    """:func:`smooth` on raw arrays; Φ and H may be time varying (the augmented smoother).
    ``full`` is the index of the all-outputs pattern (−2: none; nothing freezes)."""
    bp = backward_pass(Phis, Gu, Gw, Q, W, L, pat, full, D, u, z, steady=steady,
                       workspace=workspace, pivots=pivots, store_S=store_S)
    x0 = initial_state(bp, x0bar, P0inv, x0_known)
    sm = forward_pass(bp, Phis, Gu, Gw, Hs, D, Rt, pat, u, z, x0,
                      x0bar=x0bar, P0inv=None if x0_known else P0inv, workspace=workspace)
    return replace(sm, backward=bp) if pivots or store_S else sm


def gradient_matrices(sm, u):
    """G_Φ = Σλ_{k+1}x̂_kᵀ, G_Γu = Σλ_{k+1}u_kᵀ, G_Γw = Σλ_{k+1}ŵ_kᵀ, G_H = −Σ r_k x̂_kᵀ,
    G_D = −Σ r_k u_kᵀ (docs/methods.md §2, paper eq. 7). The time-invariant engine has them already
    (blocks of ``sm.G``, one product over the record, 2(n+m)(n+nu+q) flops per sample);
    otherwise one matrix product each."""
    if sm.G is not None and sm.u is u:
        n, q = sm.x.shape[1], sm.w.shape[1]
        nu = sm.G.shape[1] - n - q
        G = sm.G
        return {"Phi": G[:n, :n].copy(), "Gamma_u": G[:n, n:n + nu].copy(),
                "Gamma_w": G[:n, n + nu:].copy(), "H": -G[n:, :n], "D": -G[n:, n:n + nu]}
    lam1 = sm.lam[1:]
    return {"Phi": lam1.T @ sm.x[:-1], "Gamma_u": lam1.T @ u[:-1], "Gamma_w": lam1.T @ sm.w,
            "H": -sm.r.T @ sm.x, "D": -sm.r.T @ u}


def kalman(system, maneuver, x0bar, P0):
    """Time-varying Kalman filter (kernels.kalman_filter) from x̄_0, P_0.

    Returns (x̄_k predicted, x̂_k filtered, ½Σeᵀ Σ⁻¹e, Σ ln|Σ_k|, number of scalar measurements).
    """
    N, n = maneuver.N, system.Phi.shape[0]
    xpred, xfilt = np.empty((N, n)), np.empty((N, n))
    quad, logdet, count = kernels.kalman_filter(
        system.Phi, system.Gamma_u, system.Gamma_w, system.H, system.D, system.Q, system.R,
        maneuver.mask, maneuver.u, maneuver.z, np.asarray(x0bar, float),
        np.asarray(P0, float), xpred, xfilt)
    return xpred, xfilt, quad, logdet, count
