"""Exact maximum likelihood with statsmodels' state-space models (a peer of filter-error-ml).

The model file is mapped onto statsmodels' linear Gaussian state space (``MLEModel``),

    x_{t+1} = T x_t + c_t + R η_t,   η_t ~ N(0, Q)      T = Φ(θ), R = Γw(θ), c_t = Γu(θ) u_t
    y_t     = Z x_t + d_t + ε_t,     ε_t ~ N(0, R)      Z = H(θ), d_t = D(θ) u_t

(MATH §1; continuous-time models through their zero-order hold, ``model.system(θ)`` at
each θ). The inputs enter through the time-varying ``state_intercept`` and ``obs_intercept``;
``update(θ)`` sets every matrix from ``model.system(θ)``. Missing measurements are NaN
(statsmodels skips them per channel, as idbench does). The initial state is the model's
x̄_0, P_0 as a known initialization (``initialize_known``; P_0 = 0 for a known initial
state); a diffuse P_0 uses statsmodels' exact diffuse initialization.

Cost: J(θ) = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j(−ln L_j(θ) − ½ M_j ln 2π), M_j the number of
scalar measurements — the exact likelihood on the scale of filter-error-ml's
``steady_state=false`` cost (½Σ eᵀΣ⁻¹e + ½Σ ln|Σ|), so both report the same J.

Fit: one maneuver with weight 1 and no θ prior is statsmodels' own ``MLEModel.fit``
(L-BFGS-B, score by forward finite differences of the loglike, p + 1 loglikes per
gradient; complex step is off because idbench's matrix expressions are real). Otherwise
the same L-BFGS-B (scipy) on J with the per-maneuver statsmodels scores. CRB =
sqrt(diag(cov)) with statsmodels' covariance: ``crb=hessian`` (default) the inverse of the
numerical Hessian of −ln L (``cov_type='approx'``, centered finite differences of the
finite-difference score), ``crb=opg`` the outer product of the per-observation gradients.

Pass counts: ``filter`` += 1 per loglike (or loglikeobs, filter, smooth) call of a
statsmodels model, i.e. per Kalman-filter pass through one maneuver. The trace holds J and
θ after every optimizer iteration (gradients where they were computed: start and end).
"""
from __future__ import annotations

import math
import warnings

import numpy as np

from idbench.errors import InputError
from idbench.method import Method, Option
from idbench.result import FitResult, Iteration

LN2PI = math.log(2.0 * math.pi)
_CLASS = None


