"""Equation error: least squares on the measured states and their derivatives
(docs/methods.md §11; Klein & Morelli 2006, ch. 5; Jategaonkar 2015, ch. 6).

The model's structure (measured, simulated and held states; measurement parameters φ,
regressed parameters ψ; the regressed rows) and the rows at θ come from the engine,
idbench.regression (:class:`~idbench.regression.Structure`, :func:`~idbench.regression.build`):
each measured state's equation in the units of its output and every other output row
holding parameters; the residual is e = t − Xψ.

Cost (:class:`EquationErrorObjective`, so ``evaluate`` is the generic one): J(θ) =
½ Σ_rows w_r Σ_k α_j e_r,k² + ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0), w_r = 1/s_r² fixed by an unweighted fit at
the start values (two-stage feasible GLS); ∇J exact in ψ, central differences in φ and the
held parameters. Fit: one linear least squares in ψ, φ by variable projection (Golub &
Pereyra 1973; scipy.optimize.least_squares with ψ = ψ̂(φ) eliminated); CRB sqrt(diag(M⁻¹)),
M = ∂eᵀW∂e + Θ⁻¹ over ψ and φ with w_r re-estimated at θ̂; the result by
idbench.driver.build_result (one iteration). Bounds are not enforced.

Passes (measured): ``regression`` += 1 per maneuver per build of the rows, ``simulation``
+= 1 per maneuver per simulation of U (cached per held values: a central difference in a
held parameter simulates again); one evaluation: 2 + 2·(φ and held) builds per maneuver.
"""
from __future__ import annotations

import math

import numpy as np

from idbench.driver import Objective, Point, Run, build_result
from idbench.method import Method, Option
from idbench.optimize import crb_from_information
from idbench.result import Iteration

FD_STEP = 1e-6
CRB_METHOD = "least-squares information ∂eᵀW∂e, weights re-estimated at θ̂"


class EquationErrorObjective(Objective):
    """J(θ) of the regression rows with the weights w_r of the first stage; ∇J exact in ψ,
    central differences in φ and the held parameters."""
    cost_floor = 0.0

    def __init__(self, problem, options):
        from idbench.regression import Structure
        super().__init__(problem, options)
        self.st, self.weights = Structure(problem, options), None

    def group_variances(self, e, g, a):
        G = len(self.st.rows)
        num = np.bincount(g, weights=a * e * e, minlength=G)
        den = np.bincount(g, weights=a, minlength=G)
        return np.where(den > 0, num / np.maximum(den, 1e-300), 1.0)

    def stage_one(self):
        """w_r = 1/s_r² from the unweighted least squares at the start values."""
        from idbench.regression import build, weighted_lstsq
        if self.weights is None:
            t, X, g, a = build(self.st, self.problem.model.theta0)
            sw = np.sqrt(a)
            e = t - X @ weighted_lstsq(X * sw[:, None], t * sw)
            G = len(self.st.rows)
            scale2 = np.bincount(g, weights=a * t * t, minlength=G) / np.maximum(
                np.bincount(g, weights=a, minlength=G), 1e-300)
            self.weights = 1.0 / np.maximum(self.group_variances(e, g, a), 1e-28 * scale2 + 1e-300)
        return self.weights

    def solve_psi(self, theta, data=None):
        """ψ̂ minimizing J at fixed φ and held values; returns (θ with ψ̂, data)."""
        from idbench.regression import build, weighted_lstsq
        st, pr = self.st, self.problem
        t, X, g, a = data if data is not None else build(st, theta)
        sw = np.sqrt(a * self.stage_one()[g])
        A, rhs = X * sw[:, None], t * sw
        w = pr.prior_weight[st.psi_idx]
        keep = w > 0
        if keep.any():
            sq, mu = np.sqrt(w[keep]), pr.prior_mean[st.psi_idx][keep]
            P = np.zeros((keep.sum(), st.psi_idx.size))
            P[np.arange(keep.sum()), np.flatnonzero(keep)] = sq
            A, rhs = np.vstack([A, P]), np.concatenate([rhs, sq * mu])
        out = np.array(theta, dtype=float)
        if st.psi_idx.size:
            out[st.psi_idx] = weighted_lstsq(A, rhs)
        return out, (t, X, g, a)

    def residual_vector(self, theta, data=None):
        """√(α w) e and the prior rows of all parameters: J = ½‖·‖²."""
        from idbench.regression import build
        t, X, g, a = data if data is not None else build(self.st, theta)
        e = t - X @ np.asarray(theta)[self.st.psi_idx]
        prior = np.sqrt(self.problem.prior_weight) * (np.asarray(theta) - self.problem.prior_mean)
        return np.concatenate([np.sqrt(a * self.stage_one()[g]) * e, prior])

    def cost(self, theta, data=None):
        r = self.residual_vector(theta, data)
        return 0.5 * float(r @ r)

    def trial(self, x):
        return Point(np.asarray(x, dtype=float), self.cost(np.asarray(x, dtype=float)))

    def evaluate(self, x, curvature=True):
        """J(θ), ∇J(θ): exact in ψ (−XᵀWe + prior), central differences in φ and held."""
        from idbench.regression import build
        st, pr = self.st, self.problem
        theta = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        data = t, X, g, a = build(st, theta)
        e = t - X @ theta[st.psi_idx]
        J = self.cost(theta, data)
        grad = pr.prior_weight * (theta - pr.prior_mean)
        grad[st.psi_idx] += -X.T @ (a * self.stage_one()[g] * e)
        for i in st.nonlinear_idx:
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            grad[i] = (self.cost(up) - self.cost(dn)) / (2.0 * step)
        return Point(theta, J, grad)

    def information(self, theta):
        """M = ∂eᵀW∂e + Θ⁻¹ over ψ and φ at θ, w re-estimated from the residuals at θ
        (∂e/∂ψ = −X exactly; ∂e/∂φ by central differences); (M, their indices)."""
        from idbench.regression import build
        st, pr = self.st, self.problem
        t, X, g, a = build(st, theta)
        w = a / np.maximum(self.group_variances(t - X @ theta[st.psi_idx], g, a)[g], 1e-300)
        est = np.concatenate([st.psi_idx, st.phi_idx])
        Jac = np.zeros((t.size, est.size))
        Jac[:, :st.psi_idx.size] = -X
        for col, i in enumerate(st.phi_idx, start=st.psi_idx.size):
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            (tu, Xu, _, _), (td, Xd, _, _) = build(st, up), build(st, dn)
            Jac[:, col] = ((tu - Xu @ up[st.psi_idx]) - (td - Xd @ dn[st.psi_idx])) / (2 * step)
        M = Jac.T @ (w[:, None] * Jac) + np.diag(pr.prior_weight[est])
        return 0.5 * (M + M.T), est

    def initial_states(self, point):
        """x̂_0 of every maneuver (reconstructed; x̄_0 where not), kept by ``fit``."""
        return point.data or ()


