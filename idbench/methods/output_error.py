"""Output error: Gauss–Newton on the deterministic simulation (no process noise):
docs/methods.md §10.

The model output is the simulation of docs/methods.md §1 with Γw w_k dropped (Q → 0):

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

The objective (:class:`OutputErrorObjective`) gives ∇J = −Σ ∂ŷᵀR̃ν and the Gauss–Newton
curvature M = Σ ∂ŷᵀR̃∂ŷ (+ Θ⁻¹, + P_0⁻¹ on the x_0 block; docs/methods.md §3, eq. 14 with
R̄ → R); the shared ``gauss-newton`` driver (idbench.driver) steps Δ = −M⁻¹∇J inside the bounds,
halves the step while J does not fall, stops by idbench.optimize.converged_by (the paper's
four digits when ``tol`` is None, the predicted decrease −(∇JᵀΔ + ½ΔᵀMΔ) = ½∇JᵀM⁻¹∇J as
guard) and reports CRB = sqrt(diag(M⁻¹)) at the final θ, with the data part of M divided
by the residual variance ratio s = 2J_data/(number of measurements): the residual
covariance estimated as R̂ = s·R, not assumed (a wrong R no longer shrinks the CRBs).

``estimate_initial_state``: each maneuver's x_0 becomes n extra parameters (its
sensitivities run on that maneuver only); a proper P_0 adds ½(x_0−x̄_0)ᵀP_0⁻¹(x_0−x̄_0)
(as filter-error-ml does); ``initial_states`` reports them. Otherwise x_0 = x̄_0.

Parameters that enter only Γw (B_w) have no effect on the simulated output, and parameters
in Q or R cannot be estimated without process noise: InputError. A model that declares
process noise (Γw Q Γwᵀ ≠ 0 at the start values) is fitted all the same, its noise dropped,
and the message ends with a warning: the CRBs assume white residuals, which the process
noise makes colored (CRBs several times too small; filter-error-ml or smoothing-ml model
it).

Pass counting: ``simulation`` += 1 per maneuver per simulation (the cost-only trial points
of the step halving, and once more inside every gradient sweep), ``sensitivity`` += (number
of parameters of that maneuver) per gradient. One gradient costs (p + 1) passes per
maneuver (p counting the n x_0 entries of that maneuver when they are estimated); the
recursions for all parameters run in one numba kernel sweep
(idbench.kernels.simulate_sensitivity; a cost-only simulation is
idbench.kernels.propagate_cost without process noise). ``evaluate(θ)`` takes the model's θ
(x_0 at x̄_0 when estimated, their passes still made) or [θ; x_0 per maneuver], and returns
the gradient of the same length.
"""
from __future__ import annotations

import math

import numpy as np

from idbench.driver import Objective, ObjectiveError, Point, refuse_noise_parameters
from idbench.errors import InputError
from idbench.method import Method, Option


def _activity(jac, p):
    """Per parameter, which of ∂Φ, ∂Γu, ∂H, ∂D are nonzero (the bits idbench.kernels.D_*)."""
    from idbench.kernels import D_D, D_GAMMA_U, D_H, D_PHI
    act = np.zeros(p, dtype=np.int64)
    for bit, key in ((D_PHI, "Phi"), (D_GAMMA_U, "Gamma_u"), (D_H, "H"), (D_D, "D")):
        act |= np.where(np.any(jac[key].reshape(p, -1) != 0, axis=1), bit, 0)
    return act


