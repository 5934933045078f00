"""Exact maximum likelihood with statsmodels' state-space models (docs/methods.md §13).

The model file is mapped onto statsmodels' linear Gaussian state space (``MLEModel``),

    x_{t+1} = T x_t + c_t + R η_t,   η_t ~ N(0, Q)      T = Φ(θ), R = Γw(θ), c_t = Γu(θ) u_t
    y_t     = Z x_t + d_t + ε_t,     ε_t ~ N(0, R)      Z = H(θ), d_t = D(θ) u_t

(docs/methods.md §1; continuous time through the zero-order hold). Inputs enter through the
time-varying intercepts; missing measurements are NaN (per channel); x̄_0, P_0 a known
initialization (a diffuse P_0: statsmodels' exact diffuse one).

Objective (:class:`StatsmodelsObjective`): J(θ) = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j(−ln L_j(θ)
− ½M_j ln 2π) (M_j scalar measurements: filter-error-ml's scale), ∇J by statsmodels' score
(forward differences). Fit: ``MLEModel.fit`` (L-BFGS-B) for one maneuver of weight 1
without prior, else scipy's L-BFGS-B on J.

The answer is judged, and by default (``crb=hessian``) its CRB computed, with the gradient
and Hessian of the same J by central differences of statsmodels' log-likelihood, each
parameter's step STEP times its own curvature scale 1/sqrt(∂²J/∂θ_i²) (:func:`differences`,
the scale found by :func:`curvature_scales`). Not statsmodels' numerical Hessian
(cov_type='approx' with real steps): it differentiates a forward-difference score whose
rounding error (ε·|ln L| over a step of 1.5e-8·max(|θ_i|, 0.1)) it divides by its own step
of 6e-6·max(|θ_i|, 0.1) — on a 650-sample record |ln L| ≈ 6000, that noise (≈ 10² in the
Hessian's entries) exceeds the curvature of a poorly determined parameter (≈ 25 for a CRB
of 0.2): its CRBs were off by a factor up to 2 and its Hessian at the exact optimum not
positive definite. Its complex step is unavailable (θ → Φ, Γu, … is real here) and its
Harvey information (cov_type='oim') fails on missing measurements. ``crb=opg``: the CRB
from statsmodels' outer product of gradients, the maneuvers' information summed (the
verdict still from the Hessian). Which parameters get a CRB the judge decides with the
outer product of the per-sample scores at the same steps (:meth:`StatsmodelsObjective.
information`): a difference Hessian is not singular along a direction the data do not
inform (its truncation and rounding errors, J's gradient term there), the per-sample
scores are, sample by sample. Passes: ``filter`` += 1 per loglike call; one cost and
gradient: p + 2 per maneuver (measured); the verdict 1 + 2p(p + 1) + 2·(2 to 8)p cost
evaluations and 2p per-sample likelihoods per maneuver, counted as ``filter_hessian``.
"""
from __future__ import annotations

import contextlib
import functools
import math
import warnings

import numpy as np

from idbench.driver import (NUMERICAL_FAILURES, Objective, ObjectiveError, Point, Run,
                            build_result, covariance, hessian_passes, judge)
from idbench.errors import EvaluationError, InputError
from idbench.method import Method, Option
from idbench.result import Iteration

LN2PI = math.log(2.0 * math.pi)
FAILURES = (InputError, ObjectiveError) + NUMERICAL_FAILURES
STEP = 5e-3           # central-difference step in units of each parameter's curvature scale
SCALE_ROUNDS = 6      # at most this many trial steps per parameter to find that scale
HESSIAN_LABEL = ("Hessian by central differences of statsmodels' log-likelihood (steps "
                 f"{STEP:g} of each parameter's curvature scale)")


def curvature_scales(cost, theta, f0):
    """Per parameter the scale 1/sqrt(c_i) of J along it, c_i = ∂²J/∂θ_i² by a central
    second difference: first with the step 1e-4·|θ_i| (1e-4 at 0), then with STEP times the
    scale just found, until the step settles within a factor 3; a curvature ≤ 0 (rounding,
    or no information) retries 100× wider. Returns the steps h_i = STEP·scale_i (the last
    step tried where no positive curvature was found; 0 where J does not change at all)."""
    h = 1e-4 * np.where(theta != 0.0, np.abs(theta), 1.0)
    for i in range(theta.size):
        for _ in range(SCALE_ROUNDS):
            e = np.zeros(theta.size)
            e[i] = h[i]
            fp, fm = cost(theta + e), cost(theta - e)
            c = (fp - 2.0 * f0 + fm) / h[i] ** 2
            if fp == f0 == fm:           # the parameter has no effect: no step at all
                h[i] = 0.0
                break
            if not c > 0.0:
                h[i] *= 100.0
                continue
            new = STEP / math.sqrt(c)
            settled = h[i] / 3.0 <= new <= 3.0 * h[i]
            h[i] = new
            if settled:
                break
    return h


