"""Output error: Gauss–Newton on the deterministic simulation (no process noise).

The model output is the simulation of MATH §1 with Γw w_k dropped (Q → 0):

    x_{k+1} = Φ x_k + Γu u_k,   x_0 = x̄_0  (or x_0 estimated),   ŷ_k = H x_k + D u_k,

and the cost of maneuver j is the output-error (Q → 0 filter-error) likelihood up to a
constant, summed over the present measurements only (per channel: R̃_p = R_s⁻¹ embedded,
as in idbench.smoother.pattern_matrices),

    J_j = ½ Σ_{k∈M} ν_kᵀ R̃_p ν_k,   ν_k = z_k − ŷ_k,        J_T = prior + Σ_j α_j J_j.

Sensitivities (Jategaonkar, *Flight Vehicle System Identification*, 2nd ed. 2015, ch. 4;
Klein & Morelli, *Aircraft System Identification* 2006, ch. 6), one recursion per parameter i,
with the exact ∂Φ, ∂Γu, ∂H, ∂D of ``model.system(θ, jacobians=True)``:

    ∂x_{k+1} = Φ ∂x_k + ∂Φ x_k + ∂Γu u_k,   ∂x_0 = 0 (e_l for the l-th entry of x_0),
    ∂ŷ_k     = H ∂x_k + ∂H x_k + ∂D u_k.

Gauss–Newton (MATH §3, eq. 14 with R̄ → R): ∇J = −Σ ∂ŷᵀR̃ν, M = Σ ∂ŷᵀR̃∂ŷ (+ Θ⁻¹, + P_0⁻¹
on the x_0 block), step Δ = −M⁻¹∇J (Cholesky), halved while J does not fall; stop by
idbench.optimize.converged_by (the paper's four digits when ``tol`` is None, with the
predicted decrease ½∇JᵀM⁻¹∇J as guard). CRB = sqrt(diag(M⁻¹)) at the final θ.

``estimate_initial_state``: each maneuver's x_0 becomes n extra parameters (its
sensitivities run on that maneuver only); a proper P_0 adds ½(x_0−x̄_0)ᵀP_0⁻¹(x_0−x̄_0)
(as filter-error-ml does); ``initial_states`` reports them. Otherwise x_0 = x̄_0.

Parameters that enter only Γw (B_w) have no effect on the simulated output: InputError.

Pass counting: ``simulation`` += 1 per maneuver per simulation (also the cost-only trial
points of the step halving), ``sensitivity`` += (number of parameters of that maneuver) per
gradient. One gradient costs (p + 1) passes per maneuver (p counting the n x_0 entries of
that maneuver when they are estimated); the recursions for all parameters run in one
numba kernel sweep. ``evaluate(θ)`` takes the model's θ (x_0 at x̄_0 when estimated, their
passes still made) or [θ; x_0 per maneuver], and returns the gradient of the same length.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import cho_factor, cho_solve

from idbench.errors import InputError
from idbench.method import Method, Option
from idbench.optimize import converged_by, crb_from_information
from idbench.result import FitResult, Iteration
from idbench.smoother import pattern_matrices

FAILURES = (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError)
MAX_HALVINGS = 30


# -- kernels (explicit loops, DESIGN "Speed") ------------------------------------------

@njit(cache=True)
def simulate_cost(Phi, Gu, H, D, Rt, pat, u, z, x0):
    """½ Σ_{k∈M} ν_kᵀR̃_p ν_k of the simulation x_{k+1} = Φx_k + Γu u_k from x_0."""
    N, m = z.shape
    n, nu = Phi.shape[0], u.shape[1]
    x = x0.copy()
    xn = np.zeros(n)
    e = np.zeros(m)
    cost = 0.0
    for k in range(N):
        p = pat[k]
        if p >= 0:
            for i in range(m):
                s = z[k, i]
                for j in range(n):
                    s -= H[i, j] * x[j]
                for c in range(nu):
                    s -= D[i, c] * u[k, c]
                e[i] = s
            for i in range(m):
                s = 0.0
                for j in range(m):
                    s += Rt[p, i, j] * e[j]
                cost += 0.5 * e[i] * s
        if k == N - 1:
            break
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * x[j]
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            xn[i] = s
        for i in range(n):
            x[i] = xn[i]
    return cost


@njit(cache=True)
def simulate_sensitivity(Phi, Gu, H, D, dPhi, dGu, dH, dD, act, Rt, pat, u, z, x0, dx0,
                         grad, info, ys):
    """Simulation and the p sensitivity recursions in one sweep (module docstring).

    ``act[i]`` flags which of ∂Φ, ∂Γu, ∂H, ∂D are nonzero for parameter i (bits 1, 2, 4,
    8); ``dx0`` (p, n) the initial sensitivities. Accumulates grad = −Σ∂ŷᵀR̃ν and
    info = Σ∂ŷᵀR̃∂ŷ (both (p,), (p, p), zeroed here); ``ys`` (N, m) receives ŷ.
    Returns ½ΣνᵀR̃ν.
    """
    N, m = z.shape
    n, nu = Phi.shape[0], u.shape[1]
    P = dx0.shape[0]
    x = x0.copy()
    xn = np.zeros(n)
    X = dx0.copy()          # ∂x_k, (P, n)
    Xn = np.zeros((P, n))
    Y = np.zeros((P, m))    # ∂ŷ_k
    RY = np.zeros((P, m))   # R̃ ∂ŷ_k
    e = np.zeros(m)
    Re = np.zeros(m)
    for i in range(P):
        grad[i] = 0.0
        for j in range(P):
            info[i, j] = 0.0
    cost = 0.0
    for k in range(N):
        p = pat[k]
        for i in range(m):
            s = 0.0
            for j in range(n):
                s += H[i, j] * x[j]
            for c in range(nu):
                s += D[i, c] * u[k, c]
            ys[k, i] = s
        if p >= 0:
            for i in range(m):
                e[i] = z[k, i] - ys[k, i]
            for i in range(m):
                s = 0.0
                for j in range(m):
                    s += Rt[p, i, j] * e[j]
                Re[i] = s
                cost += 0.5 * e[i] * s
            for a in range(P):
                for i in range(m):
                    s = 0.0
                    for j in range(n):
                        s += H[i, j] * X[a, j]
                    if act[a] & 4:
                        for j in range(n):
                            s += dH[a, i, j] * x[j]
                    if act[a] & 8:
                        for c in range(nu):
                            s += dD[a, i, c] * u[k, c]
                    Y[a, i] = s
            for a in range(P):
                g = 0.0
                for i in range(m):
                    g += Y[a, i] * Re[i]
                    s = 0.0
                    for j in range(m):
                        s += Rt[p, i, j] * Y[a, j]
                    RY[a, i] = s
                grad[a] -= g
            for a in range(P):
                for b in range(a + 1):
                    s = 0.0
                    for i in range(m):
                        s += Y[a, i] * RY[b, i]
                    info[a, b] += s
        if k == N - 1:
            break
        for a in range(P):
            for i in range(n):
                s = 0.0
                for j in range(n):
                    s += Phi[i, j] * X[a, j]
                if act[a] & 1:
                    for j in range(n):
                        s += dPhi[a, i, j] * x[j]
                if act[a] & 2:
                    for c in range(nu):
                        s += dGu[a, i, c] * u[k, c]
                Xn[a, i] = s
        for a in range(P):
            for i in range(n):
                X[a, i] = Xn[a, i]
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * x[j]
            for c in range(nu):
                s += Gu[i, c] * u[k, c]
            xn[i] = s
        for i in range(n):
            x[i] = xn[i]
    for a in range(P):
        for b in range(a):
            info[b, a] = info[a, b]
    return cost


# -- the problem seen by output error --------------------------------------------------

class _Setup:
    """θ-independent pieces: patterns and R̃_p per maneuver, the parameter layout
    φ = [θ; x_0 of maneuver 1; ...] (x_0 blocks only when estimated)."""

    def __init__(self, problem, estimate_x0):
        model = problem.model
        self.problem, self.model = problem, model
        self.p, self.n = model.p, model.n
        self.est = bool(estimate_x0)
        self.mans = problem.dataset.maneuvers
        self.alphas = problem.dataset.weights
        self.pats, self.Rts = [], []
        for man in self.mans:
            pat, masks = man.patterns
            _, _, Rt = pattern_matrices(np.zeros((man.z.shape[1], self.n)), model.R, masks)
            self.pats.append(pat)
            self.Rts.append(np.ascontiguousarray(Rt))
        self.size = self.p + (self.n * len(self.mans) if self.est else 0)
        self.x0_prior = (problem.P0inv if self.est and problem.P0inv is not None
                         and not problem.x0_known else None)
        used = set()
        for key, mat in model.matrices.items():
            if key not in ("Gamma_w", "B_w"):
                for _, _, ex in mat.entries:
                    used |= ex.names
        for name in model.names:
            if name not in used:
                raise InputError(model.source, f"parameters.{name}",
                                 "enters only the process-noise matrix (Gamma_w / B_w): output "
                                 "error has no process noise and no information on it")

    def full(self, phi):
        """[θ; x_0 per maneuver] from θ alone (x_0 = x̄_0) or from the full vector."""
        phi = np.asarray(phi, dtype=float)
        if phi.size == self.size:
            return phi.copy()
        if phi.size != self.p:
            raise InputError("option", "theta", f"{phi.size} values, expected {self.p} "
                             f"(or {self.size} with the initial states)")
        return np.concatenate([phi] + [self.problem.x0bar] * (len(self.mans) if self.est
                                                                 else 0))

    def x0(self, phi, j):
        if not self.est:
            return np.array(self.problem.x0bar, dtype=float)
        o = self.p + j * self.n
        return phi[o:o + self.n].copy()

    def x0_term(self, phi):
        """½Σ_j α_j(x_0j−x̄_0)ᵀP_0⁻¹(x_0j−x̄_0), its gradient and information (estimated x_0)."""
        g, M = np.zeros(self.size), np.zeros((self.size, self.size))
        if self.x0_prior is None:
            return 0.0, g, M
        J = 0.0
        for j, a in enumerate(self.alphas):
            o = self.p + j * self.n
            d = phi[o:o + self.n] - self.problem.x0bar
            J += 0.5 * a * float(d @ self.x0_prior @ d)
            g[o:o + self.n] = a * self.x0_prior @ d
            M[o:o + self.n, o:o + self.n] = a * self.x0_prior
        return J, g, M


def cost(setup, phi):
    """J_T at φ (simulations only; one ``simulation`` pass per maneuver)."""
    pr, model = setup.problem, setup.model
    theta = phi[:setup.p]
    s = model.system(theta)
    J = pr.prior_term(theta)[0] + setup.x0_term(phi)[0]
    for j, (man, a) in enumerate(zip(setup.mans, setup.alphas)):
        J += a * simulate_cost(s.Phi, s.Gamma_u, s.H, s.D, setup.Rts[j], setup.pats[j],
                               man.u, man.z, setup.x0(phi, j))
        pr.passes["simulation"] += 1
    if not math.isfinite(J):
        raise FloatingPointError("cost not finite")
    return float(J)


def _activity(jac, p):
    act = np.zeros(p, dtype=np.int64)
    for bit, key in ((1, "Phi"), (2, "Gamma_u"), (4, "H"), (8, "D")):
        act |= np.where(np.any(jac[key].reshape(p, -1) != 0, axis=1), bit, 0)
    return act


def cost_gradient_information(setup, phi):
    """(J_T, ∇J_T, M) at φ: one simulation + sensitivity sweep per maneuver."""
    pr, model = setup.problem, setup.model
    p, n = setup.p, setup.n
    theta = phi[:p]
    s, jac = model.system(theta, jacobians=True)
    J, gp = pr.prior_term(theta)
    Jx, g, M = setup.x0_term(phi)
    J += Jx
    g[:p] += gp
    M[:p, :p] += np.diag(pr.prior_weight)
    P = p + (n if setup.est else 0)

    def pad(d, extra):
        if not setup.est:
            return np.ascontiguousarray(d)
        return np.ascontiguousarray(np.concatenate([d, np.zeros((n,) + extra)]))

    dPhi, dGu = pad(jac["Phi"], (n, n)), pad(jac["Gamma_u"], s.Gamma_u.shape)
    dH, dD = pad(jac["H"], s.H.shape), pad(jac["D"], s.D.shape)
    act = np.concatenate([_activity(jac, p), np.zeros(P - p, dtype=np.int64)])
    dx0 = np.zeros((P, n))
    dx0[p:] = np.eye(n)[:P - p]
    gl, Ml = np.zeros(P), np.zeros((P, P))
    for j, (man, a) in enumerate(zip(setup.mans, setup.alphas)):
        ys = np.empty(man.z.shape)
        c = simulate_sensitivity(s.Phi, s.Gamma_u, s.H, s.D, dPhi, dGu, dH, dD, act,
                                 setup.Rts[j], setup.pats[j], man.u, man.z, setup.x0(phi, j),
                                 dx0, gl, Ml, ys)
        pr.passes["simulation"] += 1
        pr.passes["sensitivity"] += P
        J += a * c
        idx = np.arange(p) if not setup.est else np.concatenate(
            [np.arange(p), p + j * n + np.arange(n)])
        g[idx] += a * gl
        M[np.ix_(idx, idx)] += a * Ml
    if not (math.isfinite(J) and np.all(np.isfinite(g)) and np.all(np.isfinite(M))):
        raise FloatingPointError("cost or sensitivities not finite")
    return float(J), g, 0.5 * (M + M.T)


def gauss_newton_direction(M, g, phi, lo, hi):
    """Δ = −M⁻¹g (Cholesky; Levenberg-damped if M is singular); parameters sitting on a
    bound whose step points outward are held there and the rest re-solved."""
    free = np.ones(phi.size, dtype=bool)
    for _ in range(phi.size + 1):
        d = np.zeros_like(phi)
        if free.any():
            Mf = M[np.ix_(free, free)]
            try:
                d[free] = -cho_solve(cho_factor(Mf), g[free])
            except np.linalg.LinAlgError:
                mu = 1e-10 * max(float(np.max(np.diag(Mf), initial=0.0)), 1e-300)
                d[free] = -np.linalg.lstsq(Mf + mu * np.eye(Mf.shape[0]), g[free],
                                           rcond=None)[0]
        out = free & (((phi <= lo) & (d < 0)) | ((phi >= hi) & (d > 0)))
        if not out.any():
            return d
        free &= ~out
    return np.zeros_like(phi)


def _max_step(phi, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(d > 0, (hi - phi) / d, np.inf)
        dn = np.where(d < 0, (lo - phi) / d, np.inf)
    return float(min(np.min(up, initial=np.inf), np.min(dn, initial=np.inf)))


class OutputError(Method):
    name = "output-error"
    summary = ("output error: Gauss–Newton on the deterministic simulation (no process "
               "noise), output sensitivities, step halving")
    options = {
        "estimate_initial_state": Option(bool, False, "estimate each maneuver's x0 as n "
                                         "extra parameters (else x0 = the model's mean)"),
    }

    def evaluate(self, problem, theta, options):
        setup = _Setup(problem, options["estimate_initial_state"])
        phi = setup.full(theta)
        try:
            J, g, _ = cost_gradient_information(setup, phi)
        except FAILURES:
            return math.inf, None
        return J, g[:np.asarray(theta).size]

    def fit(self, problem, options):
        setup = _Setup(problem, options["estimate_initial_state"])
        model, p = problem.model, problem.model.p
        tol, max_iter = options["tol"], options["max_iter"]
        lo_t, hi_t = problem.bounds()
        extra = setup.size - p
        lo = np.concatenate([lo_t, np.full(extra, -np.inf)])
        hi = np.concatenate([hi_t, np.full(extra, np.inf)])
        phi = setup.full(model.theta0)
        nman = len(setup.mans)
        gradient_passes = nman * (p + 1) + (nman * setup.n if setup.est else 0)

        def result(phi, J, M, converged, it, trace, message):
            crb = np.full(p, math.inf)
            if M is not None:
                full, ok = crb_from_information(M)
                crb = full[:p]
                if not ok:
                    message += "; information matrix not positive definite: CRB infinite"
            x0s = tuple(setup.x0(phi, j) for j in range(nman))
            return FitResult(method=self.name, names=model.names, estimates=phi[:p].copy(),
                             crb=crb, cost=J, converged=converged, iterations=it,
                             trace=tuple(trace), passes=dict(problem.passes),
                             gradient_passes=gradient_passes, initial_states=x0s,
                             message=message, options=dict(options))

        try:
            J, g, M = cost_gradient_information(setup, phi)
        except FAILURES as exc:
            return result(phi, math.inf, None, False, 0,
                          [Iteration(0, math.inf, phi[:p].copy(), np.full(p, np.nan))],
                          f"cannot evaluate at the start values: {exc}")
        trace = [Iteration(0, J, phi[:p].copy(), g[:p].copy())]
        converged, message, it = False, f"reached max_iter = {max_iter}", 0
        while it < max_iter:
            d = gauss_newton_direction(M, g, phi, lo, hi)
            predicted = -0.5 * float(g @ d)
            if not np.any(d) or not predicted > 0:
                converged, message = True, "Gauss–Newton step is zero"
                break
            alpha = min(1.0, _max_step(phi, d, lo, hi))
            new = None
            for _ in range(MAX_HALVINGS):
                trial = np.clip(phi + alpha * d, lo, hi)
                try:
                    Jt = cost(setup, trial)
                except FAILURES:
                    Jt = math.inf
                if Jt < J:
                    new = trial
                    break
                alpha *= 0.5
            if new is None:
                if converged_by(J, J - predicted, tol) or predicted <= 1e-12 * abs(J):
                    converged = True
                    message = "no lower cost along the Gauss–Newton step (at its minimum)"
                else:
                    message = "step halving found no lower cost"
                break
            try:
                J_new, g_new, M_new = cost_gradient_information(setup, new)
            except FAILURES as exc:
                message = f"sensitivities failed at iteration {it + 1}: {exc}"
                break
            it += 1
            d_new = gauss_newton_direction(M_new, g_new, new, lo, hi)
            done = converged_by(J, J_new, tol, predicted=max(-0.5 * float(g_new @ d_new), 0.0))
            phi, J, g, M = new, J_new, g_new, M_new
            trace.append(Iteration(it, J, phi[:p].copy(), g[:p].copy()))
            if done:
                converged = True
                message = ("J unchanged in four significant digits" if tol is None
                           else f"relative change of J below tol = {tol:g}")
                break
        return result(phi, J, M, converged, it, trace, message)
