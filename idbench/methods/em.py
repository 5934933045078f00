"""Expectation–maximization (Shumway & Stoffer 1982) for θ of Φ, Γu, H, D and of the noise
covariances Q, R: docs/methods.md §12.

Discrete time, [Φ Γu](θ) = F_0 + Σθ_iF_i, [H D](θ) = G_0 + Σθ_iG_i, ξ_k = [x_k; u_k]; Q and R
split into blocks with a closed-form M-step (idbench.em_steps). The cost (:class:`EMObjective`)
is the exact NLL of the shared Kalman filter (idbench.smoother.kalman), up to ½M ln 2π; its
gradient comes from the E-step by Fisher's identity (Louis 1982): Mθ' − b for Φ, Γu, H, D,
with (M, b) the quadratic form of the expected complete-data NLL, and ⟨∂E/∂Q, ∂Q/∂θ_i⟩ +
⟨∂E/∂R, ∂R/∂θ_i⟩ for the noise parameters (:meth:`EMObjective.e_step`: smoothed means from
idbench.smoother.smooth, covariances from the RTS pass idbench.kernels.rts_covariances). EM
keeps its own loop of ECM steps (Meng & Rubin 1993, :meth:`EMObjective.ecm_step`): θ of Φ,
Γu, H, D by θ_new = M⁻¹b at the old Q, R (:func:`m_step`), then Q, R in closed form given
θ_new; stop by the rule of docs/methods.md §2 guarded by :func:`remaining_decrease` (EM
converges linearly) — with stop=optimal and tol unset at a relative change of J of
idbench.driver.OPTIMAL_TOL (1e-12), as the quasi-Newton driver, then the optimality test
(no restart: more EM steps are the only remedy, max_iter); CRB from the observed
information, central differences of the exact gradient (2p E-steps); the result by
idbench.driver.build_result.

Passes (measured): ``filter``, ``smoother``, ``covariance`` += 1 per maneuver per evaluation
(3 per maneuver per gradient); the CRB's E-steps count as ``smoother_hessian`` and
``covariance_hessian``, the final x̂_0 as ``smoother``.
"""
from __future__ import annotations

import math

import numpy as np

from idbench.driver import (NUMERICAL_FAILURES, OPTIMAL_TOL, Objective, ObjectiveError, Point,
                            Run, build_result, judge, stop_message)
from idbench.em_steps import (Moments, add_block, block_step, covariance_gradient, m_step,
                              noise_model, process_weight,
                              remaining_decrease, second_moment, smoothed_covariances)
from idbench.errors import InputError
from idbench.expr import affine_form
from idbench.linalg import sym
from idbench.method import Method, Option
from idbench.optimize import converged_by, hessian_by_differences
from idbench.result import Iteration

FAILURES = (ObjectiveError,) + NUMERICAL_FAILURES
CRB_METHOD = "observed information: Hessian by central differences of the exact gradient"


