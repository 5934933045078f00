"""Smoothing identification (the paper's §II, §IV; MATH §2).

One backward-information-filter / forward-smoother pass per maneuver gives J* and, through
the envelope theorem (paper eq. 7), the gradient for every parameter at once; θ is updated
by the rank-two (BFGS) quasi-Newton method from H_0 = I (eq. 10, App. B).
"""
import numpy as np

from idbench.method import Method, Option
from idbench.optimize import (crb_from_information, hessian_by_differences,
                              inverse_hessian_guess, quasi_newton)
from idbench.result import FitResult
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
                        x0_known=problem.x0_known)
            problem.passes[kind] += 1
            if keep is not None:
                keep.append(sm.x[0])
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


class SmoothingIdentification(Method):
    name = "smoothing-id"
    summary = "smoothing identification: one smoother pass gives all gradients; BFGS (paper)"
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

    def evaluate(self, problem, theta, options):
        return cost_and_gradient(problem, np.asarray(theta, float), options["steady_state"])

    def fit(self, problem, options):
        steady = options["steady_state"]
        last = {}

        def evaluate(theta):  # keeps the smoothed x̂_0 of the latest point: no extra pass
            x0s = []
            out = cost_and_gradient(problem, theta, steady, keep=x0s)
            if len(last) > 32:
                last.pop(next(iter(last)))
            last[theta.tobytes()] = x0s
            return out

        H0 = None
        if options["initial_hessian"] == "differences":
            H0 = inverse_hessian_guess(hessian_by_differences(
                lambda th: _gradient_or_nan(problem, th, steady), problem.model.theta0))
        run = quasi_newton(evaluate, problem.model.theta0, options["max_iter"], options["tol"],
                           bounds=problem.bounds(), H0=H0, cost_floor=0.0)
        x0s = last.get(run.theta.tobytes())
        if x0s is None:
            x0s = []
            cost_and_gradient(problem, run.theta, steady, keep=x0s)
        message = run.message
        if options["crb"] == "bfgs" and run.updates == 0 and H0 is None:
            crb = np.full(run.theta.size, np.inf)   # H is still the identity: no bound
            message += "; no rank-two update was made: CRB unknown (use crb=hessian)"
        elif options["crb"] == "bfgs":
            crb = np.sqrt(np.clip(np.diag(run.inverse_hessian), 0, None))
            if run.updates < run.theta.size and H0 is None:
                message += (f"; BFGS matrix from {run.updates} updates for "
                            f"{run.theta.size} parameters: CRB rough (crb=hessian is exact)")
        else:
            hess = hessian_by_differences(
                lambda th: _gradient_or_nan(problem, th, steady), run.theta)
            crb, ok = crb_from_information(hess)
            if not ok:
                message += "; Hessian not positive definite: CRB infinite"
        return FitResult(method=self.name, names=problem.model.names, estimates=run.theta,
                         crb=crb, cost=run.cost, converged=run.converged,
                         iterations=run.iterations, trace=tuple(run.trace),
                         passes=dict(problem.passes),
                         gradient_passes=len(problem.dataset.maneuvers),
                         initial_states=tuple(x0s), message=message, options=dict(options))


def _gradient_or_nan(problem, theta, steady):
    """The gradient for a finite-difference Hessian (passes counted as smoother_hessian)."""
    _, g = cost_and_gradient(problem, theta, steady, kind="smoother_hessian")
    return g if g is not None else np.full(theta.size, np.nan)
