"""Smoothing identification (the paper's §II, §IV; docs/methods.md §2, §9).

One backward-information-filter / forward-smoother pass per maneuver gives J* and, through
the envelope theorem (paper eq. 7), the gradient for every parameter at once.

* ``optimizer=newton`` (default): Newton steps with the Hessian of J* from the tangent
  pass (docs/methods.md §2, §9: the derivatives of the smoothed states for all p parameters
  through the same gains, one backward sweep with p right-hand sides; the model matrices'
  second derivatives added only at the answer; the Gauss–Newton / variable-projection
  matrix where the Hessian is indefinite), on the shared Gauss–Newton driver with step
  halving; the exact Hessian judges the answer; CRB = sqrt(diag(∇²J*⁻¹)) there.
* ``optimizer=bfgs``: the paper's rank-two (BFGS) quasi-Newton update from H_0 = I (eq. 10,
  App. B) on the shared quasi-Newton driver; CRB from the final BFGS matrix (eq. 36,
  ``crb=bfgs``: approximate) or from the exact Hessian (``crb=hessian``).

Passes: ``smoother`` += 1 per maneuver per evaluation; a Newton evaluation adds one
``tangent`` pass per maneuver; passes made for a CRB or H_0 count as ``*_hessian``.
"""
from dataclasses import replace

import numpy as np

from idbench.driver import (J_STAR_NO_NOISE, Objective, ObjectiveError, Point,
                            refuse_noise_parameters)
from idbench.method import Method, Option


def cost_and_gradient(problem, theta, steady=False, keep=None, kind="smoother"):
    """J_T(θ) = prior + Σ_j α_j J*_j and its gradient (eqs. 7, 37, 40): one smoothing pass
    per maneuver; the α-weighted G matrices are summed first, so a continuous-time model
    needs one Fréchet-adjoint call for all maneuvers and parameters."""
    from idbench.smoother import gradient_matrices, smooth
    model = problem.model
    J, grad = problem.prior_term(theta)
    try:
        system = model.system(theta)
        total = None
        for man, alpha in zip(problem.dataset.maneuvers, problem.dataset.weights):
            sm = smooth(system, man, problem.x0bar, problem.P0inv, steady=steady,
                        x0_known=problem.x0_known, workspace=problem.workspace)
            problem.passes[kind] += 1
            if keep is not None:
                keep.append(sm.x[0].copy())   # sm lives in the workspace: copy
            G = gradient_matrices(sm, man.u)
            J += alpha * sm.cost
            total = ({k: alpha * v for k, v in G.items()} if total is None else
                     {k: total[k] + alpha * v for k, v in G.items()})
        grad = grad + model.pull_back(theta, total)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return np.inf, None
    if not np.isfinite(J):
        return np.inf, None
    return J, grad


def newton_curvature(problem, theta, steady=False, gauss_newton=False):
    """(curvature, matrix) at θ for a Newton step: the tangent pass's exact columns without
    the model matrices' second derivatives (:func:`idbench.tangent.problem_hessian`,
    ``second=False``; with its Gauss–Newton columns in the same sweep where
    ``gauss_newton``), and as the matrix that Hessian where it is positive definite, else
    the Gauss–Newton matrix (from a second sweep with its p columns only where the first
    had none)."""
    from idbench.linalg import positive_definite
    from idbench.tangent import problem_hessian
    cv = problem_hessian(problem, theta, steady, gauss_newton=gauss_newton, second=False)
    matrix = cv.hessian
    if not positive_definite(matrix):
        if cv.gauss_newton is None:
            cv = replace(cv, gauss_newton=gauss_newton_matrix(problem, theta, steady))
        matrix = cv.gauss_newton
    return cv, matrix


def gauss_newton_matrix(problem, theta, steady=False):
    """The Gauss–Newton (variable-projection) matrix of J_T from the tangent pass (its p
    Gauss–Newton columns only; docs/methods.md §9): positive semi-definite at any θ."""
    from idbench.tangent import problem_hessian
    return problem_hessian(problem, theta, steady, second=False, exact=False).gauss_newton


