"""TEMPLATE — copy this file to methods/my_method.py (or to a folder on IDBENCH_METHODS, or
into your own package with an entry point) and edit it. See docs/plugins.md.

Discovery skips files whose name starts with "template_" or "_", so this file is never
listed; it is still a complete, working method (it runs the shared smoother's concentrated
cost J* of MATH §2 with the quasi-Newton optimizer) so that a copy runs before you change
anything.

Write the maths in this docstring: the cost, the gradient, the update, the CRB, with the
equations (MATH.md, the paper, a textbook) — and how passes are counted.

    J_T(θ) = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j J*_j(θ)        (MATH §2)
    ∇J_T  from one smoother pass per maneuver (paper eq. 7)
    update: BFGS (paper eq. 10, B4); CRB: sqrt(diag(H)) of the final BFGS matrix (eq. 36)

Pass counting: ``smoother`` += 1 per maneuver per cost-and-gradient evaluation.
"""
from __future__ import annotations

import math

import numpy as np

# Import only from the idbench package (and your own dependencies). Never import another
# method file: methods are loaded by path under private module names.
from idbench.errors import InputError  # noqa: F401  (raise it for inputs you cannot handle)
from idbench.method import Method, Option
from idbench.optimize import quasi_newton
from idbench.result import FitResult
from idbench.smoother import gradient_matrices, smooth


def cost_and_gradient(problem, theta):
    """(J_T(θ), ∇J_T(θ)); (inf, None) where the model cannot be evaluated.

    The Problem holds everything θ-independent: the model, the dataset (maneuvers and
    their weights α_j), x̄_0, P_0⁻¹ (None = diffuse), x0_known, the θ prior.
    """
    model = problem.model
    J, grad = problem.prior_term(theta)
    try:
        system = model.system(theta)          # discrete Φ, Γu, Γw, H, D, Q, R at θ
        G_total = None
        for man, alpha in zip(problem.dataset.maneuvers, problem.dataset.weights):
            sm = smooth(system, man, problem.x0bar, problem.P0inv, x0_known=problem.x0_known)
            problem.passes["smoother"] += 1   # count every pass through the data, by kind
            G = gradient_matrices(sm, man.u)
            J += alpha * sm.cost
            G_total = ({k: alpha * v for k, v in G.items()} if G_total is None else
                       {k: G_total[k] + alpha * v for k, v in G.items()})
        grad = grad + model.pull_back(theta, G_total)   # ∂J/∂θ_i = Σ_X ⟨G_X, ∂X/∂θ_i⟩
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return math.inf, None
    return (J, grad) if math.isfinite(J) else (math.inf, None)


class TemplateMethod(Method):
    # The name users pass to --method; unique among all methods. Lower case, dashes.
    name = "template"
    # One line for `idbench list`.
    summary = "template: smoother cost J*, quasi-Newton (copy me)"
    # Python modules this method needs beyond idbench's own dependencies. If one is not
    # installed, the method is listed as unavailable (with the reason) instead of crashing.
    requires = ()
    # Declared options (COMMON_OPTIONS max_iter and tol are always there). Users pass
    # --option KEY=VALUE; parse_options converts and validates them.
    options = {
        "scale_h0": Option(bool, True, "rescale H_0 = I after the first step (N&W eq. 6.20)"),
    }

    def evaluate(self, problem, theta, options):
        """ONE cost-and-gradient evaluation at θ — what the benchmark times as "a gradient".
        Return (J, ∇J) with ∇J of the same length as θ; (inf, None) if J cannot be computed.
        """
        return cost_and_gradient(problem, np.asarray(theta, dtype=float))

    def fit(self, problem, options):
        """The whole identification from problem.model.theta0. Never time yourself, never
        write files, never print: return everything in the FitResult."""
        model = problem.model
        run = quasi_newton(lambda th: cost_and_gradient(problem, th), model.theta0,
                           options["max_iter"], options["tol"], bounds=problem.bounds(),
                           scale_h0=options["scale_h0"])
        # Initial states: one x̂_0 per maneuver at the estimate (here: one more pass each).
        system = model.system(run.theta)
        x0s = []
        for man in problem.dataset.maneuvers:
            x0s.append(smooth(system, man, problem.x0bar, problem.P0inv,
                              x0_known=problem.x0_known).x[0])
            problem.passes["smoother"] += 1
        return FitResult(
            method=self.name,
            names=model.names,                       # parameter names, model order
            estimates=run.theta,                     # θ̂ (p,), finite when converged
            crb=np.sqrt(np.clip(np.diag(run.inverse_hessian), 0, None)),  # (p,), inf if unknown
            cost=run.cost,                           # J at θ̂
            converged=run.converged,
            iterations=run.iterations,
            trace=tuple(run.trace),                  # Iteration(0, J(θ_0), θ_0, ∇J(θ_0)), ...
            passes=dict(problem.passes),             # counted passes by kind
            gradient_passes=len(problem.dataset.maneuvers),  # passes one evaluate() makes
            initial_states=tuple(x0s),
            message=run.message,                     # why it stopped
            options=dict(options),
        )
