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
without prior, else scipy's L-BFGS-B on J. CRB from statsmodels' covariance (``crb=hessian``:
numerical Hessian; ``opg``), the maneuvers' information summed. Passes: ``filter`` += 1 per
loglike call; one cost and gradient: p + 2 per maneuver (measured).
"""
from __future__ import annotations

import contextlib
import functools
import math
import warnings

import numpy as np

from idbench.driver import (NUMERICAL_FAILURES, Objective, ObjectiveError, Point, Run,
                            build_result, judge)
from idbench.errors import EvaluationError, InputError
from idbench.method import Method, Option
from idbench.result import Iteration

LN2PI = math.log(2.0 * math.pi)
FAILURES = (InputError, ObjectiveError) + NUMERICAL_FAILURES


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
        "crb": Option(str, "hessian", "CRB from statsmodels' numerical Hessian (cov_type="
                      "'approx') or from the outer product of gradients (cov_type='opg')",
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
        cov_type = "approx" if options["crb"] == "hessian" else "opg"
        cov_kwds = {"approx_complex_step": False, "approx_centered": True}
        factr = 1e3 if options["tol"] is None else max(options["tol"] / 2.2e-16, 1.0)
        crb_method = ("statsmodels' " + ("numerical Hessian (approx)" if cov_type == "approx"
                                         else "OPG") + " covariance")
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
                    cov = np.asarray(res.cov_params(), dtype=float)
                    converged = bool(ret.get("converged", False))
                    iterations = int(ret.get("iterations", len(trace) - 1))
                    message = ("statsmodels MLEModel.fit (lbfgs): "
                               + ("converged" if converged else "not converged"))
                else:
                    from scipy.optimize import minimize
                    out = minimize(obj.cost, theta0, jac=obj.gradient, method="L-BFGS-B",
                                   bounds=_bounds(problem), callback=record,
                                   options={"maxiter": options["max_iter"],
                                            "ftol": factr * 2.2e-16, "gtol": 1e-10})
                    theta, converged = np.asarray(out.x, dtype=float), bool(out.success)
                    iterations, cov = int(out.nit), obj.joint_covariance(theta, cov_type, cov_kwds)
                    message = (f"L-BFGS-B on Σ α_j(−ln L_j) of {len(mods)} statsmodels "
                               f"models: {out.message}")
        except FAILURES as exc:
            theta = trace[-1].theta if trace else theta0
            point = Point(theta, trace[-1].cost if trace else math.inf)
            return build_result(self, obj, Run(point, theta, False, max(len(trace) - 1, 0),
                                               trace, f"statsmodels failed: {exc}",
                                               gradient_passes or sum(passes.values()) - before,
                                               np.full(p, math.inf), crb_method))
        with quiet():
            g_end, J_end = obj.gradient(theta), obj.cost(theta)
        if np.array_equal(trace[-1].theta, theta):      # the answer replaces its own entry
            trace.pop()
        trace.append(Iteration(len(trace), J_end, theta.copy(), g_end))
        info = (np.linalg.pinv(cov) if cov.ndim == 2 and np.all(np.isfinite(cov))
                else np.full((p, p), np.nan))       # the information statsmodels' CRB inverts
        converged, message, crb, opt = judge(converged, message, info, g_end, obj.names,
                                             "information", options["stop"])
        message += f"; CRB from {crb_method}"
        return build_result(self, obj, Run(Point(theta, float(J_end), g_end), theta, converged,
                                           iterations, trace, message, gradient_passes, crb,
                                           crb_method, opt))
