"""Equation error: least squares on the measured states and their derivatives
(docs/methods.md §11; Klein & Morelli 2006, ch. 5; Jategaonkar 2015, ch. 6).

:class:`_Structure` analyses the model once: measured states (an output whose H row has one
nonzero entry, or ``state_outputs``), the measurement parameters φ in those H and D rows,
the unmeasured input-driven states U (``unmeasured=simulate``: simulated from x̄_0 at the
start values of their parameters, which are held; continuous time with their exact window
means, Van Loan 1978), the parameters ψ of the regressed rows (affine), and those rows:
each measured state's equation in the units of its output (times its scale H_ij, so that a
scale factor cannot shrink the residual to zero; central difference and trapezoid in
continuous time) and every other output row holding parameters. :func:`build` makes the
rows at θ; the residual is e = t − Xψ.

Cost (:class:`EquationErrorObjective`, so ``evaluate`` is the generic one): J(θ) =
½ Σ_rows w_r Σ_k α_j e_r,k² + ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0), w_r = 1/s_r² fixed by an unweighted fit at
the start values (two-stage feasible GLS); ∇J exact in ψ, central differences in φ and the
held parameters. Fit: one linear least squares in ψ, φ by variable projection (Golub &
Pereyra 1973; scipy.optimize.least_squares with ψ = ψ̂(φ) eliminated); CRB sqrt(diag(M⁻¹)),
M = ∂eᵀW∂e + Θ⁻¹ over ψ and φ with w_r re-estimated at θ̂; the result by
idbench.driver.build_result (one iteration). Bounds are not enforced.

Passes (measured): ``regression`` += 1 per maneuver per build of the rows, ``simulation``
+= 1 per maneuver per simulation of U (cached per held values: a central difference in a
held parameter simulates again); one evaluation: 2 + 2·(φ and held) builds per maneuver.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from idbench.driver import Objective, Point, Run, build_result
from idbench.errors import InputError
from idbench.expr import ExprError, affine_form
from idbench.linalg import spd_solve
from idbench.method import Method, Option
from idbench.optimize import crb_from_information
from idbench.result import Iteration

FD_STEP = 1e-6
GRAM_COND = 1e6     # normal equations (equilibrated, Cholesky) below this condition, else SVD
CRB_METHOD = "least-squares information ∂eᵀW∂e, weights re-estimated at θ̂"


def weighted_lstsq(A, b):
    """argmin ‖Aψ − b‖: Cholesky of the column-equilibrated normal equations when their
    condition is below GRAM_COND (error ≲ ε·cond), otherwise LAPACK's SVD solver."""
    if A.shape[1] == 0:
        return np.zeros(0)
    d = np.sqrt(np.einsum("ij,ij->j", A, A))
    d[d == 0] = 1.0
    As = A / d
    G = As.T @ As
    ev = np.linalg.eigvalsh(G)
    if ev[0] > 0 and ev[-1] < GRAM_COND * ev[0]:
        return spd_solve(G, As.T @ b) / d
    return np.linalg.lstsq(A, b, rcond=None)[0]