def differences(cost, theta):
    """(∇J, ∇²J, h) at θ by central differences of ``cost`` with the steps h of
    :func:`curvature_scales` (a parameter without effect: zero row and column)."""
    theta = np.asarray(theta, dtype=float)
    p, f0 = theta.size, cost(theta)
    h = curvature_scales(cost, theta, f0)
    E = np.diag(h)
    fp = np.array([cost(theta + E[i]) if h[i] else f0 for i in range(p)])
    fm = np.array([cost(theta - E[i]) if h[i] else f0 for i in range(p)])
    safe = np.where(h > 0.0, h, 1.0)
    g = np.where(h > 0.0, (fp - fm) / (2.0 * safe), 0.0)
    H = np.diag(np.where(h > 0.0, (fp - 2.0 * f0 + fm) / safe ** 2, 0.0))
    for i in range(p):
        for j in range(i if h[i] else 0):
            if h[j]:
                H[i, j] = H[j, i] = ((cost(theta + E[i] + E[j]) - cost(theta + E[i] - E[j])
                                      - cost(theta - E[i] + E[j]) + cost(theta - E[i] - E[j]))
                                     / (4.0 * h[i] * h[j]))
    return g, H, h


def _counted(method, rejected=None):
    """``method`` counting one ``filter`` pass per call; ``rejected``: its value where the
    model cannot be evaluated (a rejected trial point, not the end of the fit)."""
    def call(self, params, *args, **kwargs):
        self.idb_passes["filter"] += 1
        try:
            return method(self, params, *args, **kwargs)
        except EvaluationError:
            if rejected is None:
                raise
            return rejected
    return call


@functools.cache
def _state_space_class():
    """The MLEModel subclass, built on first use (statsmodels is imported lazily: method
    discovery must not pay for it)."""
    from statsmodels.tsa.statespace.mlemodel import MLEModel

    class IdbenchStateSpace(MLEModel):
        """One maneuver of an idbench model as a statsmodels state space (module doc)."""

        def __init__(self, model, maneuver, x0bar, P0, passes=None):
            super().__init__(np.where(maneuver.mask, maneuver.z, np.nan), k_states=model.n,
                             k_posdef=max(len(model.noises), 1))
            self.idb_model, self.idb_u = model, np.asarray(maneuver.u, dtype=float)
            self.idb_passes = passes if passes is not None else {"filter": 0}
            self.idb_count = int(np.count_nonzero(maneuver.mask))
            if P0 is None:
                self.ssm.initialize_diffuse()
            else:
                self.initialize_known(np.asarray(x0bar, dtype=float),
                                      np.asarray(P0, dtype=float))
            self.update(model.theta0)

        param_names = property(lambda self: list(self.idb_model.names))
        start_params = property(lambda self: np.array(self.idb_model.theta0, dtype=float))

        def update(self, params, transformed=True, includes_fixed=False,
                   complex_step=False):
            params = super().update(params, transformed=transformed,
                                    includes_fixed=includes_fixed, complex_step=complex_step)
            s = self.idb_model.system(np.asarray(params, dtype=float))
            self["design"], self["obs_cov"], self["transition"] = s.H, s.R, s.Phi
            noisy = s.Gamma_w.shape[1] > 0     # else one dummy channel with zero loading
            self["selection"] = s.Gamma_w if noisy else np.zeros((s.Phi.shape[0], 1))
            self["state_cov"] = s.Q if noisy else np.ones((1, 1))
            self["state_intercept"] = np.ascontiguousarray((self.idb_u @ s.Gamma_u.T).T)
            self["obs_intercept"] = np.ascontiguousarray((self.idb_u @ s.D.T).T)
            return params

        # one ``filter`` pass per call of these (each is a Kalman-filter pass)
        loglike = _counted(MLEModel.loglike, rejected=-np.inf)
        loglikeobs, filter, smooth = (_counted(getattr(MLEModel, name)) for name in
                                      ("loglikeobs", "filter", "smooth"))

        def cost(self, params):
            """−ln L − ½ M ln 2π: the exact-likelihood cost on filter-error-ml's scale."""
            return -float(self.loglike(params)) - 0.5 * self.idb_count * LN2PI

    return IdbenchStateSpace


def models(problem):
    """One statsmodels MLEModel per maneuver (P_0 None: diffuse, zeros: known x_0), sharing
    the problem's pass counter."""
    cls, model = _state_space_class(), problem.model
    return [cls(model, man, problem.x0bar, model.P0, problem.passes)
            for man in problem.dataset.maneuvers]


