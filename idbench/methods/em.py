"""Expectation–maximization (Shumway & Stoffer 1982) with Q and R held fixed.

Model of MATH §1 with the discrete matrices affine in θ,

    [Φ Γu](θ) = F_0 + Σ_i θ_i F_i ,   [H D](θ) = G_0 + Σ_i θ_i G_i ,   Γw, Q, R fixed,

and ξ_k = [x_k; u_k]. The objective is the exact negative log-likelihood (the α-weighted
sum over maneuvers plus the θ prior), evaluated by the shared time-varying Kalman filter
idbench.smoother.kalman: −log L_j = ½Σ eᵀΣ⁻¹e + ½Σ ln|Σ_k| (its ``quad`` + ½``logdet``),
up to the constant ½(number of scalar measurements)·ln 2π.

E-step at θ' (Shumway & Stoffer, *Time Series Analysis and Its Applications*, 4th ed.,
2017, §6.3): the smoothed means x̂_k = E[x_k | Z] come from the shared smoother
(idbench.smoother.smooth — the MAP of MATH §2 is the conditional mean of this Gaussian
model); the covariances P_k = Cov(x_k | Z) and P_{k+1,k} = Cov(x_{k+1}, x_k | Z) from an
RTS pass in this module (:func:`covariance_kernel`):

    forward  P_{k|k−1}, P_{k|k} (time-varying Riccati, per-channel masks, Joseph form)
    J_k       = P_{k|k} Φᵀ P_{k+1|k}⁻¹                           (Rauch, Tung & Striebel 1965)
    P_k       = P_{k|k} + J_k (P_{k+1} − P_{k+1|k}) J_kᵀ
    P_{k+1,k} = P_{k+1} J_kᵀ                                       (de Jong & MacKinnon 1988)

P_{k+1|k} is factored by Cholesky; where it is singular (x_0 known and Γw Q Γwᵀ of low
rank) a jitter of 1e-12·tr/n is added — J_k then tends to the pseudo-inverse solution.
Second moments: E[ξ_kξ_kᵀ] = ξ̂_kξ̂_kᵀ + blockdiag(P_k, 0), E[x_{k+1}ξ_kᵀ] =
x̂_{k+1}ξ̂_kᵀ + [P_{k+1,k}, 0].

M-step (exact, a linear least squares in θ): the expected complete-data negative
log-likelihood is ½θᵀMθ − bᵀθ + const with W = (Γw Q Γwᵀ)⁺ and R̃_p = R_s⁻¹ embedded,

    M_ij = Σ_j α_j [Σ_{k<N−1} tr(F_iᵀ W F_j E[ξ_kξ_kᵀ]) + Σ_{k∈M} tr(G_iᵀ R̃_p G_j E[ξ_kξ_kᵀ])] + Θ⁻¹
    b_i  = Σ_j α_j [Σ_{k<N−1} tr(F_iᵀ W (E[x_{k+1}ξ_kᵀ] − F_0 E[ξ_kξ_kᵀ]))
                    + Σ_{k∈M} tr(G_iᵀ R̃_p (z_k ξ̂_kᵀ − G_0 E[ξ_kξ_kᵀ]))] + Θ⁻¹θ_0

so θ_new = M⁻¹b (Cholesky; a parameter on a bound that the solution would cross is held
and the step towards θ_new is cut at the first bound: a generalized-EM step, J still falls).
Fisher's identity (Louis 1982; Cappé, Moulines & Rydén 2005, ch. 10) gives the exact
gradient of −log L at θ' from the same E-step: ∇J(θ') = Mθ' − b. ``evaluate`` returns it.

Stop by idbench.optimize.converged_by on J (the paper's four digits when ``tol`` is None).
EM converges linearly, J_k − J* ≈ ρ(J_{k−1} − J*), so a small change of J does not mean
a small distance to the optimum; the rule's guard ``predicted`` is therefore the decrease
still expected from the observed rate, ΔJ_k·ρ/(1−ρ) with ρ = ΔJ_k/ΔJ_{k−1} (Aitken's
estimate; ∞ while ρ ≥ 1 or undefined, i.e. after the first iteration the rule can stop
only once the rate is measured).

CRB: sqrt(diag(I_obs⁻¹)), the observed information I_obs = ∇²J(θ̂) by central differences
of the exact gradient (Fisher's identity), idbench.optimize.hessian_by_differences (2p
E-steps).

What EM here cannot handle, as InputError naming the field: a continuous-time model
(Φ = expm(A·dt) is not affine in θ), a parameter in Γw or entering a matrix non-affinely,
a parameter of [Φ Γu] that moves a state equation without process noise (outside the range
of Γw Q Γwᵀ: the complete-data likelihood is degenerate there and EM cannot move it), and
a diffuse P_0 (the exact likelihood needs a proper P_0 or a known x_0).

Pass counting: ``filter`` (likelihood), ``smoother`` (means) and ``covariance`` (RTS
covariances) += 1 each per maneuver per E-step; one gradient costs 3 passes per maneuver.
The 2p E-steps of the CRB count as ``smoother_hessian`` and ``covariance_hessian`` (as
smoothing-id counts its finite-difference Hessian), the final x̂_0 as ``smoother``.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve

from idbench.errors import InputError
from idbench.expr import affine_form
from idbench.method import Method
from idbench.optimize import converged_by, crb_from_information, hessian_by_differences
from idbench.result import FitResult, Iteration
from idbench.kernels import cholesky_inplace as _chol
from idbench.kernels import cholesky_solve_inplace as _chol_solve
from idbench.kernels import covariance_predict, joseph_update
from idbench.smoother import kalman, pattern_matrices, smooth

FAILURES = (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError)


# -- RTS covariance pass (explicit loops) ------------------------------------------------

@njit(cache=True)
def covariance_kernel(Phi, Gw, H, Q, R, mask, P0, Pp, Pf, Ps, Plag):
    """Forward Riccati (Joseph form) and the RTS covariance recursion (module docstring).

    Fills Pp[k] = P_{k|k−1}, Pf[k] = P_{k|k}, Ps[k] = Cov(x_k|Z) (N, n, n) and
    Plag[k] = Cov(x_{k+1}, x_k|Z) (N−1, n, n). Returns False if an innovation covariance
    is not positive definite.
    """
    N, m = mask.shape
    n, q = Phi.shape[0], Gw.shape[1]
    GQG = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for a in range(q):
                for b in range(q):
                    s += Gw[i, a] * Q[a, b] * Gw[j, b]
            GQG[i, j] = s
    P = P0.copy()
    idx = np.zeros(m, dtype=np.int64)
    S = np.zeros((m, m))
    Kt = np.zeros((m, n))
    IKH = np.zeros((n, n))
    T = np.zeros((n, n))
    KR = np.zeros((n, m))
    for k in range(N):
        for i in range(n):
            for j in range(n):
                Pp[k, i, j] = P[i, j]
        ms = 0
        for i in range(m):
            if mask[k, i]:
                idx[ms] = i
                ms += 1
        if ms > 0:
            for a in range(ms):       # Kᵀ ← H_s P, S = H_s P H_sᵀ + R_ss
                for j in range(n):
                    t = 0.0
                    for l in range(n):
                        t += H[idx[a], l] * P[l, j]
                    Kt[a, j] = t
            for a in range(ms):
                for b in range(ms):
                    s = R[idx[a], idx[b]]
                    for j in range(n):
                        s += Kt[a, j] * H[idx[b], j]
                    S[a, b] = s
            if not _chol(S, ms):
                return False
            Ktv = Kt[:ms]
            _chol_solve(S, ms, Ktv)    # Kᵀ = S⁻¹ H_s P
            joseph_update(P, Kt, H, R, idx, ms, IKH, T, KR, P)
        for i in range(n):
            for j in range(n):
                Pf[k, i, j] = P[i, j]
        if k == N - 1:
            break
        covariance_predict(Phi, P, GQG, T, P)
    # backward RTS pass
    L = np.zeros((n, n))
    Jt = np.zeros((n, n))     # J_kᵀ = P_{k+1|k}⁻¹ Φ P_{k|k}
    D = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            Ps[N - 1, i, j] = Pf[N - 1, i, j]
    for k in range(N - 2, -1, -1):
        tr = 0.0
        for i in range(n):
            tr += Pp[k + 1, i, i]
        jitter = 0.0
        while True:
            for i in range(n):
                for j in range(n):
                    L[i, j] = Pp[k + 1, i, j]
                L[i, i] += jitter
            if _chol(L, n):
                break
            jitter = 1e-12 * max(tr / n, 1e-300) if jitter == 0.0 else 10.0 * jitter
            if jitter > 1e6 * max(tr / n, 1e-300):
                return False
        for i in range(n):
            for j in range(n):
                s = 0.0
                for l in range(n):
                    s += Phi[i, l] * Pf[k, l, j]
                Jt[i, j] = s
        _chol_solve(L, n, Jt)
        for i in range(n):
            for j in range(n):
                D[i, j] = Ps[k + 1, i, j] - Pp[k + 1, i, j]
        for i in range(n):        # T = J D
            for j in range(n):
                s = 0.0
                for l in range(n):
                    s += Jt[l, i] * D[l, j]
                T[i, j] = s
        for i in range(n):
            for j in range(i, n):
                s = Pf[k, i, j]
                for l in range(n):
                    s += T[i, l] * Jt[l, j]
                Ps[k, i, j] = s
                Ps[k, j, i] = s
        for i in range(n):        # P_{k+1,k} = P_{k+1} J_kᵀ
            for j in range(n):
                s = 0.0
                for l in range(n):
                    s += Ps[k + 1, i, l] * Jt[l, j]
                Plag[k, i, j] = s
    return True


def smoothed_covariances(system, maneuver, P0):
    """(Cov(x_k|Z) (N, n, n), Cov(x_{k+1}, x_k|Z) (N−1, n, n)) by :func:`covariance_kernel`."""
    N, n = maneuver.N, system.Phi.shape[0]
    Pp, Pf, Ps = np.empty((N, n, n)), np.empty((N, n, n)), np.empty((N, n, n))
    Plag = np.empty((max(N - 1, 0), n, n))
    ok = covariance_kernel(system.Phi, system.Gamma_w, system.H, system.Q, system.R,
                           maneuver.mask, np.asarray(P0, float), Pp, Pf, Ps, Plag)
    if not ok:
        raise np.linalg.LinAlgError("covariance not positive definite in the RTS pass")
    return Ps, Plag


# -- the model as EM sees it -------------------------------------------------------------

class _Setup:
    """Checks the assumptions (module docstring) and keeps the affine structure:
    F_i = ∂[Φ Γu]/∂θ_i, G_i = ∂[H D]/∂θ_i (constant), W = (ΓwQΓwᵀ)⁺, R̃_p per maneuver."""

    def __init__(self, problem):
        model = problem.model
        src = model.source
        self.problem, self.model = problem, model
        if model.time != "discrete":
            name = next((n for n in model.names), "")
            raise InputError(src, "time", "EM needs a discrete-time model: with a "
                             "continuous one Φ = expm(A·dt) is not affine in θ"
                             + (f" (e.g. parameter {name!r})" if name else ""))
        if model.P0 is None:
            raise InputError(src, "initial_state.covariance", "EM needs a proper P0 or a "
                             "known initial state (the exact likelihood of the Kalman filter "
                             "starts from it); 'diffuse' is not supported")
        for key in ("Phi", "Gamma_u", "Gamma_w", "H", "D"):
            for r, c, ex in model.matrices[key].entries:
                if key == "Gamma_w":
                    name = sorted(ex.names)[0]
                    raise InputError(src, f"parameters.{name}", "enters Gamma_w: EM (Q and R "
                                     "fixed) updates parameters of Phi, Gamma_u, H, D only")
                if affine_form(ex) is None:
                    name = sorted(ex.names)[0]
                    raise InputError(src, f"matrices.{key}[{r}][{c}]",
                                     f"parameter {name!r} enters non-affinely: EM's exact "
                                     "M-step needs Phi, Gamma_u, H, D affine in θ")
        theta0 = model.theta0
        s, jac = model.system(theta0, jacobians=True)
        p = model.p
        self.F = np.concatenate([jac["Phi"], jac["Gamma_u"]], axis=2)      # (p, n, n+nu)
        self.G = np.concatenate([jac["H"], jac["D"]], axis=2)              # (p, m, n+nu)
        self.F0 = np.hstack([s.Phi, s.Gamma_u]) - np.tensordot(theta0, self.F, 1)
        self.G0 = np.hstack([s.H, s.D]) - np.tensordot(theta0, self.G, 1)
        Sw = s.Gamma_w @ s.Q @ s.Gamma_w.T
        vals, vecs = np.linalg.eigh(0.5 * (Sw + Sw.T))
        keep = vals > 1e-12 * max(float(np.max(vals, initial=0.0)), 1e-300)
        Vk = vecs[:, keep]
        self.W = (Vk / vals[keep]) @ Vk.T
        outside = np.eye(model.n) - Vk @ Vk.T
        for i, name in enumerate(model.names):
            Fi = self.F[i]
            if np.any(Fi) and np.linalg.norm(outside @ Fi) > 1e-10 * np.linalg.norm(Fi):
                raise InputError(src, f"parameters.{name}", "moves a state equation without "
                                 "process noise (outside the range of Gamma_w Q Gamma_wᵀ): "
                                 "the EM complete-data likelihood is degenerate in it")
            if not (np.any(Fi) or np.any(self.G[i])):
                raise InputError(src, f"parameters.{name}", "enters no matrix EM updates")
        self.P0 = (np.zeros((model.n, model.n)) if problem.x0_known
                   else np.array(model.P0, dtype=float))
        self.Rts = []
        for man in problem.dataset.maneuvers:
            pat, masks = man.patterns
            self.Rts.append(pattern_matrices(np.zeros((man.z.shape[1], model.n)), model.R,
                                             masks)[2])
        self.p = p


def negative_log_likelihood(setup, theta):
    """J(θ) = prior + Σ_j α_j (quad_j + ½ logdet_j) by the shared Kalman filter."""
    pr = setup.problem
    s = setup.model.system(theta)
    J = pr.prior_term(theta)[0]
    for man, a in zip(pr.dataset.maneuvers, pr.dataset.weights):
        _, _, quad, logdet, _ = kalman(s, man, pr.x0bar, setup.P0)
        pr.passes["filter"] += 1
        J += a * (quad + 0.5 * logdet)
    if not math.isfinite(J):
        raise FloatingPointError("likelihood not finite")
    return float(J)


def e_step(setup, theta, kind=""):
    """(M, b) of the expected complete-data negative log-likelihood at θ (module doc);
    passes counted as ``smoother``/``covariance`` + ``kind``."""
    pr, model = setup.problem, setup.model
    n = model.n
    s = model.system(theta)
    p = setup.p
    M = np.diag(pr.prior_weight).astype(float)
    b = pr.prior_weight * pr.prior_mean
    for j, (man, a) in enumerate(zip(pr.dataset.maneuvers, pr.dataset.weights)):
        sm = smooth(s, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known)
        pr.passes["smoother" + kind] += 1
        Ps, Plag = smoothed_covariances(s, man, setup.P0)
        pr.passes["covariance" + kind] += 1
        xi = np.hstack([sm.x, man.u])                           # ξ̂_k
        # dynamics, k = 0..N-2
        Sd = xi[:-1].T @ xi[:-1]
        Sd[:n, :n] += Ps[:-1].sum(axis=0)
        Sx = sm.x[1:].T @ xi[:-1]
        Sx[:, :n] += Plag.sum(axis=0)
        Sd = 0.5 * (Sd + Sd.T)
        WF = np.einsum("ac,jcd->jad", setup.W, setup.F)         # W F_j
        M += a * np.einsum("iab,jad,db->ij", setup.F, WF, Sd)
        b += a * np.einsum("iab,ab->i", setup.F, setup.W @ (Sx - setup.F0 @ Sd))
        # measurements, per pattern
        pat, _ = man.patterns
        for q_, Rt in enumerate(setup.Rts[j]):
            sel = pat == q_
            if not sel.any():
                continue
            X = xi[sel]
            Sm = X.T @ X
            Sm[:n, :n] += Ps[sel].sum(axis=0)
            Sm = 0.5 * (Sm + Sm.T)
            Sz = man.z[sel].T @ X
            RG = np.einsum("ac,jcd->jad", Rt, setup.G)
            M += a * np.einsum("iab,jad,db->ij", setup.G, RG, Sm)
            b += a * np.einsum("iab,ab->i", setup.G, Rt @ (Sz - setup.G0 @ Sm))
    M = 0.5 * (M + M.T)
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(b))):
        raise FloatingPointError("E-step not finite")
    return M, b, p


def m_step(M, b, theta, lo, hi):
    """θ_new = M⁻¹b (Cholesky); active bounds held, the step cut at the first bound."""
    fixed = np.zeros(theta.size, dtype=bool)
    target = theta.copy()
    for _ in range(theta.size + 1):
        free = ~fixed
        target = theta.copy()
        if free.any():
            rhs = b[free] - M[np.ix_(free, fixed)] @ theta[fixed]
            target[free] = cho_solve(cho_factor(M[np.ix_(free, free)]), rhs)
        out = free & (((theta <= lo) & (target < theta)) | ((theta >= hi) & (target > theta)))
        if not out.any():
            break
        fixed |= out
    d = target - theta
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(d > 0, (hi - theta) / d, np.inf)
        dn = np.where(d < 0, (lo - theta) / d, np.inf)
    alpha = min(1.0, float(np.min(up, initial=np.inf)), float(np.min(dn, initial=np.inf)))
    return np.clip(theta + alpha * d, lo, hi)


def remaining_decrease(previous, last):
    """Aitken's estimate of the decrease still to come at a linear rate ρ = last/previous:
    last·ρ/(1−ρ); ∞ when the rate is not (yet) below 1, 0 when J no longer changes."""
    if last <= 0.0:
        return 0.0
    if not (math.isfinite(previous) and previous > 0.0):
        return math.inf
    rho = last / previous
    return last * rho / (1.0 - rho) if rho < 1.0 else math.inf


class ExpectationMaximization(Method):
    name = "em"
    summary = ("EM (Shumway–Stoffer): smoothed moments, exact M-step for parameters affine "
               "in Phi, Gamma_u, H, D; Q, R fixed; exact likelihood")
    options = {}

    def evaluate(self, problem, theta, options):
        setup = _Setup(problem)
        theta = np.asarray(theta, dtype=float)
        try:
            J = negative_log_likelihood(setup, theta)
            M, b, _ = e_step(setup, theta)
        except FAILURES:
            return math.inf, None
        return J, M @ theta - b

    def fit(self, problem, options):
        setup = _Setup(problem)
        model = problem.model
        p, nman = model.p, len(problem.dataset.maneuvers)
        tol, max_iter = options["tol"], options["max_iter"]
        lo, hi = problem.bounds()
        theta = model.theta0.copy()

        def result(theta, J, converged, it, trace, message, crb=None, x0s=()):
            if crb is None:
                crb = np.full(p, math.inf)
            return FitResult(method=self.name, names=model.names, estimates=theta, crb=crb,
                             cost=J, converged=converged, iterations=it, trace=tuple(trace),
                             passes=dict(problem.passes), gradient_passes=3 * nman,
                             initial_states=tuple(x0s), message=message,
                             options=dict(options))

        try:
            J = negative_log_likelihood(setup, theta)
            M, b, _ = e_step(setup, theta)
        except FAILURES as exc:
            return result(theta, math.inf, False, 0,
                          [Iteration(0, math.inf, theta.copy(), np.full(p, np.nan))],
                          f"cannot evaluate at the start values: {exc}")
        trace = [Iteration(0, J, theta.copy(), M @ theta - b)]
        converged, message, it = False, f"reached max_iter = {max_iter}", 0
        last_drop = math.nan
        while it < max_iter:
            try:
                new = m_step(M, b, theta, lo, hi)
                J_new = negative_log_likelihood(setup, new)
                M_new, b_new, _ = e_step(setup, new)
            except FAILURES as exc:
                message = f"EM step failed at iteration {it + 1}: {exc}"
                break
            it += 1
            rise = J_new > J + 1e-10 * max(abs(J), 1.0)
            drop = J - J_new
            done = converged_by(J, J_new, tol, predicted=remaining_decrease(last_drop, drop))
            last_drop = drop
            theta, J, M, b = new, J_new, M_new, b_new
            trace.append(Iteration(it, J, theta.copy(), M @ theta - b))
            if rise:
                message = "the likelihood fell in an EM step (numerical trouble)"
                break
            if done:
                converged = True
                message = ("J unchanged in four significant digits" if tol is None
                           else f"relative change of J below tol = {tol:g}")
                break

        def gradient(th):
            try:
                Mh, bh, _ = e_step(setup, th, kind="_hessian")
            except FAILURES:
                return np.full(p, np.nan)
            return Mh @ th - bh

        hess = hessian_by_differences(gradient, theta)
        crb, ok = (crb_from_information(hess) if np.all(np.isfinite(hess))
                   else (np.full(p, math.inf), False))
        if not ok:
            message += "; observed information not positive definite: CRB infinite"
        s = model.system(theta)
        x0s = tuple(smooth(s, man, problem.x0bar, problem.P0inv,
                           x0_known=problem.x0_known).x[0]
                    for man in problem.dataset.maneuvers)
        problem.passes["smoother"] += nman
        return result(theta, J, converged, it, trace, message, crb, x0s)