class _Structure:
    """θ-independent analysis: measured and simulated states, φ/ψ/held, the regressed rows."""

    def __init__(self, problem, options):
        model = self.model = problem.model
        self.problem, src = problem, model.source
        self.src, self.cont = src, model.time == "continuous"
        dyn = self.dyn = ("A", "B") if self.cont else ("Phi", "Gamma_u")
        mats, n, names, ny = model.matrices, model.n, model.names, len(model.outputs)

        def nonzero(key):
            nz = mats[key].constant != 0
            for r, c, _ in mats[key].entries:
                nz[r, c] = True
            return nz

        def params(key, rows=None):
            return set().union(*[ex.names for r, _, ex in mats[key].entries
                                 if rows is None or r in rows])

        nzA, nzB, nzH, nzD = (nonzero(k) for k in (*dyn, "H", "D"))
        meas = self.meas = {}
        spec = options["state_outputs"].strip()
        for pair in spec.split(",") if spec else ():
            if "=" not in pair:
                raise InputError("option", "state_outputs", f"{pair!r} is not STATE=OUTPUT")
            st, out = (s.strip() for s in pair.split("=", 1))
            if st not in model.states or out not in model.outputs:
                raise InputError("option", "state_outputs", f"unknown state or output in {pair!r}")
            j, i = model.states.index(st), model.outputs.index(out)
            if list(np.flatnonzero(nzH[i])) != [j]:
                raise InputError(src, f"matrices.H[{i}]", f"output {out!r} must measure "
                                 f"state {st!r} alone (one nonzero H entry, in its column)")
            meas[j] = i
        for i in range(0 if spec else ny):
            cols = np.flatnonzero(nzH[i])
            if cols.size == 1 and int(cols[0]) not in meas:
                meas[int(cols[0])] = i
        H0 = written_values(model, model.theta0)["H"]
        for j, i in meas.items():
            if H0[i, j] == 0.0:
                raise InputError(src, f"matrices.H[{i}][{j}]", "is zero at the start values: "
                                 f"state {model.states[j]!r} cannot be reconstructed from "
                                 f"output {model.outputs[i]!r}")
        U = self.U = [j for j in range(n) if j not in meas]
        if U and options["unmeasured"] == "error":
            raise InputError(src, "outputs", "states " + ", ".join(model.states[j] for j in U)
                             + " are measured by no output (a row of H with one nonzero entry):"
                             " equation error needs every state measured (unmeasured=simulate "
                             "reconstructs input-driven ones)")
        noise = "B_w" if self.cont else "Gamma_w"
        nzW = nonzero(noise) if U else None
        for r in U:
            for c in np.flatnonzero(nzA[r]):
                if int(c) in meas:
                    raise InputError(src, f"matrices.{dyn[0]}[{r}][{c}]", f"unmeasured state "
                                     f"{model.states[r]!r} depends on the measured state "
                                     f"{model.states[c]!r}: equation error cannot reconstruct "
                                     "it (measure it, or state_outputs=...)")
            if nzW[r].any():
                raise InputError(src, f"matrices.{noise}[{r}]", f"unmeasured state "
                                 f"{model.states[r]!r} is driven by process noise: equation "
                                 "error cannot reconstruct it")
        held = params(dyn[0], set(U)) | params(dyn[1], set(U)) if U else set()
        recon, other = set(meas.values()), set(range(ny)) - set(meas.values())
        phi = params("H", recon) | params("D", recon)
        elsewhere = (params(dyn[0], set(meas)) | params(dyn[1], set(meas)) | params("H", other)
                     | params("D", other) | phi)
        for name in sorted(held & elsewhere):
            raise InputError(src, f"parameters.{name}", "enters both the equations of the "
                             "unmeasured (simulated) states, where it is held at its start "
                             "value, and other equations: not supported by equation error")
        psi = [nm for nm in names if nm not in phi and nm not in held]
        self.phi_idx, self.held_idx, self.psi_idx = (
            np.array([i for i, nm in enumerate(names) if nm in group], dtype=np.int64)
            for group in (phi, held, set(psi)))
        dep = {j: bool(params("H", {i}) | params("D", {i})) for j, i in meas.items()}
        self.rows, self.row_nz = [], []     # rows: ("state", r) or ("output", i)
        for kind, i, nz, nzu, keys in ([("state", r, nzA, nzB, dyn) for r in sorted(meas)]
                                       + [("output", i, nzH, nzD, ("H", "D"))
                                          for i in sorted(other)]):
            cols = [int(c) for c in np.flatnonzero(nz[i])] + ([i] if kind == "state" else [])
            if params(keys[0], {i}) | params(keys[1], {i}) or any(dep.get(c, False)
                                                                  for c in cols):
                self.rows.append((kind, i))
                self.row_nz.append((np.flatnonzero(nz[i]), np.flatnonzero(nzu[i])))
        used, psi_set = set(), set(psi)
        for kind, i in self.rows:
            for key in dyn if kind == "state" else ("H", "D"):
                for r, c, ex in mats[key].entries:
                    if r == i:
                        used |= ex.names
                        if ex.names & psi_set and affine_form(ex) is None:
                            raise InputError(src, f"matrices.{key}[{r}][{c}]", f"parameter "
                                             f"{sorted(ex.names & psi_set)[0]!r} enters "
                                             "non-affinely: equation error needs the "
                                             "parameters of the regressed equations affine "
                                             "(or measurement scale factors and biases)")
        for name in psi:
            if name not in used:
                where = ("only the process-noise matrix" if name in params(noise)
                         else "no equation that equation error can regress")
                raise InputError(src, f"parameters.{name}", f"enters {where}: equation error "
                                 "has no information on it")
        ev = model.evaluate(model.theta0)      # constant derivatives of the matrices w.r.t. ψ
        self.coef = {k: ev.jacobian(k, model.p)[self.psi_idx] for k in (*dyn, "H", "D")}
        if self.cont and any(man.N < 3 for man in problem.dataset.maneuvers):
            raise InputError(src, "dt", "central differences need at least 3 samples")
        self.smooth, self.sim_cache = int(options["smooth"]), {}
        if self.smooth < 0:
            raise InputError("option", "smooth", "must be ≥ 0")
        self.nonlinear_idx = np.concatenate([self.phi_idx, self.held_idx])