class EMObjective(Objective):
    """J = −ln L (trial: one filter pass per maneuver); evaluate adds the E-step, whose (M, b)
    give ∇J = Mθ − b for Φ, Γu, H, D and whose moments give the noise parameters' part and
    the M-step. The constructor refuses, naming the field, the models docs/methods.md §12
    lists (its complete-data likelihood needs them)."""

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
        self.noise = np.isin(model.names, model.noise_parameters)
        for key in ("Phi", "Gamma_u", "Gamma_w", "H", "D"):
            for r, c, ex in model.matrices[key].entries:
                if key == "Gamma_w" and ex.names:
                    raise InputError(src, f"parameters.{min(ex.names)}", "enters Gamma_w: EM "
                                     "updates parameters of Phi, Gamma_u, H, D, Q, R only")
                if ex.names & set(model.noise_parameters):
                    shared = min(ex.names & set(model.noise_parameters))
                    raise InputError(src, f"parameters.{shared}", "enters a noise covariance "
                                     "and a system matrix: EM's two M-steps need them apart")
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
        self.dQ, self.dR = jac["Q"], jac["R"]                              # constant: affine
        W, Vk = process_weight(s.Gamma_w, s.Q)
        self.W = None if "Q" in model.noise else W                         # Q fixed: once
        outside = np.eye(model.n) - Vk @ Vk.T
        for Fi, Gi, name, noise in zip(self.F, self.G, model.names, self.noise):
            if np.any(Fi) and np.linalg.norm(outside @ Fi) > 1e-10 * np.linalg.norm(Fi):
                raise InputError(src, f"parameters.{name}", "moves a state equation without "
                                 "process noise (outside the range of Gamma_w Q Gamma_wᵀ): "
                                 "the EM complete-data likelihood is degenerate in it")
            if not (noise or np.any(Fi) or np.any(Gi)):
                raise InputError(src, f"parameters.{name}", "enters no matrix EM updates")
        self.blocks, self.Gw_pinv = noise_model(problem, s.Gamma_w)
        self.P0 = np.zeros((model.n,) * 2) if problem.x0_known else np.array(model.P0, float)

    def trial(self, x):
        from idbench.smoother import kalman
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
        mom = self.e_step(point.x)
        M, b = self.quadratic(point.x, mom)
        gradient = M @ point.x - b + self.noise_gradient(point.x, mom)
        return Point(point.x, point.cost, gradient, data={"M": M, "b": b, "moments": mom})

    def e_step(self, theta, kind=""):
        """:class:`Moments` at θ′ (Shumway & Stoffer, *Time Series Analysis*, 4th ed., §6.3):
        smoothed means ξ̂_k, S_k = E[ξ_kξ_kᵀ] = ξ̂_kξ̂_kᵀ + blockdiag(P_k, 0), E[x_{k+1}ξ_kᵀ] =
        x̂_{k+1}ξ̂_kᵀ + [P_{k+1,k} 0]. Passes counted as ``smoother`` and ``covariance`` +
        ``kind``."""
        from idbench.smoother import smooth
        pr, n = self.problem, self.model.n
        s = self.model.system(theta)
        mom = Moments(0.0, 0.0, 0.0, 0.0, {})
        for man, a in zip(pr.dataset.maneuvers, pr.dataset.weights):
            sm = smooth(s, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known)
            pr.passes["smoother" + kind] += 1
            Ps, Plag = smoothed_covariances(s, man, self.P0)
            pr.passes["covariance" + kind] += 1
            xi = np.hstack([sm.x, man.u])                           # ξ̂_k
            C = sm.x[1:].T @ xi[:-1]                                # dynamics, k < N − 1
            C[:, :n] += Plag.sum(axis=0)
            mom.T += a * (man.N - 1)
            mom.S = mom.S + a * second_moment(xi[:-1], Ps[:-1])
            mom.C = mom.C + a * C
            mom.X = mom.X + a * second_moment(sm.x[1:], Ps[1:])
            pat, masks = man.patterns
            for q_, mask in enumerate(masks):                       # measurements, per pattern
                sel = pat == q_
                if sel.any():
                    z, x = man.z[sel], xi[sel]
                    add = [a * sel.sum(), a * second_moment(x, Ps[sel]), a * (z.T @ x),
                           a * sym(z.T @ z)]
                    old = mom.patterns.setdefault(mask.tobytes(), [mask] + [0.0] * 4)
                    old[1:] = [o + d for o, d in zip(old[1:], add)]
        return mom

    def quadratic(self, theta, mom):
        """(M, b) of the expected complete-data NLL ½θᵀMθ − bᵀθ in the parameters of Φ, Γu,
        H, D at the E-step's θ′, W = (ΓwQΓwᵀ)⁺, R̃_p = R_s⁻¹ embedded:

            M_ij = Σ tr(F_iᵀWF_jS) + Σ_p tr(G_iᵀR̃_pG_jS_p) + Θ⁻¹
            b_i  = Σ tr(F_iᵀW(C − F_0S)) + Σ_p tr(G_iᵀR̃_p(Cz_p − G_0S_p)) + Θ⁻¹θ_0"""
        from idbench.smoother import pattern_matrices
        pr, s = self.problem, self.model.system(theta)
        M, b = np.diag(pr.prior_weight).astype(float), pr.prior_weight * pr.prior_mean
        W = self.W if self.W is not None else process_weight(s.Gamma_w, s.Q)[0]
        add_block(M, b, self.F, W, mom.S, mom.C, self.F0)
        pats = list(mom.patterns.values())
        Rts = pattern_matrices(np.zeros((s.R.shape[0], 1)), s.R,
                               np.array([p_[0] for p_ in pats]))[2]
        for (_, _, Sp, Cz, _), Rt in zip(pats, Rts):
            add_block(M, b, self.G, Rt, Sp, Cz, self.G0)
        M = 0.5 * (M + M.T)
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(b))):
            raise ObjectiveError("E-step not finite")
        return M, b

    def noise_statistics(self, theta, mom):
        """(Q's, R's) [(mask, n, E)] at the system of θ: E = Γw⁺ΣE[εεᵀ]Γw⁺ᵀ for the state
        increments ε (w_k = Γw⁺ε_k, Γw of full column rank), ΣE[ννᵀ] per pattern for R."""
        s = self.model.system(theta)
        dyn, meas = mom.residuals(np.hstack([s.Phi, s.Gamma_u]), np.hstack([s.H, s.D]))
        Qs = ([(np.ones(s.Q.shape[0], bool), mom.T, sym(self.Gw_pinv @ dyn @ self.Gw_pinv.T))]
              if self.Gw_pinv is not None else [])
        return Qs, meas

    def noise_gradient(self, theta, mom):
        """The noise parameters' part of ∇J by Fisher's identity: ⟨∂E/∂Q, ∂Q/∂θ_i⟩ +
        ⟨∂E/∂R, ∂R/∂θ_i⟩ (:func:`idbench.em_steps.covariance_gradient`), 0 without them."""
        if not self.blocks:
            return np.zeros(self.p)
        s, (Qs, Rs) = self.model.system(theta), self.noise_statistics(theta, mom)
        g = np.tensordot(self.dR, covariance_gradient(s.R, Rs), 2)
        return g + (np.tensordot(self.dQ, covariance_gradient(s.Q, Qs), 2) if Qs else 0.0)

    def ecm_step(self, point, lo, hi):
        """One ECM step (Meng & Rubin 1993) from the E-step at ``point``: θ of Φ, Γu, H, D by
        :func:`m_step` (Q, R held), then Q and R in closed form given it
        (:func:`idbench.em_steps.block_step`)."""
        x, dyn = point.x.copy(), ~self.noise
        M, b = point.data["M"], point.data["b"]
        if dyn.any():
            x[dyn] = m_step(M[np.ix_(dyn, dyn)], b[dyn], x[dyn], lo[dyn], hi[dyn])
        return self.noise_step(x, point.data["moments"], lo, hi)

    def noise_step(self, x, mom, lo, hi):
        """The noise parameters of x at the maximizer of the expected complete-data
        likelihood given x's Φ, Γu, H, D and the E-step's moments (docs/methods.md §12)."""
        if self.blocks:
            stats = dict(zip("QR", self.noise_statistics(x, mom)))
            for bl in self.blocks:
                x = block_step(bl, x, stats[bl.key], lo, hi)
        return x

    def observed_information(self, theta):
        """I_obs by central differences of the exact gradient (2p E-steps; steps relative
        to each parameter, as idbench.optimize.hessian_by_differences takes them)."""
        def gradient(th):
            try:
                mom = self.e_step(th, kind="_hessian")
                M, b = self.quadratic(th, mom)
                return M @ th - b + self.noise_gradient(th, mom)
            except FAILURES:
                return np.full(self.p, np.nan)
        return hessian_by_differences(gradient, theta)

    def initial_states(self, point):
        """x̂_0 of every maneuver, kept with the answer by :meth:`ExpectationMaximization.fit`."""
        return point.data.get("x0", ())