@contextlib.contextmanager
def quiet():
    """statsmodels' warnings and numpy's floating-point complaints off."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


class StatsmodelsObjective(Objective):
    """J(θ) = prior + Σ_j α_j cost_j(θ) and ∇J by statsmodels' finite-difference score."""

    def __init__(self, problem, options):
        super().__init__(problem, options)
        self.mods, self.weights = models(problem), problem.dataset.weights

    def cost(self, theta):
        return self.problem.prior_term(theta)[0] + sum(
            a * m.cost(theta) for m, a in zip(self.mods, self.weights))

    def gradient(self, theta):
        return self.problem.prior_term(theta)[1] - sum(
            a * m.score(theta, approx_complex_step=False) for m, a in zip(self.mods, self.weights))

    def _checked(self, func, x):
        try:
            with quiet():
                value = func(x)
        except InputError as exc:       # an expression that cannot be evaluated at this θ
            raise ObjectiveError(str(exc)) from None
        if not np.all(np.isfinite(value)):
            raise ObjectiveError("likelihood or score not finite")
        return value

    def trial(self, x):
        x = np.asarray(x, dtype=float)
        return Point(x, float(self._checked(self.cost, x)))

    def evaluate(self, x, curvature=True):
        point = x if isinstance(x, Point) else self.trial(x)
        return Point(point.x, point.cost, np.asarray(self._checked(self.gradient, point.x), float))

    def initial_states(self, point):
        return tuple(np.array(self.problem.x0bar, dtype=float) for _ in self.mods)

    def information(self, theta, h):
        """The outer product of the per-sample scores, Θ⁻¹ + Σ_j α_j Σ_t s_t s_tᵀ, s_t the
        central differences of sample t's term of ln L_j with the steps h (0 for a
        parameter with h = 0): singular exactly along the directions that no sample's
        likelihood sees to first order — where the likelihood depends on θ only through
        a combination, every s_tᵀv = 0 — the judge's identifiability matrix
        (:func:`idbench.driver.informed`). None with fewer samples measured than 2p (its
        rank is at most their number)."""
        samples = sum(int(np.count_nonzero(np.isfinite(np.reshape(m.endog, (m.nobs, -1)))
                                           .any(axis=1))) for m in self.mods)
        if samples < 2 * theta.size:
            return None

        def terms(x):
            return np.concatenate([math.sqrt(a) * np.asarray(m.loglikeobs(x), dtype=float)
                                   for m, a in zip(self.mods, self.weights)])

        E = np.diag(h)
        rows = [(terms(theta + E[i]) - terms(theta - E[i])) / (2.0 * h[i]) if h[i] else None
                for i in range(theta.size)]
        width = next((r.size for r in rows if r is not None), 0)
        S = np.array([np.zeros(width) if r is None else r for r in rows]).reshape(-1, width)
        info = np.diag(np.asarray(self.problem.prior_weight, dtype=float)) + S @ S.T
        return 0.5 * (info + info.T)

    def joint_covariance(self, theta, cov_type, cov_kwds):
        """(Σ_j α_j I_j + Θ⁻¹)⁻¹ with each maneuver's information from statsmodels."""
        info = np.diag(self.problem.prior_weight).astype(float)
        for mod, alpha in zip(self.mods, self.weights):
            # a fresh cov_kwds per call: statsmodels keeps state in the dict it is given
            res = mod.smooth(theta, cov_type=cov_type, cov_kwds=dict(cov_kwds))
            info += alpha * np.linalg.pinv(np.asarray(res.cov_params(), dtype=float))
        try:
            return np.linalg.inv(0.5 * (info + info.T))
        except np.linalg.LinAlgError:
            return np.full(info.shape, np.nan)


def _bounds(problem):
    return [tuple(float(v) if math.isfinite(v) else None for v in pair)
            for pair in zip(*problem.bounds())]