def _moving_average(a, h):
    if h == 0 or a.shape[0] == 0:
        return a
    w = 2 * h + 1
    if a.shape[0] < w:
        return a[:0]
    c = np.cumsum(np.vstack([np.zeros((1,) + a.shape[1:]), a]), axis=0)
    return (c[w:] - c[:-w]) / w


def reconstruct(st, man, values):
    """States (N, n) from the measurements (NaN where missing) and, for the unmeasured set U,
    from the simulation of their own equations; with them (continuous time) the exact
    interval means (1/dt)∫_{t_k}^{t_k+1} x_U dt, (N−1, |U|), else None."""
    pr, x, means = st.problem, np.full((man.N, st.model.n), np.nan), None
    for j, i in st.meas.items():
        col = (man.z[:, i] - man.u @ values["D"][i]) / values["H"][i, j]
        x[:, j] = np.where(man.mask[:, i], col, np.nan)
    if st.U:
        U = np.array(st.U)
        A, B = values[st.dyn[0]][np.ix_(U, U)], values[st.dyn[1]][U]
        key = (id(man), A.tobytes(), B.tobytes())
        if key not in st.sim_cache:   # the simulated states depend on the held values only
            st.sim_cache[key] = simulate_unmeasured(st, A, B, man.u, pr.x0bar[U])
            pr.passes["simulation"] += 1
        x[:, U], means = st.sim_cache[key]
    if pr.x0_known:
        x[0] = pr.x0bar
    return x, means


def simulate_unmeasured(st, A, B, u, x0):
    """x_U,k+1 = Φ_U x_U,k + Γ_U u_k (ZOH of ẋ_U = A_UU x_U + B_U u, or the discrete rows);
    continuous time: also the interval means from one expm of the integrator-augmented
    system, expm([[0, I, 0], [0, A, B], [0, 0, 0]]·dt) (Van Loan 1978)."""
    N, k, nu = u.shape[0], A.shape[0], u.shape[1]
    Phi, Gu = A, B
    if st.cont:
        dt = st.model.dt
        E = np.zeros((2 * k + nu, 2 * k + nu))
        E[:k, k:2 * k] = np.eye(k)
        E[k:2 * k, k:2 * k], E[k:2 * k, 2 * k:] = A, B
        E = expm(E * dt)
        Phi, Gu = E[k:2 * k, k:2 * k], E[k:2 * k, 2 * k:]
        Ix, Iu = E[:k, k:2 * k] / dt, E[:k, 2 * k:] / dt
    xu = np.empty((N, k))
    xu[0] = x0
    for t in range(N - 1):
        xu[t + 1] = Phi @ xu[t] + Gu @ u[t]
    return xu, xu[:-1] @ Ix.T + u[:-1] @ Iu.T if st.cont else None


def written_values(model, theta):
    """The matrices as written in the model file at θ (no discretization: no expm)."""
    named = dict(zip(model.names, (float(t) for t in theta)))
    try:
        return {k: mat.evaluate(named)[0] for k, mat in model.matrices.items()}
    except ExprError as exc:  # e.g. a division by zero at this θ
        raise FloatingPointError(str(exc)) from None


