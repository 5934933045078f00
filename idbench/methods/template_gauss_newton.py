"""TEMPLATE — a Gauss–Newton method in the objective contract (docs/plugins.md): a toy
output-error method. Copy it to a folder on IDBENCH_METHODS (or run it as ``--method
path/to/file.py``) and edit it; discovery skips "template_" files, so this one is never
listed. (The shipped ``output-error`` is the full method, with numba kernels.)

Model (docs/methods.md §1) without process noise, x_0 = x̄_0:

    x_{k+1} = Φ x_k + Γu u_k,   ŷ_k = H x_k + D u_k,   ν_k = z_k − ŷ_k
    J(θ) = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j ½ Σ_k ν_kᵀ R̃_k ν_k

with R̃_k = R_s⁻¹ of the channels present at sample k, embedded (zeros elsewhere).
Sensitivities (analytic, exact ∂Φ, ∂Γu, ∂H, ∂D from ``model.system(θ, jacobians=True)``):

    ∂x_{k+1} = Φ ∂x_k + ∂Φ x_k + ∂Γu u_k,   ∂x_0 = 0,   ∂ŷ_k = H ∂x_k + ∂H x_k + ∂D u_k
    ∇J = −Σ ∂ŷᵀR̃ν + Θ⁻¹(θ−θ_0),   M = Σ ∂ŷᵀR̃∂ŷ + Θ⁻¹   (Gauss–Newton information JᵀR⁻¹J)

``driver = "gauss-newton"``: the shared driver steps θ ← θ − αM⁻¹∇J inside the bounds, halves
α while J does not fall, stops by the paper's rule and reports CRB = sqrt(diag(M⁻¹)).

Passes: ``simulation`` += 1 per maneuver per cost (every trial point), ``sensitivity`` += p
per maneuver per gradient (the states of the trial point are reused).
"""
from __future__ import annotations

import numpy as np

from idbench.driver import Objective, ObjectiveError, Point, refuse_noise_parameters
from idbench.errors import InputError
from idbench.method import Method

FAILURES = (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError)


class OutputErrorObjective(Objective):
    curvature = "gauss-newton"               # evaluate() returns M as Point.curvature
    curvature_label = "Gauss–Newton information JᵀR⁻¹J"
    cost_floor = 0.0

    def __init__(self, problem, options):
        from idbench.smoother import pattern_matrices  # here: `idbench list` stays light
        super().__init__(problem, options)
        model = problem.model
        refuse_noise_parameters(problem, "output error", "it weights by the model's fixed R")
        used = set().union(*[ex.names for key, mat in model.matrices.items()
                             if key not in ("Gamma_w", "B_w") for _, _, ex in mat.entries])
        for name in set(model.names) - used:    # refuse what the method cannot handle
            raise InputError(model.source, f"parameters.{name}", "enters only the process "
                             "noise: output error has no information on it")
        self.W = []                          # R̃_k per sample of every maneuver, (N, m, m)
        for man in problem.dataset.maneuvers:
            pat, masks = man.patterns
            Rt = pattern_matrices(np.zeros((man.z.shape[1], model.n)), model.R, masks)[2]
            self.W.append(np.where((pat >= 0)[:, None, None], Rt[np.maximum(pat, 0)], 0.0))

    def trial(self, x):
        """J at x from one simulation per maneuver; the states are kept for evaluate()."""
        problem, theta = self.problem, np.asarray(x, dtype=float)
        try:
            with np.errstate(over="ignore", invalid="ignore"):    # not finite: checked below
                s = problem.model.system(theta)
                J, data = problem.prior_term(theta)[0], []
                for man, alpha, W in zip(problem.dataset.maneuvers, problem.dataset.weights,
                                         self.W):
                    xs, x_k = np.empty((man.N, s.Phi.shape[0])), problem.x0bar.copy()
                    for k in range(man.N):
                        xs[k] = x_k
                        x_k = s.Phi @ x_k + s.Gamma_u @ man.u[k]
                    problem.passes["simulation"] += 1
                    e = man.z - xs @ s.H.T - man.u @ s.D.T      # ν_k (0 × R̃ where missing)
                    J += alpha * 0.5 * float(np.einsum("ki,kij,kj->", e, W, e))
                    data.append((xs, e))
        except FAILURES as exc:
            raise ObjectiveError(f"simulation cannot be computed: {exc}") from None
        if not np.isfinite(J):
            raise ObjectiveError("cost not finite")
        return Point(theta, J, data=data)

    def evaluate(self, x, curvature=True):
        """Cost, gradient and the Gauss–Newton information at x (a vector or a trial Point)."""
        point = x if isinstance(x, Point) else self.trial(x)
        problem, theta = self.problem, point.x
        s, jac = problem.model.system(theta, jacobians=True)
        g, M = problem.prior_term(theta)[1], np.diag(problem.prior_weight).astype(float)
        n = s.Phi.shape[0]
        for man, alpha, W, (xs, e) in zip(problem.dataset.maneuvers, problem.dataset.weights,
                                          self.W, point.data):
            dxs, dx = np.empty((man.N, self.p, n)), np.zeros((self.p, n))
            for k in range(man.N):
                dxs[k] = dx
                dx = dx @ s.Phi.T + jac["Phi"] @ xs[k] + jac["Gamma_u"] @ man.u[k]
            problem.passes["sensitivity"] += self.p
            dy = (dxs @ s.H.T + np.einsum("pij,kj->kpi", jac["H"], xs)
                  + np.einsum("pij,kj->kpi", jac["D"], man.u))         # ∂ŷ_k, (N, p, m)
            g = g - alpha * np.einsum("kpi,kij,kj->p", dy, W, e)
            M = M + alpha * np.einsum("kpi,kij,kqj->pq", dy, W, dy)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(M))):
            raise ObjectiveError("sensitivities not finite")
        return Point(theta, point.cost, g, 0.5 * (M + M.T), data=point.data)

    def initial_states(self, point):
        return tuple(np.array(self.problem.x0bar, dtype=float) for _ in point.data)


class TemplateGaussNewton(Method):
    name = "template-gauss-newton"
    summary = "template: toy output error, analytic sensitivities, Gauss–Newton driver (copy me)"
    driver = "gauss-newton"
    options = {}

    def objective(self, problem, options):
        return OutputErrorObjective(problem, options)