class StatsmodelsML(Method):
    name = "statsmodels-ml"
    summary = ("exact maximum likelihood with statsmodels' MLEModel (Kalman filter, score by "
               "finite differences, L-BFGS-B)")
    requires = ("statsmodels",)
    options = {
        "crb": Option(str, "hessian", "CRB from the Hessian by central differences of "
                      "statsmodels' log-likelihood (steps scaled to each parameter's "
                      "curvature) or from statsmodels' outer product of gradients "
                      "(cov_type='opg'); either way the Hessian judges the answer",
                      ("hessian", "opg")),
    }
    models = staticmethod(models)

    def objective(self, problem, options):
        return StatsmodelsObjective(problem, options)

    def fit(self, problem, options):
        """statsmodels' (or scipy's) L-BFGS-B on the objective; the result by build_result."""
        obj = self.objective(problem, options)
        p, mods, passes = obj.p, obj.mods, problem.passes
        theta0 = np.array(problem.model.theta0, dtype=float)
        opg = options["crb"] == "opg"
        cov_type = "opg" if opg else "none"      # statsmodels' own covariance only for opg
        cov_kwds = {"approx_complex_step": False, "approx_centered": True}
        factr = 1e3 if options["tol"] is None else max(options["tol"] / 2.2e-16, 1.0)
        crb_method = "statsmodels' OPG covariance" if opg else HESSIAN_LABEL
        trace, before, gradient_passes = [], sum(passes.values()), None

        def record(theta, grad=None):
            th = np.array(theta, dtype=float)
            trace.append(Iteration(len(trace), obj.cost(th), th,
                                   np.full(th.size, np.nan) if grad is None else grad))

        try:
            with quiet():
                record(theta0, obj.gradient(theta0))     # one cost and gradient: measured
                gradient_passes = sum(passes.values()) - before
                if len(mods) == 1 and obj.weights[0] == 1.0 and not any(problem.prior_weight):
                    res = mods[0].fit(start_params=theta0, method="lbfgs",
                                      maxiter=options["max_iter"], disp=0,
                                      callback=record, optim_score="approx",
                                      optim_complex_step=False, cov_type=cov_type,
                                      cov_kwds=cov_kwds, bounds=_bounds(problem),
                                      factr=factr, pgtol=1e-10)
                    theta, ret = np.asarray(res.params, dtype=float), res.mle_retvals or {}
                    cov = np.asarray(res.cov_params(), dtype=float) if opg else None
                    converged = bool(ret.get("converged", False))
                    iterations = int(ret.get("iterations", len(trace) - 1))
                    message = ("statsmodels MLEModel.fit (lbfgs): " + (
                        "converged" if converged else "not converged" + (
                            f" (reached max_iter = {options['max_iter']})"
                            if ret.get("warnflag") == 1 else "")))
                else:
                    from scipy.optimize import minimize
                    out = minimize(obj.cost, theta0, jac=obj.gradient, method="L-BFGS-B",
                                   bounds=_bounds(problem), callback=record,
                                   options={"maxiter": options["max_iter"],
                                            "ftol": factr * 2.2e-16, "gtol": 1e-10})
                    theta, converged = np.asarray(out.x, dtype=float), bool(out.success)
                    iterations = int(out.nit)
                    cov = obj.joint_covariance(theta, cov_type, cov_kwds) if opg else None
                    message = (f"L-BFGS-B on Σ α_j(−ln L_j) of {len(mods)} statsmodels "
                               f"models: {out.message}")
        except FAILURES as exc:
            theta = trace[-1].theta if trace else theta0
            point = Point(theta, trace[-1].cost if trace else math.inf)
            return build_result(self, obj, Run(point, theta, False, max(len(trace) - 1, 0),
                                               trace, f"statsmodels failed: {exc}",
                                               gradient_passes or sum(passes.values()) - before,
                                               np.full(p, math.inf), crb_method))
        with quiet(), hessian_passes(problem):      # the verdict: module docstring
            g_end, H, steps = differences(obj.cost, theta)
            try:
                ident = obj.information(theta, steps)
            except FAILURES:
                ident = None
        J_end = trace[-1].cost if np.array_equal(trace[-1].theta, theta) else obj.cost(theta)
        if np.array_equal(trace[-1].theta, theta):      # the answer replaces its own entry
            trace.pop()
        trace.append(Iteration(len(trace), J_end, theta.copy(), g_end))
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(g_end))):
            message += ("; the likelihood is not finite within the difference steps around "
                        "the answer: optimality and CRB unknown")
            H = np.full((p, p), np.nan)
        if ident is not None and not np.all(np.isfinite(ident)):
            ident = None
        converged, message, crb, opt = judge(converged, message, H, g_end, obj.names,
                                             "central-difference Hessian of statsmodels' "
                                             "log-likelihood", options["stop"], ident=ident)
        covariance_ = covariance(H, ident)
        if opg:         # the CRB from statsmodels' OPG, where the Hessian sees information
            ok = np.isfinite(crb) & np.all(np.isfinite(cov))
            crb = np.where(ok, np.sqrt(np.clip(np.diag(cov), 0.0, None)), np.inf)
            covariance_ = cov if ok.all() else None
        message += f"; CRB from {crb_method}"
        return build_result(self, obj, Run(Point(theta, float(J_end), g_end), theta, converged,
                                           iterations, trace, message, gradient_passes, crb,
                                           crb_method, opt, covariance_))
