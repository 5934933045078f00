"""TEMPLATE — copy this file to a folder on IDBENCH_METHODS (or into your own package with an
entry point, or run it as ``--method path/to/my_method.py``) and edit it. See docs/plugins.md.

Discovery skips files whose name starts with "template_" or "_", so this file is never
listed; it is still a complete, working method — the smoother's concentrated cost J* of
docs/methods.md §2 on the shared quasi-Newton driver — so that a copy runs before you change
anything. ``template_gauss_newton.py`` is the same for a Gauss–Newton method.

Write the maths in this docstring: the cost, the gradient, the curvature (if any), with the
equations (docs/methods.md, the paper, a textbook) — and how passes are counted.

    J_T(θ) = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j J*_j(θ)        (docs/methods.md §2)
    ∇J_T  from one smoother pass per maneuver (paper eq. 7)
    driver "quasi-newton": BFGS from H_0 = I (paper eq. 10, B4); CRB from the Hessian by
    central differences of ∇J_T (crb=hessian, the default: the same Hessian the optimality
    test of stop=optimal computes anyway) or from the final BFGS matrix (crb=bfgs, eq. 36;
    approximate)

Pass counting: ``smoother`` += 1 per maneuver per evaluation (cost and gradient together).
"""
from __future__ import annotations

import numpy as np

# Import only from the idbench package (and your own dependencies). Never import another
# method file: methods are loaded by path under private module names.
from idbench.driver import Objective, ObjectiveError, Point
from idbench.errors import InputError  # noqa: F401  (raise it for inputs you cannot handle)
from idbench.method import Method, Option


class TemplateObjective(Objective):
    """The cost on the driver's vector x (here x = θ: no ``extra_names``) and its gradient.

    ``self.problem`` holds everything θ-independent: the model, the dataset (maneuvers and
    their weights α_j), x̄_0, P_0⁻¹ (None = diffuse), x0_known, the θ prior, ``passes``.
    """
    cost_floor = 0.0      # a known lower bound of J (a sum of squares): the first step's size
    curvature = "none"    # the quasi-Newton driver needs no curvature

    def trial(self, x):
        """The cost alone, for the driver's step control. Here the gradient costs nothing
        more than the cost, so a trial is a full evaluation."""
        return self.evaluate(x)

    def evaluate(self, x, curvature=True):
        """Cost and gradient at x (a vector, or a Point from ``trial`` whose ``data`` you may
        reuse). Raise ObjectiveError where the cost cannot be computed (never return inf)."""
        from idbench.smoother import gradient_matrices, smooth  # here: `idbench list` stays light
        x = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        problem, model = self.problem, self.problem.model
        J, grad = problem.prior_term(x)
        try:
            system = model.system(x)          # discrete Φ, Γu, Γw, H, D, Q, R at θ
            G_total, x0s = None, []
            for man, alpha in zip(problem.dataset.maneuvers, problem.dataset.weights):
                sm = smooth(system, man, problem.x0bar, problem.P0inv,
                            x0_known=problem.x0_known)
                problem.passes["smoother"] += 1   # count every pass through the data, by kind
                x0s.append(sm.x[0])
                G = gradient_matrices(sm, man.u)
                J += alpha * sm.cost
                G_total = ({k: alpha * v for k, v in G.items()} if G_total is None else
                           {k: G_total[k] + alpha * v for k, v in G.items()})
            grad = grad + model.pull_back(x, G_total)   # ∂J/∂θ_i = Σ_X ⟨G_X, ∂X/∂θ_i⟩
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            raise ObjectiveError(f"smoother cannot be computed: {exc}") from None
        if not np.isfinite(J):
            raise ObjectiveError("cost not finite")
        return Point(x, float(J), grad, data=tuple(x0s))   # data: private to the objective

    def initial_states(self, point):
        """One x̂_0 per maneuver at the answer (kept with the point: no extra pass)."""
        return point.data


class TemplateMethod(Method):
    # The name users pass to --method; unique among all methods. Lower case, dashes.
    name = "template"
    # One line for `idbench list`.
    summary = "template: smoother cost J*, quasi-Newton driver (copy me)"
    # Python modules this method needs beyond idbench's own dependencies. If one is not
    # installed, the method is listed as unavailable (with the reason) instead of crashing.
    requires = ()
    # The shared driver that runs the objective: "quasi-newton" or "gauss-newton".
    driver = "quasi-newton"
    # Declared options (max_iter and tol are always there). Users pass --option KEY=VALUE;
    # the quasi-Newton driver reads "crb" and "initial_hessian" when they are declared.
    options = {
        "crb": Option(str, "hessian", "CRB from the Hessian by central differences of the "
                      "exact gradient or from the final BFGS matrix (approximate)",
                      ("hessian", "bfgs")),
    }

    def objective(self, problem, options):
        """The objective for one fit (or one ``evaluate``): ``fit`` and ``evaluate`` are
        inherited. Check the model here and raise InputError for what you cannot handle."""
        return TemplateObjective(problem, options)
