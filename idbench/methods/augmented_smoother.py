"""Augmented-state nonlinear smoother (SMACK-like; the paper's §III, eqs. 30–35;
docs/methods.md §4).

The parameters become states, y = [x; θ]:

    y_{k+1} = [Φ(θ)x_k + Γu(θ)u_k + Γw(θ)w_k; θ],    z_k = H(θ)x_k + D(θ)u_k + v_k,

prior y_0 ~ N([x̄_0; θ_0], blockdiag(P_0, Θ)) in information form (zero blocks allowed). The
cost is the J of docs/methods.md §2 in all its variables (θ, each maneuver's x_0, w): the
same θ as smoothing identification. Gauss–Newton on it is the shared ``gauss-newton``
driver on :class:`AugmentedObjective`, whose points carry the trajectory (θ, x_0, w, x).
Each iteration linearizes about the trajectory (eq. 35 with the exact ∂X/∂θ:
F = [[Φ, ∂Φ/∂θ x + ∂Γu/∂θ u + ∂Γw/∂θ w], [0, I]], G = [Γw; 0], H_y = [H, ∂H/∂θ x + ∂D/∂θ u]),
solves that time-varying problem in full variables with the shared information smoother of
dimension n+p (θ̂ from Mθ̂ = b inside the bounds, then x̂_0, ŵ), and ``step`` moves (θ, x_0,
w) by α towards (θ̂, x̂_0, ŵ), α halved while J of the re-propagated nonlinear trajectory
(``merit``) rises (ties accepted). It stops on J*(θ) (``cost``) of successive iterates;
when no step lowers J, it has converged if J_lin agrees with J (predicted J − J_lin).

At fixed θ̄ the linearized problem is the linear smoothing problem, so its minimum over
x_0, w is J*(θ̄); it is a quadratic in θ with Hessian M and minimum J_lin at θ̂, so

    J*(θ̄) = J_lin + eᵀ(Mθ̂ − b) + ½eᵀMe,   e = θ̄ − θ̂   (Mθ̂ − b = 0 without active bounds).

The trace holds J*(θ_i) and Mθ_i − b (∇J*(θ_i) once the trajectory is the smoothed one).
Maneuvers sharing θ: the backward pass of maneuver j leaves (S_{0|0}, y_{0|0})_j on
(x_0j, θ); with A_j = S_xx + P_0⁻¹ (Cholesky) and ȳ_x = y_x + P_0⁻¹x̄_0,

    M = Θ⁻¹ + Σ_j α_j (S_θθ − S_θx A_j⁻¹ S_xθ),   b = Θ⁻¹θ_0 + Σ_j α_j (y_θ − S_θx A_j⁻¹ ȳ_x),
    x̂_0j = A_j⁻¹(ȳ_x − S_xθ θ̂),

the forward passes run from (x̂_0j, θ̂); CRB = sqrt(diag(M⁻¹)) at the final iterate.
``start``, ``evaluate`` and the passes (``augmented_smoother``, ``propagation`` by
idbench.kernels.propagate_cost, ``smoother``) as docs/methods.md §4 says. A parameter in Q
or R is refused: J* has no minimum in the noise covariances.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from idbench.driver import (J_STAR_NO_NOISE, Objective, ObjectiveError, Point,
                            active_set_direction,
                            refuse_noise_parameters)
from idbench.errors import InputError
from idbench.linalg import spd_solve, sym
from idbench.method import Method, Option

JACOBIANS = ("Phi", "Gamma_u", "Gamma_w", "H", "D")   # the ∂X/∂θ the linearization needs

@dataclass
class _Trajectory:
    """θ and, per maneuver, x_0, w and the propagated x; ``cost``: J (nonlinear, priors in)."""
    theta: np.ndarray
    x0: list
    w: list
    x: list
    cost: float


@dataclass
class _Solution:
    """One linearize-and-smooth pass (all maneuvers) about a trajectory at θ̄."""
    theta_hat: np.ndarray
    x0_hat: list
    w_hat: list
    J_lin: float         # minimum of the linearized cost
    x0_star: list        # smoothed x̂_0 at θ̄ (x_0 minimizing J at fixed θ̄)


class AugmentedObjective(Objective):
    """J*(θ) (``cost``), the Gauss–Newton gradient Mθ − b and θ information M of one
    linearize-and-smooth pass about the trajectory in ``Point.data`` = (trajectory,
    solution); the step control compares the trajectory's nonlinear J (``merit``). Trial
    points come from ``step`` (the trajectory moved), not from θ alone."""
    curvature = "gauss-newton"
    curvature_label = "Gauss–Newton θ information of the augmented smoother"
    accept_ties = True

    def __init__(self, problem, options):
        from idbench.smoother import pattern_matrices
        super().__init__(problem, options)
        refuse_noise_parameters(problem, "augmented-smoother", J_STAR_NO_NOISE)
        self.model = model = problem.model
        self.mans, self.alphas = problem.dataset.maneuvers, list(problem.dataset.weights)
        self.Rts = [pattern_matrices(np.zeros((man.z.shape[1], model.n)), model.R,
                                     man.patterns[1])[2] for man in self.mans]   # R̃ per pattern
        q = len(model.noises)
        self.Qinv = spd_solve(model.Q, np.eye(q)) if q else np.zeros((0, 0))

    def x_prior(self, x0):
        """½(x_0 − x̄_0)ᵀP_0⁻¹(x_0 − x̄_0) (0 for a diffuse or known x_0: P0inv is None)."""
        P0inv, e = self.problem.P0inv, x0 - self.problem.x0bar
        return 0.0 if P0inv is None else 0.5 * float(e @ P0inv @ e)

    def propagate(self, theta, x0s, ws):
        """Every maneuver propagated at θ from x_0j with w_j; J of the trajectory
        (docs/methods.md §2)."""
        from idbench.kernels import propagate_cost
        s = self.model.system(theta)
        J = self.problem.prior_term(theta)[0]
        xs = []
        for man, Rt, a, x0, w in zip(self.mans, self.Rts, self.alphas, x0s, ws):
            x = np.empty((man.N, self.model.n))
            c = propagate_cost(s.Phi, s.Gamma_u, s.Gamma_w, s.H, s.D, self.Qinv, Rt,
                               man.patterns[0], man.u, man.z, np.asarray(x0, float),
                               np.ascontiguousarray(w, dtype=float), x)
            self.problem.passes["propagation"] += 1
            xs.append(x)
            J += a * (float(c) + self.x_prior(x0))
        if not math.isfinite(J):
            raise ObjectiveError("trajectory cost not finite")
        return _Trajectory(np.array(theta, float), list(x0s), list(ws), xs, float(J))

    def start_trajectory(self, theta, how):
        """Smoothing-id's smoothed trajectory at θ, or the open loop from x̄_0 with w = 0."""
        from idbench.smoother import smooth
        pr = self.problem
        if how == "smoothed":
            system, sms = self.model.system(theta), []
            for man in pr.dataset.maneuvers:
                sms.append(smooth(system, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known))
                pr.passes["smoother"] += 1
            return self.propagate(theta, [sm.x[0].copy() for sm in sms],
                                  [sm.w.copy() for sm in sms])
        q = len(self.model.noises)
        return self.propagate(theta, [np.array(pr.x0bar, float) for _ in self.mans],
                              [np.zeros((max(man.N - 1, 0), q)) for man in self.mans])

    def _linearize(self, system, jac, theta, j, x, w):
        """LTV system of dimension n+p about (x, w, θ) of maneuver j in full variables: Φ(k),
        [Γw; 0], the affine term as input with Γu = [I; 0], H(k), z̃_k = z_k − D u_k + H_θ(k)θ,
        per-sample W, L (idbench.kernels.augmented_linearization) and pattern (k, or −1)."""
        from idbench.kernels import augmented_linearization
        man, Rt, (n, p) = self.mans[j], self.Rts[j], (self.model.n, self.model.p)
        N, m, pat = man.N, man.z.shape[1], man.patterns[0]
        Phis = np.zeros((max(N - 1, 1), n + p, n + p))
        Phis[:, :n, :n], Phis[:, n:, n:] = system.Phi, np.eye(p)
        Hs, ua, zt = np.zeros((N, m, n + p)), np.zeros((N, n)), np.empty((N, m))
        Hs[:, :, :n] = system.H
        L, W = np.empty((N, n + p, m)), np.empty((N, n + p, n + p))
        augmented_linearization(system.Gamma_u, system.D, *(jac[k] for k in JACOBIANS), theta,
                                x, man.u, w, man.z, man.mask, Rt, pat, Phis, ua, Hs, zt, L, W)
        return dict(Phis=Phis, Gu=np.ascontiguousarray(np.vstack([np.eye(n), np.zeros((p, n))])),
                    Gw=np.ascontiguousarray(np.vstack([system.Gamma_w, np.zeros((p, w.shape[1]))])),
                    Hs=Hs, D=np.zeros((m, n)), u=ua, z=zt, W=W, L=L, Rt=Rt,
                    pat=np.where(pat >= 0, np.arange(N), -1).astype(np.int64))

    def smooth_pass(self, traj):
        """One linearize-and-smooth pass per maneuver, combined at k = 0 (module docstring)."""
        from idbench.smoother import backward_pass, forward_pass
        pr, model, n, theta = self.problem, self.model, self.model.n, traj.theta
        system, jac = model.system(theta, jacobians=True)
        M = np.diag(pr.prior_weight).astype(float)
        b = pr.prior_weight * pr.prior_mean
        kept = []
        for j, (a, x, w) in enumerate(zip(self.alphas, traj.x, traj.w)):
            lin = self._linearize(system, jac, theta, j, x, w)
            bp = backward_pass(Phis=lin["Phis"], Gu=lin["Gu"], Gw=lin["Gw"], Q=model.Q,
                               W=lin.pop("W"), L=lin.pop("L"), pat=lin["pat"], full=-2,
                               D=lin["D"], u=lin["u"], z=lin["z"], steady=False)
            pr.passes["augmented_smoother"] += 1
            S0, y0 = sym(bp.S0), bp.y0
            Sxt, Stt, yx, yt = S0[:n, n:], S0[n:, n:], y0[:n], y0[n:]
            if pr.x0_known:
                Z = np.column_stack([pr.x0bar, np.zeros((n, model.p))])
            else:
                A, bx = S0[:n, :n], yx
                if pr.P0inv is not None:
                    A, bx = A + pr.P0inv, bx + pr.P0inv @ pr.x0bar
                Z = spd_solve(sym(A), np.column_stack([bx, Sxt]))
            # x_0j(θ) = Z[:, 0] − Z[:, 1:] θ; its information on θ (Schur complement)
            M += a * (Stt - Sxt.T @ Z[:, 1:])
            b += a * (yt - Sxt.T @ Z[:, 0])
            kept.append((lin, bp, Z))
        M = sym(M)
        grad = M @ theta - b
        theta_hat = theta + active_set_direction(M, grad, theta, *self.bounds(), model.p)
        J_lin = pr.prior_term(theta_hat)[0]
        x0_hat, w_hat = [], []
        for man, a, (lin, bp, Z) in zip(self.mans, self.alphas, kept):
            x0 = Z[:, 0] - Z[:, 1:] @ theta_hat
            sm = forward_pass(bp, lin["Phis"], lin["Gu"], lin["Gw"], lin["Hs"], lin["D"],
                              lin["Rt"], man.patterns[0], lin["u"], lin["z"],
                              np.concatenate([x0, theta_hat]))
            J_lin += a * (sm.cost + self.x_prior(x0))
            x0_hat.append(x0)
            w_hat.append(sm.w)
        e = theta - theta_hat
        J_star = J_lin + float(e @ (M @ theta_hat - b)) + 0.5 * float(e @ M @ e)
        if not (math.isfinite(J_star) and np.all(np.isfinite(theta_hat))):
            raise ObjectiveError("linearized problem not finite")
        sol = _Solution(theta_hat, x0_hat, w_hat, float(J_lin),
                        [Z[:, 0] - Z[:, 1:] @ theta for _, _, Z in kept])
        return Point(theta, float(J_star), grad, M, data=(traj, sol), merit=traj.cost)

    # -- the objective's contract and the driver's hooks --------------------------------
    def evaluate(self, x, curvature=True):
        """The pass about the point's trajectory, or (θ alone) about the ``start`` one."""
        try:
            traj = (x.data[0] if isinstance(x, Point) else
                    self.start_trajectory(np.array(x, float), self.options["start"]))
            return self.smooth_pass(traj)
        except InputError as exc:   # a model expression that cannot be evaluated at this θ
            raise ObjectiveError(exc.message) from None

    def step(self, point, d, alpha):
        """The trajectory moved by α towards the smoothed solution; merit = its J."""
        traj, sol = point.data
        try:
            new = self.propagate(traj.theta + alpha * d,
                                 [x0 + alpha * (xh - x0) for x0, xh in zip(traj.x0, sol.x0_hat)],
                                 [w + alpha * (wh - w) for w, wh in zip(traj.w, sol.w_hat)])
        except InputError as exc:
            raise ObjectiveError(exc.message) from None
        return Point(new.theta, new.cost, data=(new, None))

    def direction(self, point, lo, hi):
        return point.data[1].theta_hat - point.x      # θ̂ − θ (bounds: in the solve)

    def predicted(self, point, d):
        return point.merit - point.data[1].J_lin      # J of the trajectory − J_lin

    def stop_guard(self, point, d):
        return 0.0                                    # the stopping rule tests J* alone

    def initial_states(self, point):
        return tuple(np.array(x) for x in point.data[1].x0_star)


class AugmentedSmoother(Method):
    name = "augmented-smoother"
    summary = ("augmented-state nonlinear smoother (SMACK-like): Gauss–Newton, one "
               "(n+p)-dimensional time-varying smoother pass per iteration (paper §III)")
    driver = "gauss-newton"
    options = {
        "start": Option(str, "smoothed", "iteration-0 trajectory: the smoothed one at θ_0 "
                        "(smoothing-id) or the open-loop simulation from x̄_0 with w = 0",
                        ("smoothed", "open-loop")),
    }

    def objective(self, problem, options):
        return AugmentedObjective(problem, options)

    def evaluate(self, problem, theta, options):
        """(J*(θ), Mθ − b) of ONE pass about the open-loop trajectory at θ (module doc)."""
        return super().evaluate(problem, theta, dict(options, start="open-loop"))