def build(st, theta):
    """Regression rows at θ: targets t, ψ-regressors X, row-group id and weight α per row;
    the residual is e = t − Xψ (module docstring)."""
    pr, dyn = st.problem, st.dyn
    tilde = np.array(theta, dtype=float)
    tilde[st.psi_idx] = 0.0          # ψ-free part of every regressed entry (affine in ψ)
    values = written_values(st.model, tilde)
    ts, Xs, gs, als = [], [], [], []
    for man, alpha in zip(pr.dataset.maneuvers, pr.dataset.weights):
        x, means = reconstruct(st, man, values)
        pr.passes["regression"] += 1
        u = man.u
        if st.cont:
            y = (x[2:] - x[:-2]) / (2.0 * st.model.dt)
            xr = 0.25 * (x[:-2] + 2.0 * x[1:-1] + x[2:])
            if means is not None:     # simulated states: the exact window means
                xr[:, st.U] = 0.5 * (means[:-1] + means[1:])
            ur = 0.5 * (u[:-2] + u[1:-1])
        else:
            y, xr, ur = x[1:], x[:-1], u[:-1]
        y, xr, ur = (_moving_average(a, st.smooth) for a in (y, xr, ur))
        for g, ((kind, i), (cx, cu)) in enumerate(zip(st.rows, st.row_nz)):
            ka, kb = dyn if kind == "state" else ("H", "D")
            A, B, CA, CB = values[ka][i], values[kb][i], st.coef[ka][:, i], st.coef[kb][:, i]
            if kind == "state":
                scale, lhs, X_, U_ = values["H"][st.meas[i], i], y[:, i], xr, ur
            else:
                scale, lhs, X_, U_ = 1.0, np.where(man.mask[:, i], man.z[:, i], np.nan), x, u
            ok = np.isfinite(lhs) & np.all(np.isfinite(X_[:, cx]), axis=1)
            if not ok.any():
                continue
            Xc, Uc = np.nan_to_num(X_[ok][:, cx]), U_[ok][:, cu]
            t = scale * (lhs[ok] - Xc @ A[cx] - Uc @ B[cu])
            ts.append(t)
            Xs.append((scale * (Xc @ CA[:, cx].T + Uc @ CB[:, cu].T)).reshape(t.size,
                                                                            st.psi_idx.size))
            gs.append(np.full(t.size, g))
            als.append(np.full(t.size, alpha))
    if not ts:
        raise InputError(st.src, "outputs", "no sample is complete for any regressed equation")
    return (np.concatenate(ts), np.vstack(Xs), np.concatenate(gs).astype(np.int64),
            np.concatenate(als))


class EquationErrorObjective(Objective):
    """J(θ) of the regression rows with the weights w_r of the first stage; ∇J exact in ψ,
    central differences in φ and the held parameters."""
    cost_floor = 0.0

    def __init__(self, problem, options):
        super().__init__(problem, options)
        self.st, self.weights = _Structure(problem, options), None

    def group_variances(self, e, g, a):
        G = len(self.st.rows)
        num = np.bincount(g, weights=a * e * e, minlength=G)
        den = np.bincount(g, weights=a, minlength=G)
        return np.where(den > 0, num / np.maximum(den, 1e-300), 1.0)

    def stage_one(self):
        """w_r = 1/s_r² from the unweighted least squares at the start values."""
        if self.weights is None:
            t, X, g, a = build(self.st, self.problem.model.theta0)
            sw = np.sqrt(a)
            e = t - X @ weighted_lstsq(X * sw[:, None], t * sw)
            G = len(self.st.rows)
            scale2 = np.bincount(g, weights=a * t * t, minlength=G) / np.maximum(
                np.bincount(g, weights=a, minlength=G), 1e-300)
            self.weights = 1.0 / np.maximum(self.group_variances(e, g, a), 1e-28 * scale2 + 1e-300)
        return self.weights

    def solve_psi(self, theta, data=None):
        """ψ̂ minimizing J at fixed φ and held values; returns (θ with ψ̂, data)."""
        st, pr = self.st, self.problem
        t, X, g, a = data if data is not None else build(st, theta)
        sw = np.sqrt(a * self.stage_one()[g])
        A, rhs = X * sw[:, None], t * sw
        w = pr.prior_weight[st.psi_idx]
        keep = w > 0
        if keep.any():
            sq, mu = np.sqrt(w[keep]), pr.prior_mean[st.psi_idx][keep]
            P = np.zeros((keep.sum(), st.psi_idx.size))
            P[np.arange(keep.sum()), np.flatnonzero(keep)] = sq
            A, rhs = np.vstack([A, P]), np.concatenate([rhs, sq * mu])
        out = np.array(theta, dtype=float)
        if st.psi_idx.size:
            out[st.psi_idx] = weighted_lstsq(A, rhs)
        return out, (t, X, g, a)

    def residual_vector(self, theta, data=None):
        """√(α w) e and the prior rows of all parameters: J = ½‖·‖²."""
        t, X, g, a = data if data is not None else build(self.st, theta)
        e = t - X @ np.asarray(theta)[self.st.psi_idx]
        prior = np.sqrt(self.problem.prior_weight) * (np.asarray(theta) - self.problem.prior_mean)
        return np.concatenate([np.sqrt(a * self.stage_one()[g]) * e, prior])

    def cost(self, theta, data=None):
        r = self.residual_vector(theta, data)
        return 0.5 * float(r @ r)

    def trial(self, x):
        return Point(np.asarray(x, dtype=float), self.cost(np.asarray(x, dtype=float)))

    def evaluate(self, x, curvature=True):
        """J(θ), ∇J(θ): exact in ψ (−XᵀWe + prior), central differences in φ and held."""
        st, pr = self.st, self.problem
        theta = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        data = t, X, g, a = build(st, theta)
        e = t - X @ theta[st.psi_idx]
        J = self.cost(theta, data)
        grad = pr.prior_weight * (theta - pr.prior_mean)
        grad[st.psi_idx] += -X.T @ (a * self.stage_one()[g] * e)
        for i in st.nonlinear_idx:
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            grad[i] = (self.cost(up) - self.cost(dn)) / (2.0 * step)
        return Point(theta, J, grad)

    def information(self, theta):
        """M = ∂eᵀW∂e + Θ⁻¹ over ψ and φ at θ, w re-estimated from the residuals at θ
        (∂e/∂ψ = −X exactly; ∂e/∂φ by central differences); (M, their indices)."""
        st, pr = self.st, self.problem
        t, X, g, a = build(st, theta)
        w = a / np.maximum(self.group_variances(t - X @ theta[st.psi_idx], g, a)[g], 1e-300)
        est = np.concatenate([st.psi_idx, st.phi_idx])
        Jac = np.zeros((t.size, est.size))
        Jac[:, :st.psi_idx.size] = -X
        for col, i in enumerate(st.phi_idx, start=st.psi_idx.size):
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            (tu, Xu, _, _), (td, Xd, _, _) = build(st, up), build(st, dn)
            Jac[:, col] = ((tu - Xu @ up[st.psi_idx]) - (td - Xd @ dn[st.psi_idx])) / (2 * step)
        M = Jac.T @ (w[:, None] * Jac) + np.diag(pr.prior_weight[est])
        return 0.5 * (M + M.T), est

    def initial_states(self, point):
        """x̂_0 of every maneuver (reconstructed; x̄_0 where not), kept by ``fit``."""
        return point.data or ()


