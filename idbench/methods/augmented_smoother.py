"""Augmented-state nonlinear smoother (SMACK-like; the paper's §III, eqs. 30–35; MATH §4).

The parameters become states, y = [x; θ]:

    y_{k+1} = [Φ(θ)x_k + Γu(θ)u_k + Γw(θ)w_k; θ],    z_k = H(θ)x_k + D(θ)u_k + v_k,

prior y_0 ~ N([x̄_0; θ_0], blockdiag(P_0, Θ)) in information form (zero blocks allowed:
diffuse x_0 and/or no θ prior; P_0 = 0 fixes x_0 = x̄_0 exactly). The cost is the J of
MATH §2 as a function of all its variables (θ, x_0 of each maneuver, w), so minimizing it
gives the same θ as smoothing identification.

Each iteration is one Gauss–Newton step on that J:

1. linearize the augmented dynamics and measurement about the current trajectory
   (:func:`augmented_jacobians`; for the scalar example this is eq. 35 with the third row
   of Φ read [0 0 1]); the Jacobians come from the model's exact ∂X/∂θ, so continuous-time
   models work through the zero-order hold (``model.system(θ, jacobians=True)``);
2. solve the linear time-varying smoothing problem, in full (not deviation) variables, with
   the SHARED information-form smoother of dimension n+p (Φ(k) and H(k) time varying; Γw
   augmented with p zero rows, the θ block has no process noise; the affine terms of the
   linearization enter as an input with Γu = [I; 0] and as a correction of z);
3. step control: the step from the current (θ, x_0, w) towards the smoothed solution is
   halved while J of the re-propagated NONLINEAR trajectory (new θ, new x_0, new ŵ) rises;
   a failure to evaluate (LinAlgError, non-finite J) at a trial point also halves it;
4. stop by :func:`idbench.optimize.converged_by` on the concentrated cost J*(θ) of
   successive iterates (the paper's four-significant-digit rule when ``tol`` is None).

Concentrated cost for free. With θ held at the linearization value θ̄ the linearized
problem IS the linear smoothing problem at θ̄ (the dynamics are linear in x and w at fixed
θ), so its minimum over x_0 and w is exactly J*(θ̄). The linearized cost minimized over
x_0 and w is a quadratic in θ with Hessian M (the θ information below) and minimum J_lin
at the Gauss–Newton solution θ̂, hence

    J*(θ̄) = J_lin + ½(θ̄ − θ̂)ᵀ M (θ̄ − θ̂)            (exact, from the same pass;
                                                    one more term with an active bound)

The trace reports this J*(θ_i) and the Gauss–Newton gradient M(θ_i − θ̂) = Mθ_i − b — the
gradient at θ_i of the linearized concentrated cost. It equals ∇J*(θ_i) when the
linearization trajectory is the smoothed one at θ_i (the "smoothed" start at iteration 0)
and converges to it with the trajectory; no extra smoothing pass is spent on the trace.

Several maneuvers sharing θ (exact). The backward information filter runs per maneuver
(dimension n+p) and leaves (S_{0|0}, y_{0|0})_j, the information of maneuver j's cost-to-go
on (x_0j, θ). At k = 0, x_0j is eliminated with its own prior (Schur complement; Cholesky
of S_xx + P_0⁻¹, n×n), the α_j-weighted θ informations M_j, b_j are summed with the θ prior
(Θ⁻¹), M θ̂ = b (full variables) is solved by Cholesky, each x̂_0j is back-substituted,
and each maneuver's forward pass runs from (x̂_0j, θ̂). Cost per iteration:
Σ_j O(N_j (n+p)³) for the backward passes, O(M_man(n³ + n²p + np²) + p³) for the
combination and Σ_j O(N_j (n+p)²) forward — linear in the number of maneuvers (stacking
the maneuvers into one state of dimension M_man·n + p would cost O(N (M_man·n + p)³)).
Memory: Φ(k), H(k) and the gains of every maneuver are kept from its backward to its
forward pass, Σ_j O(N_j (n+p)²). α_j multiplies maneuver j's whole cost, i.e. its
information, not its gains. The shared kernel is dense in n+p: it does not exploit that
the θ block has no dynamics (SMACK's saving), so this is the plain augmented cost.

CRB: sqrt(diag) of the θ block of the smoothed covariance (S_{0|0} + P_{y,0}⁻¹)⁻¹ at the
final iterate, i.e. of M⁻¹ (Cholesky; inf where M is singular).

Starting trajectory (option ``start``, ``fit`` only): "smoothed" (default) — the
smoothing-id solution at θ_0 (x̂_0, ŵ from one n-dimensional smoother pass per maneuver,
counted as ``smoother``), so J at the start is J*(θ_0) and the first gradient is exact;
"open-loop" — the simulation from x̄_0 with w = 0. Both take 5 iterations on the scalar
scenario (seed 1, the paper's rule; the paper reports 4, smoothing-id 6 here and there),
but from the open-loop start an unstable model needs several times more iterations and
step halvings, hence the default.

``evaluate(θ)`` is the work of one iteration after the first: it linearizes about the
open-loop trajectory at θ (one propagation) and performs ONE linearize-and-smooth pass of
dimension n+p per maneuver; it returns the exact J*(θ) and the Gauss–Newton gradient
Mθ − b of that linearization (close to, not equal to, ∇J*(θ)).

Pass counting: ``augmented_smoother`` per maneuver per linearize-and-smooth pass;
``propagation`` per maneuver per nonlinear re-propagation (trial points of the step
control: no smoothing, one O(N n²) sweep, a small numba kernel of this module);
``smoother`` for the smoothed start.

Bounds (lower/upper): the step is cut at the first bound; a parameter on its bound whose
Gauss–Newton step points outward is held there and the others re-solved (active set).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve

from idbench.errors import InputError
from idbench.method import Method, Option
from idbench.optimize import converged_by, crb_from_information
from idbench.result import FitResult, Iteration
from idbench.smoother import backward_pass, forward_pass, pattern_matrices, patterns, smooth

FAILURES = (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError,
            InputError)
MAX_HALVINGS = 30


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
    n = model.n
    x, theta = np.asarray(y[:n], float), np.asarray(y[n:], float)
    s = model.system(theta)
    return np.concatenate([s.Phi @ x + s.Gamma_u @ u + s.Gamma_w @ w, theta])


def augmented_output(model, y, u):
    """z = H(θ)x + D(θ)u (eq. 34, noise free)."""
    n = model.n
    s = model.system(np.asarray(y[n:], float))
    return s.H @ np.asarray(y[:n], float) + s.D @ u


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
    F[:n, :n] = s.Phi
    F[:n, n:] = dynamics_theta(jac, x[None], u[None], w[None])[0]
    F[n:, n:] = np.eye(p)
    G = np.vstack([s.Gamma_w, np.zeros((p, s.Gamma_w.shape[1]))])
    Hy = np.hstack([s.H, output_theta(jac, x[None], u[None])[0]])
    return F, G, Hy


# -- per-maneuver data and the two sweeps ------------------------------------------------

@dataclass
class _Data:
    """θ-independent arrays of one maneuver: patterns and R̃ per pattern and per sample."""
    u: np.ndarray
    z: np.ndarray
    mask: np.ndarray
    pat0: np.ndarray     # pattern per sample (-1: nothing measured)
    Rt_pat: np.ndarray   # R̃ per pattern
    pat_k: np.ndarray    # k where measured, else -1 (time-varying W, L, R̃ are per sample)
    Rt_k: np.ndarray     # R̃ per sample (N, m, m)

    @property
    def N(self):
        return self.z.shape[0]


def _data(man, model):
    pat0, masks = patterns(man.mask)
    m = man.z.shape[1]
    _, _, Rt_pat = pattern_matrices(np.zeros((m, model.n)), model.R, masks)
    Rt_k = np.zeros((man.N, m, m))
    ok = pat0 >= 0
    Rt_k[ok] = Rt_pat[pat0[ok]]
    pat_k = np.where(ok, np.arange(man.N), -1).astype(np.int64)
    return _Data(man.u, man.z, man.mask, pat0, Rt_pat, pat_k, Rt_k)


def _spd(A):
    return 0.5 * (A + A.T)


@njit(cache=True)
def _propagate_kernel(Phi, Gu, Gw, H, D, Qinv, Rt, pat, u, z, x0, w, xs):
    """x_{k+1} = Φx_k + Γu u_k + Γw w_k from x_0 with the given w; returns
    ½Σ w_kᵀQ⁻¹w_k + ½Σ ν_kᵀR̃_p ν_k, ν_k = z_k − Hx_k − Du_k (pat[k] < 0: not measured)."""
    N, n = xs.shape
    q, m, nu = Gw.shape[1], z.shape[1], u.shape[1]
    e = np.zeros(m)
    for i in range(n):
        xs[0, i] = x0[i]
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


def _propagate(system, d, x0, ws, Qinv):
    """Nonlinear re-propagation at fixed θ (MATH §1 dynamics with the given w); returns
    (x (N, n), ½Σwᵀ Q⁻¹ w + ½Σ νᵀR̃ν)."""
    xs = np.empty((d.N, system.Phi.shape[0]))
    cost = _propagate_kernel(system.Phi, system.Gamma_u, system.Gamma_w, system.H, system.D,
                             Qinv, d.Rt_pat, d.pat0, d.u, d.z, np.asarray(x0, float),
                             np.ascontiguousarray(ws, dtype=float), xs)
    return xs, float(cost)


@dataclass
class _Trajectory:
    """A point of the augmented problem: θ and, per maneuver, x_0, w and the propagated x."""
    theta: np.ndarray
    x0: list
    w: list
    x: list
    cost: float          # J (nonlinear) of this point, priors included


@dataclass
class _Pass:
    """The outcome of one linearize-and-smooth pass (all maneuvers)."""
    theta_hat: np.ndarray
    x0_hat: list
    w_hat: list
    M: np.ndarray        # θ information (Schur complement, priors and α_j included)
    J_lin: float         # minimum of the linearized cost
    J_star: float        # J*(θ̄), exact
    grad: np.ndarray     # Gauss–Newton gradient Mθ̄ − b (= M(θ̄ − θ̂) without active bounds)
    x0_star: list        # smoothed x̂_0 at θ̄ (x_0 minimizing J at fixed θ̄)


class _Engine:
    """Shared pieces of ``fit`` and ``evaluate`` for one problem."""

    def __init__(self, problem):
        self.problem = problem
        self.model = problem.model
        self.data = [_data(man, problem.model) for man in problem.dataset.maneuvers]
        self.alphas = list(problem.dataset.weights)
        q = len(self.model.noises)
        self.Qinv = (cho_solve(cho_factor(self.model.Q), np.eye(q)) if q else np.zeros((0, 0)))

    # -- costs ------------------------------------------------------------------------
    def x_prior(self, x0):
        pr = self.problem
        if pr.x0_known or pr.P0inv is None:
            return 0.0
        e = x0 - pr.x0bar
        return 0.5 * float(e @ pr.P0inv @ e)

    def point(self, theta, x0s, ws):
        """Propagate every maneuver at θ from x_0j with w_j; J of the point (MATH §2)."""
        system = self.model.system(theta)
        J = self.problem.prior_term(theta)[0]
        xs = []
        for d, a, x0, w in zip(self.data, self.alphas, x0s, ws):
            x, c = _propagate(system, d, x0, w, self.Qinv)
            self.problem.passes["propagation"] += 1
            xs.append(x)
            J += a * (c + self.x_prior(x0))
        if not math.isfinite(J):
            raise FloatingPointError("cost not finite")
        return _Trajectory(np.array(theta, float), list(x0s), list(ws), xs, float(J))

    def start(self, theta, how):
        """Iteration-0 trajectory: smoothing-id's smoothed one at θ, or open loop w = 0."""
        pr = self.problem
        if how == "smoothed":
            system = self.model.system(theta)
            x0s, ws = [], []
            for man in pr.dataset.maneuvers:
                sm = smooth(system, man, pr.x0bar, pr.P0inv, x0_known=pr.x0_known)
                pr.passes["smoother"] += 1
                x0s.append(sm.x[0].copy())
                ws.append(sm.w.copy())
        else:
            q = len(self.model.noises)
            x0s = [np.array(pr.x0bar, float) for _ in self.data]
            ws = [np.zeros((max(d.N - 1, 0), q)) for d in self.data]
        return self.point(theta, x0s, ws)

    # -- the linearize-and-smooth pass --------------------------------------------------
    def _linearize(self, system, jac, theta, d, x, w):
        """LTV system of dimension n+p about (x, w, θ) in full variables: Φ(k), [Γw; 0],
        the affine term as input with Γu = [I; 0], H(k), z̃_k = z_k − D u_k + H_θ(k) θ̄."""
        n, p = self.model.n, self.model.p
        na, N = n + p, d.N
        m = d.z.shape[1]
        Ft = dynamics_theta(jac, x[:-1], d.u[:-1], w)
        Ht = output_theta(jac, x, d.u)
        K = max(N - 1, 1)
        Phis = np.zeros((K, na, na))
        Phis[:, :n, :n] = system.Phi
        Phis[:N - 1, :n, n:] = Ft
        Phis[:, n:, n:] = np.eye(p)
        Gw = np.ascontiguousarray(np.vstack([system.Gamma_w, np.zeros((p, w.shape[1]))]))
        Gu = np.ascontiguousarray(np.vstack([np.eye(n), np.zeros((p, n))]))
        ua = np.zeros((N, n))
        ua[:N - 1] = d.u[:-1] @ system.Gamma_u.T - Ft @ theta
        Hs = np.zeros((N, m, na))
        Hs[:, :, :n] = system.H
        Hs[:, :, n:] = Ht
        zt = np.where(d.mask, d.z - d.u @ system.D.T + Ht @ theta, 0.0)
        L = np.ascontiguousarray(np.transpose(Hs, (0, 2, 1)) @ d.Rt_k)
        W = np.ascontiguousarray(L @ Hs)
        return dict(Phis=Phis, Gu=Gu, Gw=Gw, Hs=Hs, D=np.zeros((m, n)), u=ua,
                    z=np.ascontiguousarray(zt), W=W, L=L)

    def smooth_pass(self, traj):
        """One linearize-and-smooth pass per maneuver, combined at k = 0 (module doc)."""
        pr, model = self.problem, self.model
        n = model.n
        theta = traj.theta
        system, jac = model.system(theta, jacobians=True)
        M = np.diag(pr.prior_weight).astype(float)
        b = pr.prior_weight * pr.prior_mean
        lins, bps, elim = [], [], []
        for d, a, x, w in zip(self.data, self.alphas, traj.x, traj.w):
            lin = self._linearize(system, jac, theta, d, x, w)
            bp = backward_pass(Phis=lin["Phis"], Gu=lin["Gu"], Gw=lin["Gw"], Q=model.Q,
                               W=lin["W"], L=lin["L"], pat=d.pat_k, full=-2, D=lin["D"],
                               u=lin["u"], z=lin["z"], steady=False)
            pr.passes["augmented_smoother"] += 1
            S0, y0 = _spd(bp.S0), bp.y0
            Sxt, Stt, yx, yt = S0[:n, n:], S0[n:, n:], y0[:n], y0[n:]
            if pr.x0_known:
                Z = np.column_stack([pr.x0bar, np.zeros((n, model.p))])
            else:
                A, bx = S0[:n, :n], yx
                if pr.P0inv is not None:
                    A, bx = A + pr.P0inv, bx + pr.P0inv @ pr.x0bar
                Z = cho_solve(cho_factor(_spd(A)), np.column_stack([bx, Sxt]))
            # x_0j(θ) = Z[:, 0] − Z[:, 1:] θ; its information on θ (Schur complement)
            M += a * (Stt - Sxt.T @ Z[:, 1:])
            b += a * (yt - Sxt.T @ Z[:, 0])
            del lin["W"], lin["L"]  # not needed by the forward pass
            lins.append(lin)
            bps.append(bp)
            elim.append(Z)
        M = _spd(M)
        theta_hat = self._solve(M, b, theta)
        J_lin = pr.prior_term(theta_hat)[0]
        x0_hat, w_hat, x0_star = [], [], []
        for d, a, lin, bp, Z in zip(self.data, self.alphas, lins, bps, elim):
            x0 = Z[:, 0] - Z[:, 1:] @ theta_hat
            sm = forward_pass(bp, lin["Phis"], lin["Gu"], lin["Gw"], lin["Hs"], lin["D"],
                              d.Rt_k, d.pat_k, lin["u"], lin["z"],
                              np.concatenate([x0, theta_hat]))
            J_lin += a * (sm.cost + self.x_prior(x0))
            x0_hat.append(x0)
            w_hat.append(sm.w)
            x0_star.append(Z[:, 0] - Z[:, 1:] @ theta)
        # L*(θ) = J_lin + g(θ̂)ᵀe + ½eᵀMe, e = θ − θ̂, g(θ̂) = Mθ̂ − b (0 without active bounds)
        e = theta - theta_hat
        grad = M @ theta - b
        J_star = J_lin + float(e @ (M @ theta_hat - b)) + 0.5 * float(e @ M @ e)
        if not (math.isfinite(J_star) and np.all(np.isfinite(theta_hat))):
            raise FloatingPointError("linearized problem not finite")
        return _Pass(theta_hat, x0_hat, w_hat, M, float(J_lin), float(J_star), grad, x0_star)

    def _solve(self, M, b, theta):
        """θ̂ = M⁻¹b (Cholesky); a parameter sitting on a bound whose step points outward is
        held there and the rest re-solved (a simple active set; bounds are optional)."""
        lo, hi = self.problem.bounds()
        fixed = np.zeros(theta.size, dtype=bool)
        while True:
            free = ~fixed
            th = theta.copy()
            if free.any():
                rhs = b[free] - M[np.ix_(free, fixed)] @ theta[fixed]
                th[free] = cho_solve(cho_factor(M[np.ix_(free, free)]), rhs)
            out = free & (((theta <= lo) & (th < theta)) | ((theta >= hi) & (th > theta)))
            if not out.any():
                return th
            fixed |= out

    def step(self, traj, res):
        """Step control (MATH §4): from ``traj`` towards the smoothed solution ``res``,
        halved while J of the re-propagated nonlinear trajectory rises or fails."""
        d_theta = res.theta_hat - traj.theta
        alpha = min(1.0, self.problem.max_step(traj.theta, d_theta))
        if not alpha > 0:
            return None
        for _ in range(MAX_HALVINGS):
            try:
                trial = self.point(
                    traj.theta + alpha * d_theta,
                    [x0 + alpha * (xh - x0) for x0, xh in zip(traj.x0, res.x0_hat)],
                    [w + alpha * (wh - w) for w, wh in zip(traj.w, res.w_hat)])
            except FAILURES:
                trial = None
            if trial is not None and trial.cost <= traj.cost:
                return trial
            alpha *= 0.5
        return None


