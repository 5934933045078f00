"""Expectation–maximization (Shumway & Stoffer 1982) with Q and R fixed: docs/methods.md §12.

Discrete time, [Φ Γu](θ) = F_0 + Σθ_iF_i, [H D](θ) = G_0 + Σθ_iG_i, ξ_k = [x_k; u_k]. The cost
(:class:`EMObjective`, so ``evaluate`` is the generic one) is the exact NLL of the shared
Kalman filter (idbench.smoother.kalman), up to ½M ln 2π; its gradient comes from the E-step
by Fisher's identity (Louis 1982), ∇J(θ') = Mθ' − b, with (M, b) the quadratic form of the
expected complete-data NLL (:meth:`EMObjective.e_step`: smoothed means from
idbench.smoother.smooth, covariances from the RTS pass idbench.kernels.rts_covariances). EM
keeps its own loop: M-step θ_new = M⁻¹b (:func:`m_step`), stop by the rule of
docs/methods.md §2 guarded by :func:`remaining_decrease` (EM converges linearly); CRB from
the observed information, central differences of that gradient (2p E-steps); the result
by idbench.driver.build_result.

Passes (measured): ``filter``, ``smoother``, ``covariance`` += 1 per maneuver per evaluation
(3 per maneuver per gradient); the CRB's E-steps count as ``smoother_hessian`` and
``covariance_hessian``, the final x̂_0 as ``smoother``.
"""
from __future__ import annotations

import math

import numpy as np

from idbench.driver import (NUMERICAL_FAILURES, Objective, ObjectiveError, Point, Run,
                            build_result, judge, refuse_noise_parameters, stop_message)
from idbench.errors import InputError
from idbench.expr import affine_form
from idbench.kernels import rts_covariances
from idbench.linalg import spd_solve
from idbench.method import Method
from idbench.optimize import converged_by, hessian_by_differences, max_step
from idbench.result import Iteration
from idbench.smoother import kalman, pattern_matrices, smooth

FAILURES = (ObjectiveError,) + NUMERICAL_FAILURES
CRB_METHOD = "observed information: Hessian by central differences of the exact gradient"


def smoothed_covariances(system, maneuver, P0):
    """(Cov(x_k|Z) (N, n, n), Cov(x_{k+1}, x_k|Z) (N−1, n, n)) by the RTS pass
    idbench.kernels.rts_covariances."""
    ok, Ps, Plag = rts_covariances(system.Phi, system.Gamma_w, system.H, system.Q, system.R,
                                   maneuver.mask, np.asarray(P0, float))
    if not ok:
        raise np.linalg.LinAlgError("covariance not positive definite in the RTS pass")
    return Ps, Plag


def _add_block(M, b, a, F, W, X, P, C, F0):
    """M, b += α × one block of the expected complete-data NLL (:meth:`EMObjective.e_step`):
    S = XᵀX + blockdiag(ΣP, 0) (rows of X: ξ̂_k), C = Σ E[target_k ξ_kᵀ]."""
    n = P.shape[1]
    S = X.T @ X
    S[:n, :n] += P.sum(axis=0)
    S = 0.5 * (S + S.T)
    M += a * np.einsum("iab,jad,db->ij", F, np.einsum("ac,jcd->jad", W, F), S)
    b += a * np.einsum("iab,ab->i", F, W @ (C - F0 @ S))