class SmoothingObjective(Objective):
    """J_T(θ) and its envelope-theorem gradient; x̂_0 of every maneuver kept with the point;
    with Newton steps also the exact Hessian (tangent pass) as the curvature."""
    cost_floor = 0.0          # J_T is a sum of squares: Polyak's first step
    has_hessian = True
    hessian_label = "exact Hessian of J* (tangent pass)"
    curvature_label = "exact Hessian of J* (tangent pass)"
    final_steps = True        # the exact Hessian: a step with it where the in-loop test passed

    def __init__(self, problem, options):
        super().__init__(problem, options)
        refuse_noise_parameters(problem, "smoothing-id", J_STAR_NO_NOISE)
        self.steady = options["steady_state"]
        newton = options.get("optimizer", "newton") == "newton"
        self.driver = "gauss-newton" if newton else "quasi-newton"
        self.curvature = "hessian" if newton else "none"
        self._gauss_newton = None     # (θ as bytes, J_redᵀJ_red there): the latest sweep's

    def trial(self, x):
        x = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        x0s = []
        J, g = cost_and_gradient(self.problem, x, self.steady, keep=x0s)
        if g is None:
            raise ObjectiveError("smoother cannot be computed")
        return Point(x, J, g, data=tuple(x0s))

    def evaluate(self, x, curvature=True):
        """Newton's curvature: the tangent problems' Hessian — without the model matrices'
        second derivatives (in continuous time the ZOH's, block Fréchet derivatives of all
        parameters in one batch: a sixth of a Hessian's cost on BO-105, 11 of 63 ms, and
        0.15 % of its norm), which
        :meth:`final_curvature` adds once at the answer — or, where that is not positive
        definite, the Gauss–Newton matrix (a second sweep with its p columns only). Where
        the driver expects the run to end here (``answer_likely``) the sweep carries the
        Gauss–Newton columns too, for :meth:`identifiability`."""
        if self.curvature == "none" or not curvature:
            return self.trial(x)
        x = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        cv, matrix = newton_curvature(self.problem, x, self.steady, self.answer_likely)
        self._keep(x, cv)
        return Point(x, cv.cost, cv.grad, matrix, data=cv.initial_states + ((cv.hessian, cv.G),))

    def _keep(self, x, cv):
        if cv.gauss_newton is not None:
            self._gauss_newton = (x.tobytes(), cv.gauss_newton)

    def hessian_guess(self, x):
        """H_0's curvature (``initial_hessian=tangent``): the Gauss–Newton matrix of J*."""
        return gauss_newton_matrix(self.problem, np.asarray(x, dtype=float), self.steady)

    def hessian(self, x):
        """The exact Hessian of J_T, its Gauss–Newton columns in the same sweep (kept for
        :meth:`identifiability`: the quasi-Newton driver judges where it asks for this)."""
        from idbench.tangent import problem_hessian
        x = np.asarray(x, dtype=float)
        cv = problem_hessian(self.problem, x, self.steady)
        self._keep(x, cv)
        return cv.hessian

    def identifiability(self, point):
        """J_redᵀJ_red at the answer, the variable-projection Gauss–Newton matrix
        (docs/methods.md §9): ½dθᵀJ_redᵀJ_red dθ is the least change of the residuals
        ‖A(θ)s − b(θ)‖ to first order along dθ, the smoothed s free, so it is singular
        exactly along directions the residuals do not see — where the exact Hessian,
        off the exact optimum, has J*'s gradient term instead. From the sweep that gave
        the curvature there when it carried those columns, else one more pass."""
        x = np.asarray(point.x, dtype=float)
        if self._gauss_newton is not None and self._gauss_newton[0] == x.tobytes():
            return self._gauss_newton[1]
        return gauss_newton_matrix(self.problem, x, self.steady)

    def final_curvature(self, point):
        """The exact Hessian judges the answer: the point's, completed by the second
        derivatives of the model matrices."""
        from idbench.tangent import add_second_term
        hess, G = point.data[-1]
        return add_second_term(self.problem.model, point.x[:self.p], hess, G)

    def initial_states(self, point):
        return point.data[:len(self.problem.dataset.maneuvers)]


class SmoothingIdentification(Method):
    name = "smoothing-id"
    summary = ("smoothing identification: one smoother pass gives all gradients; Newton "
               "steps from the tangent pass, or the paper's BFGS")
    driver = "quasi-newton"
    options = {
        "steady_state": Option(bool, False, "freeze the smoother's gains once the backward "
                               "Riccati recursion has converged (exact to 1e-13)"),
        "optimizer": Option(str, "newton", "Newton steps with the exact Hessian (tangent "
                            "pass) or the paper's rank-two BFGS update", ("newton", "bfgs")),
        "crb": Option(str, "hessian", "Cramér–Rao bound from the exact Hessian (tangent pass) "
                      "or from the final BFGS matrix (paper eq. 36; approximate, BFGS only)",
                      ("hessian", "bfgs")),
        "initial_hessian": Option(str, "identity", "H_0 of the rank-two update: the identity "
                                  "(the paper), the inverse of the exact Hessian at the start "
                                  "(its diagonal where indefinite), or tangent: the inverse "
                                  "Gauss–Newton matrix of J* at the start (tangent pass)",
                                  ("identity", "differences", "tangent")),
    }

    def objective(self, problem, options):
        return SmoothingObjective(problem, options)