def _state_space_class():
    """The MLEModel subclass, built on first use (statsmodels is imported lazily: method
    discovery must not pay for it)."""
    global _CLASS
    if _CLASS is not None:
        return _CLASS
    from statsmodels.tsa.statespace.mlemodel import MLEModel

    class IdbenchStateSpace(MLEModel):
        """One maneuver of an idbench model as a statsmodels state space (module doc)."""

        def __init__(self, model, maneuver, x0bar, P0, passes=None):
            z = np.where(maneuver.mask, maneuver.z, np.nan)
            n, q = model.n, len(model.noises)
            super().__init__(z, k_states=n, k_posdef=max(q, 1))
            self.idb_model = model
            self.idb_u = np.asarray(maneuver.u, dtype=float)
            self.idb_passes = passes if passes is not None else {"filter": 0}
            self.idb_count = int(np.count_nonzero(maneuver.mask))
            if P0 is None:
                self.ssm.initialize_diffuse()
            else:
                self.initialize_known(np.asarray(x0bar, dtype=float),
                                      np.asarray(P0, dtype=float))
            self.update(model.theta0)

        @property
        def param_names(self):
            return list(self.idb_model.names)

        @property
        def start_params(self):
            return np.array(self.idb_model.theta0, dtype=float)

        def update(self, params, transformed=True, includes_fixed=False,
                   complex_step=False):
            params = super().update(params, transformed=transformed,
                                    includes_fixed=includes_fixed, complex_step=complex_step)
            s = self.idb_model.system(np.asarray(params, dtype=float))
            n = s.Phi.shape[0]
            self["design"] = s.H
            self["obs_cov"] = s.R
            self["transition"] = s.Phi
            if s.Gamma_w.shape[1]:
                self["selection"] = s.Gamma_w
                self["state_cov"] = s.Q
            else:  # no process noise: one dummy channel with zero loading
                self["selection"] = np.zeros((n, 1))
                self["state_cov"] = np.ones((1, 1))
            self["state_intercept"] = np.ascontiguousarray((self.idb_u @ s.Gamma_u.T).T)
            self["obs_intercept"] = np.ascontiguousarray((self.idb_u @ s.D.T).T)
            return params

        def _count(self):
            self.idb_passes["filter"] += 1

        def loglike(self, params, *args, **kwargs):
            self._count()
            return super().loglike(params, *args, **kwargs)

        def loglikeobs(self, params, *args, **kwargs):
            self._count()
            return super().loglikeobs(params, *args, **kwargs)

        def filter(self, params, *args, **kwargs):
            self._count()
            return super().filter(params, *args, **kwargs)

        def smooth(self, params, *args, **kwargs):
            self._count()
            return super().smooth(params, *args, **kwargs)

        def cost(self, params):
            """−ln L − ½ M ln 2π: the exact-likelihood cost on filter-error-ml's scale."""
            return -float(self.loglike(params)) - 0.5 * self.idb_count * LN2PI

    _CLASS = IdbenchStateSpace
    return _CLASS


def state_space(model, maneuver, x0bar, P0, passes=None):
    """statsmodels MLEModel of ``model`` on one maneuver; ``P0`` None: diffuse, zeros: known
    x_0. ``passes`` (a dict or Counter) receives one ``filter`` per Kalman-filter pass."""
    return _state_space_class()(model, maneuver, x0bar, P0, passes)