class EMObjective(Objective):
    """J = −ln L (trial: one filter pass per maneuver); evaluate adds the E-step, whose (M, b)
    give ∇J = Mθ − b and the M-step. The constructor refuses, naming the field, the models
    docs/methods.md §12 lists (its complete-data likelihood needs them)."""

    def __init__(self, problem, options):
        super().__init__(problem, options)
        model = self.model = problem.model
        src = model.source
        if model.time != "discrete":
            raise InputError(src, "time", "EM needs a discrete-time model: with a continuous "
                             "one Φ = expm(A·dt) is not affine in θ"
                             + (f" (e.g. parameter {model.names[0]!r})" if model.names else ""))
        if model.P0 is None:
            raise InputError(src, "initial_state.covariance", "EM needs a proper P0 or a known "
                             "initial state (the exact likelihood of the Kalman filter starts "
                             "from it); 'diffuse' is not supported")
        refuse_noise_parameters(problem, "em", "EM holds Q and R fixed")
        for key in ("Phi", "Gamma_u", "Gamma_w", "H", "D"):
            for r, c, ex in model.matrices[key].entries:
                if key == "Gamma_w" and ex.names:
                    raise InputError(src, f"parameters.{min(ex.names)}", "enters Gamma_w: EM (Q "
                                     "and R fixed) updates parameters of Phi, Gamma_u, H, D only")
                if affine_form(ex) is None:
                    raise InputError(src, f"matrices.{key}[{r}][{c}]",
                                     f"parameter {min(ex.names)!r} enters non-affinely: EM's "
                                     "exact M-step needs Phi, Gamma_u, H, D affine in θ")
        th0 = model.theta0
        s, jac = model.system(th0, jacobians=True)
        self.F = np.concatenate([jac["Phi"], jac["Gamma_u"]], axis=2)      # (p, n, n+nu)
        self.G = np.concatenate([jac["H"], jac["D"]], axis=2)              # (p, m, n+nu)
        self.F0 = np.hstack([s.Phi, s.Gamma_u]) - np.tensordot(th0, self.F, 1)
        self.G0 = np.hstack([s.H, s.D]) - np.tensordot(th0, self.G, 1)
        Sw = s.Gamma_w @ s.Q @ s.Gamma_w.T
        vals, vecs = np.linalg.eigh(0.5 * (Sw + Sw.T))
        keep = vals > 1e-12 * max(float(np.max(vals, initial=0.0)), 1e-300)
        Vk = vecs[:, keep]
        self.W = (Vk / vals[keep]) @ Vk.T
        outside = np.eye(model.n) - Vk @ Vk.T
        for Fi, Gi, name in zip(self.F, self.G, model.names):
            if np.any(Fi) and np.linalg.norm(outside @ Fi) > 1e-10 * np.linalg.norm(Fi):
                raise InputError(src, f"parameters.{name}", "moves a state equation without "
                                 "process noise (outside the range of Gamma_w Q Gamma_wᵀ): "
                                 "the EM complete-data likelihood is degenerate in it")
            if not (np.any(Fi) or np.any(Gi)):
                raise InputError(src, f"parameters.{name}", "enters no matrix EM updates")
        self.P0 = np.zeros((model.n,) * 2) if problem.x0_known else np.array(model.P0, float)
        self.Rts = [pattern_matrices(np.zeros((man.z.shape[1], model.n)), model.R,
                                     man.patterns[1])[2] for man in problem.dataset.maneuvers]

    def trial(self, x):
        pr, theta = self.problem, np.asarray(x, dtype=float)
        s, J = self.model.system(theta), pr.prior_term(theta)[0]
        for man, a in zip(pr.dataset.maneuvers, pr.dataset.weights):
            _, _, quad, logdet, _ = kalman(s, man, pr.x0bar, self.P0)
            pr.passes["filter"] += 1
            J += a * (quad + 0.5 * logdet)
        if not math.isfinite(J):
            raise ObjectiveError("likelihood not finite")
        return Point(theta, float(J))

    def evaluate(self, x, curvature=True):
        point = x if isinstance(x, Point) else self.trial(x)
        M, b = self.e_step(point.x)
        return Point(point.x, point.cost, M @ point.x - b, data={"M": M, "b": b})

    def e_step(self, theta, kind=""):
        """(M, b) of the expected complete-data NLL ½θᵀMθ − bᵀθ at θ' (Shumway & Stoffer,
        *Time Series Analysis*, 4th ed., §6.3), W = (ΓwQΓwᵀ)⁺, R̃_p = R_s⁻¹ embedded,
        S_k = E[ξ_kξ_kᵀ] = ξ̂_kξ̂_kᵀ + blockdiag(P_k, 0), C_k = E[x_{k+1}ξ_kᵀ] = x̂_{k+1}ξ̂_kᵀ +
        [P_{k+1,k} 0]:

            M_ij = Σ_j α_j [Σ_k tr(F_iᵀWF_jS_k) + Σ_{k∈M} tr(G_iᵀR̃_pG_jS_k)] + Θ⁻¹
            b_i  = Σ_j α_j [Σ_k tr(F_iᵀW(C_k − F_0S_k)) + Σ_{k∈M} tr(G_iᵀR̃_p(z_kξ̂_kᵀ − G_0S_k))]
                   + Θ⁻¹θ_0

        Passes counted as ``smoother`` and ``covariance`` + ``kind``."""
        pr, n = self.problem, self.model.n
        s = self.model.system(theta)
        M, b = np.diag(pr.prior_weight).astype(float), pr.prior_weight * pr.prior_mean
        for man, a, Rts in zip(pr.dataset.maneuvers, pr.dataset.weights, self.Rts):
            sm = smooth(s, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known)
            pr.passes["smoother" + kind] += 1
            Ps, Plag = smoothed_covariances(s, man, self.P0)
            pr.passes["covariance" + kind] += 1
            xi = np.hstack([sm.x, man.u])                           # ξ̂_k
            C = sm.x[1:].T @ xi[:-1]                                # dynamics, k < N − 1
            C[:, :n] += Plag.sum(axis=0)
            _add_block(M, b, a, self.F, self.W, xi[:-1], Ps[:-1], C, self.F0)
            pat = man.patterns[0]
            for q_, Rt in enumerate(Rts):                           # measurements, per pattern
                sel = pat == q_
                if sel.any():
                    _add_block(M, b, a, self.G, Rt, xi[sel], Ps[sel], man.z[sel].T @ xi[sel],
                               self.G0)
        M = 0.5 * (M + M.T)
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(b))):
            raise ObjectiveError("E-step not finite")
        return M, b

    def observed_information(self, theta):
        """I_obs by central differences of the gradient Mθ − b (2p E-steps)."""
        def gradient(th):
            try:
                M, b = self.e_step(th, kind="_hessian")
            except FAILURES:
                return np.full(self.p, np.nan)
            return M @ th - b
        return hessian_by_differences(gradient, theta)

    def initial_states(self, point):
        """x̂_0 of every maneuver, kept with the answer by :meth:`ExpectationMaximization.fit`."""
        return point.data.get("x0", ())