class ExpectationMaximization(Method):
    name = "em"
    summary = ("EM (Shumway–Stoffer): smoothed moments, exact M-step for parameters affine "
               "in Phi, Gamma_u, H, D, closed-form Q, R (ECM); exact likelihood")
    # EM converges linearly: the shipped scalar example needs 57 steps to 1e-12, scalar-noise
    # (q, r unknown) 662 — the common default of 50 would end both "not converged"
    options = {"max_iter": Option(int, 1000, "iteration limit (EM converges linearly: more "
                                  "steps than the other methods' 50)")}

    def objective(self, problem, options):
        return EMObjective(problem, options)

    def fit(self, problem, options):
        """EM's own loop on the objective (module docstring); the result by build_result."""
        from idbench.smoother import smooth
        obj, passes, tol = self.objective(problem, options), problem.passes, options["tol"]
        if tol is None and options["stop"] == "optimal":
            tol = OPTIMAL_TOL      # as the quasi-Newton driver: 1e-12, then the optimality test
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
        converged, it, last = False, 0, math.nan
        message = (f"reached max_iter = {max_iter} before the relative change of J fell below "
                   f"tol = {tol:g} (EM converges linearly: raise max_iter)" if tol is not None
                   else f"reached max_iter = {max_iter}")
        while it < max_iter:
            try:
                new = obj.evaluate(obj.ecm_step(point, lo, hi))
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