def _bounds(problem):
    lo, hi = problem.bounds()
    return [(None if not math.isfinite(a) else float(a), None if not math.isfinite(b)
             else float(b)) for a, b in zip(lo, hi)]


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

    @staticmethod
    def models(problem):
        """One statsmodels model per maneuver, sharing the problem's pass counter."""
        model = problem.model
        P0 = model.P0 if model.P0 is not None else None
        return [state_space(model, man, problem.x0bar, P0, problem.passes)
                for man in problem.dataset.maneuvers]

    def evaluate(self, problem, theta, options):
        """J(θ) and ∇J by statsmodels' finite-difference score (p + 1 loglikes each)."""
        theta = np.asarray(theta, dtype=float)
        J, grad = problem.prior_term(theta)
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for mod, alpha in zip(self.models(problem), problem.dataset.weights):
                    J += alpha * mod.cost(theta)
                    grad = grad - alpha * mod.score(theta, approx_complex_step=False)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, InputError):
            return math.inf, None
        if not (math.isfinite(J) and np.all(np.isfinite(grad))):
            return math.inf, None
        return float(J), np.asarray(grad, dtype=float)

    def fit(self, problem, options):
        model = problem.model
        mods = self.models(problem)
        weights = problem.dataset.weights
        theta0 = np.array(model.theta0, dtype=float)
        cov_type = "approx" if options["crb"] == "hessian" else "opg"
        cov_kwds = {"approx_complex_step": False, "approx_centered": True}
        factr = 1e3 if options["tol"] is None else max(options["tol"] / 2.2e-16, 1.0)
        trace, message = [], ""

        def total(theta):
            J, _ = problem.prior_term(theta)
            return J + sum(a * m.cost(theta) for m, a in zip(mods, weights))

        def gradient(theta):
            _, g = problem.prior_term(theta)
            return g - sum(a * m.score(theta, approx_complex_step=False)
                           for m, a in zip(mods, weights))

        def record(theta, grad=None):
            th = np.array(theta, dtype=float)
            trace.append(Iteration(len(trace), total(th), th,
                                   np.full(th.size, np.nan) if grad is None else grad))

        own = (len(mods) == 1 and weights[0] == 1.0 and not np.any(problem.prior_weight))
        converged = False
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                record(theta0, gradient(theta0))
                if own:
                    res = mods[0].fit(start_params=theta0, method="lbfgs",
                                      maxiter=options["max_iter"], disp=0,
                                      callback=record, optim_score="approx",
                                      optim_complex_step=False, cov_type=cov_type,
                                      cov_kwds=cov_kwds, bounds=_bounds(problem),
                                      factr=factr, pgtol=1e-10)
                    theta = np.asarray(res.params, dtype=float)
                    cov = np.asarray(res.cov_params(), dtype=float)
                    ret = res.mle_retvals or {}
                    converged = bool(ret.get("converged", False))
                    iterations = int(ret.get("iterations", len(trace) - 1))
                    message = ("statsmodels MLEModel.fit (lbfgs): "
                               + ("converged" if converged else "not converged"))
                else:
                    from scipy.optimize import minimize
                    out = minimize(total, theta0, jac=gradient, method="L-BFGS-B",
                                   bounds=_bounds(problem), callback=record,
                                   options={"maxiter": options["max_iter"],
                                            "ftol": factr * 2.2e-16, "gtol": 1e-10})
                    theta, converged = np.asarray(out.x, dtype=float), bool(out.success)
                    iterations = int(out.nit)
                    cov = self._joint_covariance(problem, mods, theta, cov_type, cov_kwds)
                    message = (f"L-BFGS-B on Σ α_j(−ln L_j) of {len(mods)} statsmodels "
                               f"models: {out.message}")
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, InputError) as exc:
            theta = trace[-1].theta if trace else theta0
            return self._result(problem, theta, np.full(model.p, math.inf),
                                trace[-1].cost if trace else math.inf, False,
                                max(len(trace) - 1, 0), trace, f"statsmodels failed: {exc}",
                                options)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g_end = gradient(theta)
            J_end = total(theta)
        if not trace or not np.array_equal(trace[-1].theta, theta):
            trace.append(Iteration(len(trace), J_end, theta.copy(), g_end))
        else:
            trace[-1] = Iteration(trace[-1].iteration, J_end, theta.copy(), g_end)
        diag = np.diag(cov) if cov.ndim == 2 else np.full(model.p, np.nan)
        crb = np.where(np.isfinite(diag) & (diag >= 0), np.sqrt(np.abs(diag)), math.inf)
        which = "numerical Hessian (approx)" if cov_type == "approx" else "OPG"
        message += f"; CRB from statsmodels' {which} covariance"
        return self._result(problem, theta, crb, J_end, converged, iterations, trace,
                            message, options)

    @staticmethod
    def _joint_covariance(problem, mods, theta, cov_type, cov_kwds):
        """(Σ_j α_j I_j + Θ⁻¹)⁻¹ with each maneuver's information from statsmodels."""
        info = np.diag(problem.prior_weight).astype(float)
        for mod, alpha in zip(mods, problem.dataset.weights):
            res = mod.smooth(theta, cov_type=cov_type, cov_kwds=cov_kwds)
            info += alpha * np.linalg.pinv(np.asarray(res.cov_params(), dtype=float))
        try:
            return np.linalg.inv(0.5 * (info + info.T))
        except np.linalg.LinAlgError:
            return np.full(info.shape, np.nan)

    def _result(self, problem, theta, crb, cost, converged, iterations, trace, message,
                options):
        model = problem.model
        return FitResult(method=self.name, names=model.names, estimates=np.asarray(theta),
                         crb=np.asarray(crb, dtype=float), cost=float(cost),
                         converged=converged, iterations=iterations, trace=tuple(trace),
                         passes=dict(problem.passes), gradient_passes=model.p + 1,
                         initial_states=tuple(np.array(problem.x0bar, dtype=float)
                                              for _ in problem.dataset.maneuvers),
                         message=message, options=dict(options))