def m_step(M, b, theta, lo, hi):
    """θ_new = M⁻¹b (Cholesky); active bounds held, the step cut at the first bound."""
    fixed = np.zeros(theta.size, dtype=bool)
    for _ in range(theta.size + 1):
        free, target = ~fixed, theta.copy()
        if free.any():
            target[free] = spd_solve(M[np.ix_(free, free)],
                                     b[free] - M[np.ix_(free, fixed)] @ theta[fixed])
        out = free & (((theta <= lo) & (target < theta)) | ((theta >= hi) & (target > theta)))
        if not out.any():
            break
        fixed |= out
    d = target - theta
    return np.clip(theta + min(1.0, max_step(theta, d, lo, hi)) * d, lo, hi)


def remaining_decrease(previous, last):
    """Aitken: last·ρ/(1−ρ) at the rate ρ = last/previous; ∞ unless ρ < 1, 0 once J is flat."""
    if last <= 0.0:
        return 0.0
    rho = last / previous if math.isfinite(previous) and previous > 0.0 else math.inf
    return last * rho / (1.0 - rho) if rho < 1.0 else math.inf


class ExpectationMaximization(Method):
    name = "em"
    summary = ("EM (Shumway–Stoffer): smoothed moments, exact M-step for parameters affine "
               "in Phi, Gamma_u, H, D; Q, R fixed; exact likelihood")
    options = {}

    def objective(self, problem, options):
        return EMObjective(problem, options)

    def fit(self, problem, options):
        """EM's own loop on the objective (module docstring); the result by build_result."""
        obj, passes, tol = self.objective(problem, options), problem.passes, options["tol"]
        (lo, hi), max_iter = problem.bounds(), options["max_iter"]
        x, before = obj.start(), sum(passes.values())
        try:
            point = obj.evaluate(x)
        except FAILURES as exc:
            trace = [Iteration(0, math.inf, x.copy(), np.full(obj.p, np.nan))]
            message = f"cannot evaluate at the start values: {exc}"
            return build_result(self, obj, Run(None, x, False, 0, trace, message,
                                               sum(passes.values()) - before))
        gradient_passes = sum(passes.values()) - before
        trace = [Iteration(0, point.cost, point.x.copy(), point.gradient)]
        converged, message, it, last = False, f"reached max_iter = {max_iter}", 0, math.nan
        while it < max_iter:
            try:
                new = obj.evaluate(m_step(point.data["M"], point.data["b"], point.x, lo, hi))
            except FAILURES as exc:
                message = f"EM step failed at iteration {it + 1}: {exc}"
                break
            it, drop = it + 1, point.cost - new.cost
            rise = new.cost > point.cost + 1e-10 * max(abs(point.cost), 1.0)
            done = converged_by(point.cost, new.cost, tol, remaining_decrease(last, drop))
            last, point = drop, new
            trace.append(Iteration(it, point.cost, point.x.copy(), point.gradient))
            if rise or done:
                converged = not rise
                message = ("the likelihood fell in an EM step (numerical trouble)" if rise
                           else stop_message(tol))
                break
        converged, message, crb, opt = judge(converged, message,
                                             obj.observed_information(point.x), point.gradient,
                                             obj.names, "observed information", options["stop"])
        s = problem.model.system(point.x)
        point.data["x0"] = tuple(smooth(s, man, problem.x0bar, problem.P0inv,
                                        x0_known=problem.x0_known).x[0]
                                 for man in problem.dataset.maneuvers)
        passes["smoother"] += len(problem.dataset.maneuvers)
        return build_result(self, obj, Run(point, point.x, converged, it, trace, message,
                                           gradient_passes, crb, CRB_METHOD, opt))