class EquationError(Method):
    name = "equation-error"
    summary = ("equation error: least squares of measured state derivatives (next states) "
               "on states and inputs; start values, no optimizer")
    options = {
        "state_outputs": Option(str, "", "which output measures which state, "
                                "\"x1=z1,x2=z2\" (default: outputs whose H row has one nonzero)"),
        "unmeasured": Option(str, "simulate", "unmeasured input-driven states: simulate them "
                             "at the start values of their parameters (held), or refuse",
                             ("simulate", "error")),
        "smooth": Option(int, 0, "half-width h of a (2h+1)-point moving average applied to "
                         "both sides of the regressed equations"),
    }

    def objective(self, problem, options):
        return EquationErrorObjective(problem, options)

    def fit(self, problem, options):
        """One regression (variable projection over φ); the result by build_result."""
        from scipy.optimize import least_squares
        from idbench.regression import reconstruct, written_values
        obj = self.objective(problem, options)
        st, model, passes = obj.st, problem.model, problem.passes
        theta0, before = model.theta0.copy(), sum(passes.values())
        start = obj.evaluate(theta0)
        gradient_passes = sum(passes.values()) - before
        trace = [Iteration(0, start.cost, theta0.copy(), start.gradient)]
        message, converged = "linear least squares", True
        theta = theta0.copy()
        if st.phi_idx.size:
            def projected(phi):
                th = theta0.copy()
                th[st.phi_idx] = phi
                return obj.residual_vector(*obj.solve_psi(th))

            sol = least_squares(projected, theta0[st.phi_idx], jac="3-point", method="trf",
                                x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                                max_nfev=max(100, 50 * st.phi_idx.size))
            theta[st.phi_idx], converged = sol.x, bool(sol.success)
            message = (f"variable projection over the measurement parameters "
                       f"({', '.join(model.names[i] for i in st.phi_idx)}): {sol.message}")
        theta, _ = obj.solve_psi(theta)
        end = obj.evaluate(theta)
        trace.append(Iteration(1, end.cost, theta.copy(), end.gradient))
        M, est = obj.information(theta)
        crb = np.full(model.p, math.inf)
        crb[est], ok = crb_from_information(M)
        if not ok:
            message += "; information matrix not positive definite: CRB infinite"
        if st.held_idx.size:
            message += ("; held at start values (they enter only the equations of the "
                        "simulated unmeasured states " + ", ".join(model.states[j] for j in st.U)
                        + "): " + ", ".join(model.names[i] for i in st.held_idx))
        values = written_values(model, theta)
        end.data = tuple(np.where(np.isfinite(x[0]), x[0], problem.x0bar)
                         for x, _ in (reconstruct(st, man, values)
                                      for man in problem.dataset.maneuvers))
        return build_result(self, obj, Run(end, theta, converged, 1, trace, message,
                                           gradient_passes, crb, CRB_METHOD))
