"""Smoothing identification (the paper's §II, §IV; MATH §2).

One backward-information-filter / forward-smoother pass per maneuver gives J* and, through
the envelope theorem (paper eq. 7), the gradient for every parameter at once; θ is updated
by the rank-two (BFGS) quasi-Newton method from H_0 = I (eq. 10, App. B) — the shared
driver ``quasi-newton`` (idbench.driver), which also gives the CRB: the final BFGS matrix
(eq. 36) or, with ``crb=hessian``, the Hessian by central differences of this gradient.
"""
import numpy as np

from idbench.driver import Objective, ObjectiveError, Point, refuse_noise_parameters
from idbench.method import Method, Option
from idbench.smoother import gradient_matrices, smooth


def cost_and_gradient(problem, theta, steady=False, keep=None, kind="smoother"):
    """J_T(θ) = prior + Σ_j α_j J*_j and its gradient (eqs. 7, 37, 40): one smoothing pass
    per maneuver; the α-weighted G matrices are summed first, so a continuous-time model
    needs one Fréchet-adjoint call for all maneuvers and parameters."""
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


NO_MINIMUM_IN_NOISE = ("J* has no minimum in the noise covariances (J* → 0 as Q → ∞); use "
                      "smoothing-ml or filter-error-ml, which maximize the likelihood")


class SmoothingObjective(Objective):
    """J_T(θ) and its envelope-theorem gradient; x̂_0 of every maneuver kept with the point."""
    cost_floor = 0.0          # J_T is a sum of squares: Polyak's first step

    def __init__(self, problem, options):
        super().__init__(problem, options)
        refuse_noise_parameters(problem, "smoothing-id", NO_MINIMUM_IN_NOISE)
        self.steady = options["steady_state"]

    def evaluate(self, x, curvature=True):
        x = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        x0s = []
        J, g = cost_and_gradient(self.problem, x, self.steady, keep=x0s)
        if g is None:
            raise ObjectiveError("smoother cannot be computed")
        return Point(x, J, g, data=tuple(x0s))

    trial = evaluate

    def initial_states(self, point):
        return point.data


class SmoothingIdentification(Method):
    name = "smoothing-id"
    summary = "smoothing identification: one smoother pass gives all gradients; BFGS (paper)"
    driver = "quasi-newton"
    options = {
        "steady_state": Option(bool, False, "use the steady-state smoother (S∞ from the DARE)"),
        "crb": Option(str, "bfgs", "Cramér–Rao bound from the final BFGS matrix (paper eq. 36) "
                      "or from the Hessian by central differences of the exact gradient",
                      ("bfgs", "hessian")),
        "initial_hessian": Option(str, "identity", "H_0 of the rank-two update: the identity "
                                  "(the paper) or the inverse of the Hessian by central "
                                  "differences of the exact gradient at the start (2p passes; "
                                  "far fewer iterations when p is large)",
                                  ("identity", "differences")),
    }

    def objective(self, problem, options):
        return SmoothingObjective(problem, options)
