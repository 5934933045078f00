"""Augmented-state nonlinear smoother (SMACK-like; the paper's §III, eqs. 30–35; MATH §4).

The parameters become states, y = [x; θ]:

    y_{k+1} = [Φ(θ)x_k + Γu(θ)u_k + Γw(θ)w_k; θ],    z_k = H(θ)x_k + D(θ)u_k + v_k,

prior y_0 ~ N([x̄_0; θ_0], blockdiag(P_0, Θ)) in information form (zero blocks allowed:
diffuse x_0 and/or no θ prior; P_0 = 0 fixes x_0 = x̄_0). The cost is the J of MATH §2 in
all its variables (θ, each maneuver's x_0, w): the same θ as smoothing identification.
Gauss–Newton on that J is the shared ``gauss-newton`` driver (idbench.driver) on
:class:`AugmentedObjective`, whose points carry the trajectory (θ, x_0, w, x):

1. linearize the augmented model about the trajectory (:func:`augmented_jacobians`, eq. 35;
   for the scalar example its third row of Φ read [0 0 1]) with the exact ∂X/∂θ (continuous
   time through the zero-order hold);
2. solve that linear time-varying smoothing problem in full variables with the SHARED
   information smoother of dimension n+p (Γw with p zero rows: θ has no process noise; the
   affine terms enter as an input with Γu = [I; 0] and as z̃ = z − Du + H_θθ̄): θ̂ from
   Mθ̂ = b inside the bounds (the driver's active set on g = Mθ̄ − b), then x̂_0, ŵ;
3. ``step``: (θ, x_0, w) + α(θ̂ − θ, x̂_0 − x_0, ŵ − w), α from 1 (cut at the first bound),
   halved while J of the re-propagated NONLINEAR trajectory (``merit``) rises (ties
   accepted) or cannot be computed;
4. stop by converged_by on J*(θ) of successive iterates (``cost``, no predicted-decrease
   guard); if no step lowers J: converged when J_lin agrees with J (predicted J − J_lin).

Concentrated cost for free: at fixed θ̄ the linearized problem IS the linear smoothing
problem, so its minimum over x_0, w is J*(θ̄); over x_0, w it is a quadratic in θ with
Hessian M and minimum J_lin at θ̂, so (exact, from the same pass)

    J*(θ̄) = J_lin + eᵀ(Mθ̂ − b) + ½eᵀMe,   e = θ̄ − θ̂   (Mθ̂ − b = 0 without active bounds).

The trace holds J*(θ_i) and Mθ_i − b, the gradient of the linearized concentrated cost:
∇J*(θ_i) from the "smoothed" start (iteration 0), converging to it with the trajectory.

Maneuvers sharing θ (exact): the backward information filter of maneuver j leaves
(S, y) = (S_{0|0}, y_{0|0})_j on (x_0j, θ); with A_j = S_xx + P_0⁻¹ (Cholesky),

    M = Θ⁻¹ + Σ_j α_j (S_θθ − S_θx A_j⁻¹ S_xθ),   b = Θ⁻¹θ_0 + Σ_j α_j (y_θ − S_θx A_j⁻¹ ȳ_x),
    x̂_0j = A_j⁻¹(ȳ_x − S_xθ θ̂),   ȳ_x = y_x + P_0⁻¹x̄_0,

and the forward passes run from (x̂_0j, θ̂): Σ_j O(N_j (n+p)³) time, Σ_j O(N_j (n+p)²)
memory, dense in n+p (no SMACK saving for the static θ block). CRB = sqrt(diag(M⁻¹)) at the
final iterate (the θ block of the smoothed covariance).

``start`` (``fit`` only): "smoothed" — smoothing-id's x̂_0, ŵ at θ_0, so the first J and
gradient are exact; "open-loop" — x̄_0, w = 0 (an unstable model then needs many more
iterations). ``evaluate(θ)`` is one iteration after the first: the open-loop trajectory at
θ and ONE linearize-and-smooth pass, giving J*(θ) and Mθ − b (close to ∇J*(θ)).

Pass counting: ``augmented_smoother`` per maneuver per linearize-and-smooth pass;
``propagation`` per maneuver per nonlinear propagation (the start and every trial point,
one O(N n²) sweep); ``smoother`` per maneuver for the smoothed start. The driver's
``gradient_passes`` (one trial and its pass) is 2 per maneuver.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from idbench.driver import Objective, ObjectiveError, Point, active_set_direction
from idbench.errors import InputError
from idbench.linalg import spd_solve, sym
from idbench.method import Method, Option
from idbench.smoother import backward_pass, forward_pass, pattern_matrices, patterns, smooth


# -- the augmented model and its Jacobians (eqs. 30–35) ----------------------------------

def dynamics_theta(jac, xs, us, ws):
    """∂(Φx_k + Γu u_k + Γw w_k)/∂θ for each k: (K, n, p), from the exact ∂X/∂θ (p, ., .)."""
    return (np.einsum("pij,kj->kip", jac["Phi"], xs)
            + np.einsum("pij,kj->kip", jac["Gamma_u"], us)
            + np.einsum("pij,kj->kip", jac["Gamma_w"], ws))


def output_theta(jac, xs, us):
    """∂(H x_k + D u_k)/∂θ for each k: (K, m, p)."""
    return np.einsum("pij,kj->kip", jac["H"], xs) + np.einsum("pij,kj->kip", jac["D"], us)


def augmented_dynamics(model, y, u, w):
    """y_{k+1} = [Φ(θ)x + Γu(θ)u + Γw(θ)w; θ] (eqs. 31–33)."""
    x, theta = np.asarray(y[:model.n], float), np.asarray(y[model.n:], float)
    s = model.system(theta)
    return np.concatenate([s.Phi @ x + s.Gamma_u @ u + s.Gamma_w @ w, theta])


def augmented_output(model, y, u):
    """z = H(θ)x + D(θ)u (eq. 34, noise free)."""
    s = model.system(np.asarray(y[model.n:], float))
    return s.H @ np.asarray(y[:model.n], float) + s.D @ u


def augmented_jacobians(model, y, u, w):
    """(F, G, H_y) = (∂y_{k+1}/∂y, ∂y_{k+1}/∂w, ∂z/∂y) at (y, u, w) — eq. 35 in general:

    F = [[Φ, ∂Φ/∂θ x + ∂Γu/∂θ u + ∂Γw/∂θ w], [0, I]],  G = [Γw; 0],
    H_y = [H, ∂H/∂θ x + ∂D/∂θ u].
    """
    n, p = model.n, model.p
    x, theta = np.asarray(y[:n], float), np.asarray(y[n:], float)
    s, jac = model.system(theta, jacobians=True)
    u, w = np.atleast_1d(np.asarray(u, float)), np.atleast_1d(np.asarray(w, float))
    F = np.zeros((n + p, n + p))
    F[:n, :n], F[n:, n:] = s.Phi, np.eye(p)
    F[:n, n:] = dynamics_theta(jac, x[None], u[None], w[None])[0]
    G = np.vstack([s.Gamma_w, np.zeros((p, s.Gamma_w.shape[1]))])
    return F, G, np.hstack([s.H, output_theta(jac, x[None], u[None])[0]])


# -- per-maneuver data, the nonlinear propagation, the points ------------------------------

class _Data:
    """θ-independent arrays of one maneuver: the pattern (-1: nothing measured) and R̃ per
    pattern (pat0, Rt_pat) and per sample (pat_k = k where measured, Rt_k: the time-varying
    W, L, R̃ of the (n+p)-dimensional smoother are per sample)."""

    def __init__(self, man, model):
        self.u, self.z, self.mask, self.N = man.u, man.z, man.mask, man.N
        self.pat0, masks = patterns(man.mask)
        _, _, self.Rt_pat = pattern_matrices(np.zeros((man.z.shape[1], model.n)), model.R, masks)
        ok = self.pat0 >= 0
        self.Rt_k = np.zeros((man.N,) + self.Rt_pat.shape[1:])
        self.Rt_k[ok] = self.Rt_pat[self.pat0[ok]]
        self.pat_k = np.where(ok, np.arange(man.N), -1).astype(np.int64)


@njit(cache=True)
def _propagate_kernel(Phi, Gu, Gw, H, D, Qinv, Rt, pat, u, z, x0, w, xs):
    """x_{k+1} = Φx_k + Γu u_k + Γw w_k from x_0 with the given w; returns
    ½Σ w_kᵀQ⁻¹w_k + ½Σ ν_kᵀR̃_p ν_k, ν_k = z_k − Hx_k − Du_k (pat[k] < 0: not measured)."""
    N, n = xs.shape
    q, m, nu = Gw.shape[1], z.shape[1], u.shape[1]
    e = np.zeros(m)
    xs[0] = x0
    cost = 0.0
    for k in range(N):
        p = pat[k]
        if p >= 0:
            for i in range(m):
                s = z[k, i]
                for j in range(n):
                    s -= H[i, j] * xs[k, j]
                for j in range(nu):
                    s -= D[i, j] * u[k, j]
                e[i] = s
            for i in range(m):
                s = 0.0
                for j in range(m):
                    s += Rt[p, i, j] * e[j]
                cost += 0.5 * e[i] * s
        if k == N - 1:
            break
        for a in range(q):
            s = 0.0
            for b in range(q):
                s += Qinv[a, b] * w[k, b]
            cost += 0.5 * w[k, a] * s
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * xs[k, j]
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            for a in range(q):
                s += Gw[i, a] * w[k, a]
            xs[k + 1, i] = s
    return cost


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
        super().__init__(problem, options)
        self.model = model = problem.model
        self.data = [_Data(man, model) for man in problem.dataset.maneuvers]
        self.alphas = list(problem.dataset.weights)
        q = len(model.noises)
        self.Qinv = spd_solve(model.Q, np.eye(q)) if q else np.zeros((0, 0))

    def x_prior(self, x0):
        """½(x_0 − x̄_0)ᵀP_0⁻¹(x_0 − x̄_0) (0 for a diffuse or known x_0)."""
        pr = self.problem
        if pr.x0_known or pr.P0inv is None:
            return 0.0
        e = x0 - pr.x0bar
        return 0.5 * float(e @ pr.P0inv @ e)

    def propagate(self, theta, x0s, ws):
        """Every maneuver propagated at θ from x_0j with w_j; J of the trajectory (MATH §2)."""
        s = self.model.system(theta)
        J = self.problem.prior_term(theta)[0]
        xs = []
        for d, a, x0, w in zip(self.data, self.alphas, x0s, ws):
            x = np.empty((d.N, self.model.n))
            c = _propagate_kernel(s.Phi, s.Gamma_u, s.Gamma_w, s.H, s.D, self.Qinv, d.Rt_pat,
                                  d.pat0, d.u, d.z, np.asarray(x0, float),
                                  np.ascontiguousarray(w, dtype=float), x)
            self.problem.passes["propagation"] += 1
            xs.append(x)
            J += a * (float(c) + self.x_prior(x0))
        if not math.isfinite(J):
            raise ObjectiveError("trajectory cost not finite")
        return _Trajectory(np.array(theta, float), list(x0s), list(ws), xs, float(J))

    def start_trajectory(self, theta, how):
        """Smoothing-id's smoothed trajectory at θ, or the open loop from x̄_0 with w = 0."""
        pr = self.problem
        if how == "smoothed":
            system, sms = self.model.system(theta), []
            for man in pr.dataset.maneuvers:
                sms.append(smooth(system, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known))
                pr.passes["smoother"] += 1
            return self.propagate(theta, [sm.x[0].copy() for sm in sms],
                                  [sm.w.copy() for sm in sms])
        q = len(self.model.noises)
        return self.propagate(theta, [np.array(pr.x0bar, float) for _ in self.data],
                              [np.zeros((max(d.N - 1, 0), q)) for d in self.data])

    def _linearize(self, system, jac, theta, d, x, w):
        """LTV system of dimension n+p about (x, w, θ) in full variables: Φ(k), [Γw; 0],
        the affine term as input with Γu = [I; 0], H(k), z̃_k = z_k − D u_k + H_θ(k) θ̄."""
        n, p, N = self.model.n, self.model.p, d.N
        m = d.z.shape[1]
        Ft = dynamics_theta(jac, x[:-1], d.u[:-1], w)
        Ht = output_theta(jac, x, d.u)
        Phis = np.zeros((max(N - 1, 1), n + p, n + p))
        Phis[:, :n, :n] = system.Phi
        Phis[:N - 1, :n, n:] = Ft
        Phis[:, n:, n:] = np.eye(p)
        Gw = np.ascontiguousarray(np.vstack([system.Gamma_w, np.zeros((p, w.shape[1]))]))
        Gu = np.ascontiguousarray(np.vstack([np.eye(n), np.zeros((p, n))]))
        ua = np.zeros((N, n))
        ua[:N - 1] = d.u[:-1] @ system.Gamma_u.T - Ft @ theta
        Hs = np.zeros((N, m, n + p))
        Hs[:, :, :n], Hs[:, :, n:] = system.H, Ht
        zt = np.where(d.mask, d.z - d.u @ system.D.T + Ht @ theta, 0.0)
        L = np.ascontiguousarray(np.transpose(Hs, (0, 2, 1)) @ d.Rt_k)
        return dict(Phis=Phis, Gu=Gu, Gw=Gw, Hs=Hs, D=np.zeros((m, n)), u=ua,
                    z=np.ascontiguousarray(zt), W=np.ascontiguousarray(L @ Hs), L=L)

    def smooth_pass(self, traj):
        """One linearize-and-smooth pass per maneuver, combined at k = 0 (module docstring)."""
        pr, model, n, theta = self.problem, self.model, self.model.n, traj.theta
        system, jac = model.system(theta, jacobians=True)
        M = np.diag(pr.prior_weight).astype(float)
        b = pr.prior_weight * pr.prior_mean
        kept = []
        for d, a, x, w in zip(self.data, self.alphas, traj.x, traj.w):
            lin = self._linearize(system, jac, theta, d, x, w)
            bp = backward_pass(Phis=lin["Phis"], Gu=lin["Gu"], Gw=lin["Gw"], Q=model.Q,
                               W=lin.pop("W"), L=lin.pop("L"), pat=d.pat_k, full=-2,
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
        for d, a, (lin, bp, Z) in zip(self.data, self.alphas, kept):
            x0 = Z[:, 0] - Z[:, 1:] @ theta_hat
            sm = forward_pass(bp, lin["Phis"], lin["Gu"], lin["Gw"], lin["Hs"], lin["D"], d.Rt_k,
                              d.pat_k, lin["u"], lin["z"], np.concatenate([x0, theta_hat]))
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