class EquationError(Method):
    name = "equation-error"
    summary = ("equation error: least squares of measured state derivatives (next states) "
               "on states and inputs; start values, no optimizer")
    options = {
        "state_outputs": Option(str, "", "which output measures which state, "
                                "\"x1=z1,x2=z2\" (default: outputs whose H row has one nonzero)"),
        "unmeasured": Option(str, "simulate", "unmeasured input-driven states: simulate them "
                             "at the start values of their parameters (held), or refuse",
                             ("simulate", "error")),
        "smooth": Option(int, 0, "half-width h of a (2h+1)-point moving average applied to "
                         "both sides of the regressed equations"),
    }

    def objective(self, problem, options):
        return EquationErrorObjective(problem, options)

    def fit(self, problem, options):
        """One regression (variable projection over φ); the result by build_result."""
        obj = self.objective(problem, options)
        st, model, passes = obj.st, problem.model, problem.passes
        theta0, before = model.theta0.copy(), sum(passes.values())
        start = obj.evaluate(theta0)
        gradient_passes = sum(passes.values()) - before
        trace = [Iteration(0, start.cost, theta0.copy(), start.gradient)]
        message, converged = "linear least squares", True
        theta = theta0.copy()
        if st.phi_idx.size:
            def projected(phi):
                th = theta0.copy()
                th[st.phi_idx] = phi
                return obj.residual_vector(*obj.solve_psi(th))

            sol = least_squares(projected, theta0[st.phi_idx], jac="3-point", method="trf",
                                x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                                max_nfev=max(100, 50 * st.phi_idx.size))
            theta[st.phi_idx], converged = sol.x, bool(sol.success)
            message = (f"variable projection over the measurement parameters "
                       f"({', '.join(model.names[i] for i in st.phi_idx)}): {sol.message}")
        theta, _ = obj.solve_psi(theta)
        end = obj.evaluate(theta)
        trace.append(Iteration(1, end.cost, theta.copy(), end.gradient))
        M, est = obj.information(theta)
        crb = np.full(model.p, math.inf)
        crb[est], ok = crb_from_information(M)
        if not ok:
            message += "; information matrix not positive definite: CRB infinite"
        if st.held_idx.size:
            message += ("; held at start values (they enter only the equations of the "
                        "simulated unmeasured states " + ", ".join(model.states[j] for j in st.U)
                        + "): " + ", ".join(model.names[i] for i in st.held_idx))
        values = written_values(model, theta)
        end.data = tuple(np.where(np.isfinite(x[0]), x[0], problem.x0bar)
                         for x, _ in (reconstruct(st, man, values)
                                      for man in problem.dataset.maneuvers))
        return build_result(self, obj, Run(end, theta, converged, 1, trace, message,
                                           gradient_passes, crb, CRB_METHOD))