class OutputErrorObjective(Objective):
    """J_T at φ = [θ; x_0 per maneuver]: one simulation per maneuver (trial points), or one
    simulation-and-sensitivity sweep per maneuver for ∇J_T and the information M."""
    curvature = "gauss-newton"
    curvature_label = "Gauss–Newton information of the simulated outputs"

    def __init__(self, problem, options):
        from idbench.smoother import pattern_matrices
        super().__init__(problem, options)
        refuse_noise_parameters(problem, "output-error", "output error has no process noise "
                                "and holds R at the model's value")
        model = problem.model
        self.n, self.est = model.n, bool(options["estimate_initial_state"])
        self.mans, self.alphas = problem.dataset.maneuvers, problem.dataset.weights
        self.pats, self.Rts = [], []
        self.no_w = (np.zeros((self.n, 0)), np.zeros((0, 0)),    # Γw, Q⁻¹, w: q = 0
                     [np.zeros((max(man.N - 1, 0), 0)) for man in self.mans])
        self.xs = [np.empty((man.N, self.n)) for man in self.mans]   # simulated states
        for man in self.mans:
            pat, masks = man.patterns
            _, _, Rt = pattern_matrices(np.zeros((man.z.shape[1], self.n)), model.R, masks)
            self.pats.append(pat)
            self.Rts.append(np.ascontiguousarray(Rt))
        if self.est:
            self.extra_names = tuple(f"x0[{j}].{s}" for j in range(len(self.mans))
                                     for s in model.states)
        self.x0_prior = (problem.P0inv if self.est and problem.P0inv is not None
                         and not problem.x0_known else None)
        sys0 = model.system(model.theta0)
        self.noise_note = ("" if not np.any(sys0.Gamma_w @ sys0.Q @ sys0.Gamma_w.T) else
                           "; warning: the model's process noise (Gamma_w Q Gamma_wᵀ ≠ 0) is "
                           "not modeled by output-error, and its CRBs assume white residuals "
                           "(too small when that noise matters): filter-error-ml or "
                           "smoothing-ml model it")
        self.note = self.noise_note
        used = set().union(*(ex.names for key, mat in model.matrices.items()
                             if key not in ("Gamma_w", "B_w") for _, _, ex in mat.entries))
        unused = [name for name in model.names if name not in used]
        if unused:
            raise InputError(model.source, f"parameters.{unused[0]}",
                             "enters only the process-noise matrix (Gamma_w / B_w): output "
                             "error has no process noise and no information on it")

    def extra_start(self):
        return np.concatenate([np.zeros(0)] + [self.problem.x0bar] * (len(self.mans)
                                                                        if self.est else 0))

    def full(self, x):
        if np.size(x) not in (self.p, self.size):
            raise InputError("option", "theta", f"{np.size(x)} values, expected {self.p} "
                             f"(or {self.size} with the initial states)")
        return super().full(x)

    def x0(self, phi, j):
        o = self.p + j * self.n
        return phi[o:o + self.n].copy() if self.est else np.array(self.problem.x0bar, float)

    def x0_term(self, phi):
        """½Σ_j α_j(x_0j−x̄_0)ᵀP_0⁻¹(x_0j−x̄_0), its gradient and information (estimated x_0)."""
        J, g, M = 0.0, np.zeros(self.size), np.zeros((self.size, self.size))
        for j, a in enumerate(self.alphas if self.x0_prior is not None else ()):
            o = slice(self.p + j * self.n, self.p + (j + 1) * self.n)
            d = phi[o] - self.problem.x0bar
            J += 0.5 * a * float(d @ self.x0_prior @ d)
            g[o], M[o, o] = a * self.x0_prior @ d, a * self.x0_prior
        return J, g, M

    def trial(self, x):
        """J_T at φ (simulations only; one ``simulation`` pass per maneuver)."""
        from idbench.kernels import propagate_cost
        pr, phi = self.problem, np.array(x, dtype=float)
        s = pr.model.system(phi[:self.p])
        J = pr.prior_term(phi[:self.p])[0] + self.x0_term(phi)[0]
        for j, (man, a) in enumerate(zip(self.mans, self.alphas)):
            J += a * propagate_cost(s.Phi, s.Gamma_u, self.no_w[0], s.H, s.D, self.no_w[1],
                                    self.Rts[j], self.pats[j], man.u, man.z, self.x0(phi, j),
                                    self.no_w[2][j], self.xs[j])
            pr.passes["simulation"] += 1
        if not math.isfinite(J):
            raise ObjectiveError("cost not finite")
        return Point(phi, float(J))

    def evaluate(self, x, curvature=True):
        """(J_T, ∇J_T, M) at φ: one simulation + sensitivity sweep per maneuver."""
        from idbench.kernels import simulate_sensitivity
        pr, p, n = self.problem, self.p, self.n
        phi = np.array(x.x if isinstance(x, Point) else x, dtype=float)
        theta = phi[:p]
        s, jac = pr.model.system(theta, jacobians=True)
        J, gp = pr.prior_term(theta)
        Jx, g, M = self.x0_term(phi)
        J += Jx
        g[:p] += gp
        M[:p, :p] += np.diag(pr.prior_weight)
        P = p + (n if self.est else 0)

        def pad(d, extra):
            return np.ascontiguousarray(np.concatenate([d, np.zeros((P - p,) + extra)]))

        dPhi, dGu = pad(jac["Phi"], (n, n)), pad(jac["Gamma_u"], s.Gamma_u.shape)
        dH, dD = pad(jac["H"], s.H.shape), pad(jac["D"], s.D.shape)
        act = np.concatenate([_activity(jac, p), np.zeros(P - p, dtype=np.int64)])
        dx0 = np.zeros((P, n))
        dx0[p:] = np.eye(n)[:P - p]
        gl, Ml = np.zeros(P), np.zeros((P, P))
        for j, (man, a) in enumerate(zip(self.mans, self.alphas)):
            c = simulate_sensitivity(s.Phi, s.Gamma_u, s.H, s.D, dPhi, dGu, dH, dD, act,
                                     self.Rts[j], self.pats[j], man.u, man.z, self.x0(phi, j),
                                     dx0, gl, Ml, np.empty(man.z.shape))
            pr.passes["simulation"] += 1
            pr.passes["sensitivity"] += P
            J += a * c
            idx = np.concatenate([np.arange(p), p + j * n + np.arange(P - p)])
            g[idx] += a * gl
            M[np.ix_(idx, idx)] += a * Ml
        if not (math.isfinite(J) and np.all(np.isfinite(g)) and np.all(np.isfinite(M))):
            raise ObjectiveError("cost or sensitivities not finite")
        return Point(phi, float(J), g, 0.5 * (M + M.T))

    def step(self, point, d, alpha):
        """The trial θ + αd (clipped to the bounds against rounding). d = 0 (∇J = 0, or every
        parameter held on a bound) would only repeat the current point: no simulation."""
        if not np.any(d):
            raise ObjectiveError("the Gauss–Newton step is zero")
        return self.trial(np.clip(point.x + alpha * d, *self.bounds()))

    def initial_states(self, point):
        return tuple(self.x0(point.x, j) for j in range(len(self.mans)))

    def _residual_scale(self, point):
        """(s, prior part of ∇J, prior part of M) with s = 2J_data / Σ_j α_j m_j (R̂ = s·R,
        m_j the scalar measurements); s None with ``crb=model`` or a zero residual."""
        pr = self.problem
        Jx, gx, Mx = self.x0_term(point.x)
        Jp, gp = pr.prior_term(point.x[:self.p])
        g_prior, M_prior = gx.copy(), Mx.copy()
        g_prior[:self.p] += gp
        M_prior[:self.p, :self.p] += np.diag(pr.prior_weight)
        count = sum(a * float(np.count_nonzero(man.mask))
                    for man, a in zip(self.mans, self.alphas))
        s = 2.0 * (point.cost - Jp - Jx) / max(count, 1.0)
        if self.options.get("crb") == "model" or not s > 0:
            s = None
        return s, g_prior, M_prior

    def final_curvature(self, point):
        """The CRB's information with the residual covariance estimated, not assumed: the
        data part of M divided by s (:meth:`_residual_scale`): the model's R sets only the
        relative weights of the outputs."""
        s, _, M_prior = self._residual_scale(point)
        if s is None:
            return point.curvature
        self.note = (f"; CRB with the residual covariance estimated: R̂ = {s:.3g}·R (the "
                     "model's R sets the relative output weights)" + self.noise_note)
        return (point.curvature - M_prior) / s + M_prior

    def final_gradient(self, point):
        """The gradient of the same cost (data part divided by s), so that the judge's
        Newton step is the iterations' one and only its CRB units carry R̂."""
        s, g_prior, _ = self._residual_scale(point)
        return point.gradient if s is None else (point.gradient - g_prior) / s + g_prior


class OutputError(Method):
    name = "output-error"
    summary = ("output error: Gauss–Newton on the deterministic simulation (no process "
               "noise), output sensitivities, step halving")
    driver = "gauss-newton"
    options = {
        "estimate_initial_state": Option(bool, False, "estimate each maneuver's x0 as n "
                                         "extra parameters (else x0 = the model's mean)"),
        "crb": Option(str, "residual", "CRB with the residual covariance estimated (R̂ = s·R) "
                      "or with the model's R assumed", ("residual", "model")),
    }

    def objective(self, problem, options):
        return OutputErrorObjective(problem, options)