class AugmentedSmoother(Method):
    name = "augmented-smoother"
    summary = ("augmented-state nonlinear smoother (SMACK-like): Gauss–Newton, one "
               "(n+p)-dimensional time-varying smoother pass per iteration (paper §III)")
    options = {
        "start": Option(str, "smoothed", "iteration-0 trajectory: the smoothed one at θ_0 "
                        "(smoothing-id) or the open-loop simulation from x̄_0 with w = 0",
                        ("smoothed", "open-loop")),
    }

    def evaluate(self, problem, theta, options):
        """(J*(θ), Gauss–Newton gradient) from ONE (n+p)-dimensional pass per maneuver,
        linearized about the open-loop trajectory at θ (module docstring)."""
        eng = _Engine(problem)
        try:
            res = eng.smooth_pass(eng.start(np.asarray(theta, float), "open-loop"))
        except FAILURES:
            return math.inf, None
        return res.J_star, res.grad

    def fit(self, problem, options):
        eng = _Engine(problem)
        model = problem.model
        tol, max_iter = options["tol"], options["max_iter"]
        theta = model.theta0.copy()
        nman = len(problem.dataset.maneuvers)

        def result(theta, res, cost, converged, it, trace, message):
            if res is not None:
                crb, ok = crb_from_information(res.M)
                if not ok:
                    message += "; θ information not positive definite: CRB infinite"
                x0s = tuple(np.array(x) for x in res.x0_star)
            else:
                crb, x0s = np.full(model.p, math.inf), ()
            return FitResult(method=self.name, names=model.names, estimates=theta, crb=crb,
                             cost=cost, converged=converged, iterations=it,
                             trace=tuple(trace), passes=dict(problem.passes),
                             gradient_passes=nman, initial_states=x0s, message=message,
                             options=dict(options))

        try:
            traj = eng.start(theta, options["start"])
            res = eng.smooth_pass(traj)
        except FAILURES as exc:
            return result(theta, None, math.inf, False, 0,
                          [Iteration(0, math.inf, theta.copy(), np.full(model.p, np.nan))],
                          f"cannot evaluate at the start values: {exc}")
        trace = [Iteration(0, res.J_star, theta.copy(), res.grad.copy())]
        converged, message, it = False, f"reached max_iter = {max_iter}", 0
        while it < max_iter:
            new = eng.step(traj, res)
            if new is None:
                if converged_by(traj.cost, res.J_lin, tol):
                    converged = True
                    message = "Gauss–Newton step predicts no further decrease of J"
                elif not problem.max_step(traj.theta, res.theta_hat - traj.theta) > 0:
                    message = "a parameter bound blocks the Gauss–Newton step"
                else:
                    message = "step control found no lower cost"
                break
            try:
                new_res = eng.smooth_pass(new)
            except FAILURES as exc:
                message = f"linearize-and-smooth pass failed at iteration {it + 1}: {exc}"
                break
            it += 1
            done = converged_by(res.J_star, new_res.J_star, tol)
            traj, res = new, new_res
            trace.append(Iteration(it, res.J_star, traj.theta.copy(), res.grad.copy()))
            if done:
                converged = True
                message = ("J unchanged in four significant digits" if tol is None
                           else f"relative change of J below tol = {tol:g}")
                break
        theta = traj.theta
        if converged and not np.all(np.isfinite(theta)):
            converged, message = False, "non-finite estimates"
        return result(theta, res, res.J_star, converged, it, trace, message)
