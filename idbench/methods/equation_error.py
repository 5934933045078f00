"""Equation error: least squares on the measured states and their derivatives.

Klein & Morelli, *Aircraft System Identification* (2006), ch. 5; Jategaonkar, *Flight
Vehicle System Identification* (2nd ed. 2015), ch. 6. It needs no optimizer and no
simulation of the measured states, so it is the usual source of start values for the
output- and filter-error methods.

What it covers
--------------
* **Measured states.** Output i measures state j when row i of H has exactly one nonzero
  entry, in column j (auto-detected; the first such output wins; option ``state_outputs``
  = "x1=z1,x2=z2" chooses instead: then only the listed states count as measured). The
  state is reconstructed as x_j = (z_i − D_i u)/H_ij. The entries of those H and D rows may
  hold parameters — scale factors (H_ij = k) and biases (D_i = b) — called the
  *measurement parameters* φ below.
* **Unmeasured states** (option ``unmeasured=simulate``, the default; ``error`` refuses
  them): a set U of unmeasured states whose own equations depend only on themselves and
  the inputs (A_UM = 0, no process noise in their rows) is reconstructed by simulating
  ẋ_U = A_UU x_U + B_U u (ZOH, exact; discrete: Φ_UU, Γu_U) from x̄_0 at the START values of
  the parameters in those rows. Those parameters are *held*: reported at their start values
  with CRB = inf (message lists them). This is how the BO-105 model (scenarios/bo105-3211)
  is handled: the four rotor-lag states x_c are simulated from the known inputs,
  ẋ_c = (δ_c − x_c)/τ_c, at the start τ_c; τ_lon..τ_col are held.
* **Equations regressed**, each in the units of its output (a state row multiplied by its
  measurement scale H_ij, so that a scale factor cannot shrink the residual to zero):
  continuous time, for every measured state r,
      ẋ_r ≈ (x_r,k+1 − x_r,k−1)/(2dt) = A_r x̄_k + B_r ū_k,  x̄_k = (x_k−1 + 2x_k + x_k+1)/4,
      ū_k = (u_k−1 + u_k)/2,
  the central difference is the mean of ẋ over [t_k−1, t_k+1], so with ZOH inputs ū_k is
  exact and the trapezoidal x̄_k is exact where ẋ has a kink (an input step at t_k): the
  error is the trapezoid's, −(dt²/12)·ẍ-terms, O((ω·dt)²) relative for modes ω; the
  simulated states U enter with their exact window means (Van Loan's integral, below), which
  matters for fast ones (BO-105's lags, 1/τ ≈ 25 rad/s at dt = 0.05 s);
  discrete time, x_r,k+1 = Φ_r x_k + Γu_r u_k (exact on noise-free data). Option ``smooth``
  = h applies a centred (2h+1)-point moving average to both sides alike (a linear filter
  commutes with the linear equation, so it stays exact). Every output row that is not used
  to reconstruct a state and that holds parameters (e.g. BO-105's accelerometers
  a_x = X_u u + …) is regressed too: z_i,k = H_i x_k + D_i u_k. Samples with a missing
  value in any quantity a row uses are dropped from that row; with a known x_0 (P_0 = 0)
  x̄_0 is used at k = 0.
* **Parameters.** Those of the regressed rows (not φ, not held) — ψ — must enter affinely
  (InputError naming the matrix entry otherwise); for fixed φ, J is a linear least squares in
  ψ. φ (few: scale factors, biases) are found by variable projection (Golub & Pereyra
  1973): scipy.optimize.least_squares on the residual with ψ = ψ̂(φ) eliminated. Without φ
  the fit is one linear least squares.

Cost: J(θ) = ½ Σ_rows w_r Σ_k α_j e_r,k² + ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0), e = measured − modelled
side of the row; the weights w_r = 1/s_r² are fixed per problem from the residual variances
s_r² of an unweighted fit at the start values (two-stage feasible GLS, Klein & Morelli
ch. 5: it matters only where rows share parameters). CRB: sqrt(diag(M⁻¹)), M = ∂eᵀW∂e + Θ⁻¹ over
ψ and φ at θ̂, with w_r re-estimated from the final residuals (the least-squares covariance
s²(XᵀX)⁻¹ per row; it ignores the coloured residuals, so it is optimistic — Klein &
Morelli ch. 5). Parameter bounds are not enforced.

Accuracy. Exact (to rounding) on noise-free discrete-time data; O((ω·dt)²) on noise-free
continuous-time data. Measurement noise on the regressors biases the estimates towards zero
(errors in variables; process noise does not): on BO-105 (seed 1) L_p comes out −6.75
against −8.55 (M_q −3.35 against −3.50), ``smooth=2`` brings it to −7.48 — start values,
not final estimates.

Not supported (InputError): a state that is neither measured nor reconstructible (field
``outputs`` or the matrix entry coupling it), parameters entering a regressed row
non-affinely, parameters only in the process-noise matrix, parameters entering both a held
row and another equation. For BO-105 this means: the A/B derivatives are estimated from
u v w p q r φ θ and the accelerometers; k_u, k_v, k_w, b_p, b_q as measurement parameters;
the τ_c held (no information on them without measured lag states).

Pass counting: ``regression`` += 1 per maneuver per build of the regression rows,
``simulation`` += 1 per maneuver per reconstruction of unmeasured states. ``evaluate``
makes 2 + 2·(number of φ and held parameters) builds per maneuver (the weights; J and ∇J
in ψ exactly; central differences for the others).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, expm
from scipy.optimize import least_squares

from idbench.errors import InputError
from idbench.expr import ExprError, affine_form
from idbench.method import Method, Option
from idbench.optimize import crb_from_information
from idbench.result import FitResult, Iteration

FD_STEP = 1e-6
GRAM_COND = 1e6     # normal equations (equilibrated, Cholesky) below this condition, else QR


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
        return cho_solve(cho_factor(G), As.T @ b) / d
    return np.linalg.lstsq(A, b, rcond=None)[0]


@dataclass
class _Row:
    """One regressed equation: a state row (kind "state", index r) or an output row."""
    kind: str
    index: int
    label: str


class _Structure:
    """θ-independent analysis of the model (what is measured, which rows, which parameters)."""

    def __init__(self, problem, options):
        model = problem.model
        self.problem, self.model = problem, model
        src = self.src = model.source
        self.cont = model.time == "continuous"
        self.dyn = ("A", "B") if self.cont else ("Phi", "Gamma_u")
        noise = "B_w" if self.cont else "Gamma_w"
        mats = model.matrices
        n, names = model.n, model.names
        self.index = {nm: i for i, nm in enumerate(names)}

        def nonzero(key):
            mat = mats[key]
            nz = mat.constant != 0
            for r, c, _ in mat.entries:
                nz[r, c] = True
            return nz

        def params(key, rows=None):
            out = set()
            for r, _c, ex in mats[key].entries:
                if rows is None or r in rows:
                    out |= ex.names
            return out

        nzA, nzH = nonzero(self.dyn[0]), nonzero("H")
        # -- measured states
        meas = {}
        spec = options["state_outputs"].strip()
        if spec:
            for pair in spec.split(","):
                if "=" not in pair:
                    raise InputError("option", "state_outputs", f"{pair!r} is not STATE=OUTPUT")
                st, out = (s.strip() for s in pair.split("=", 1))
                if st not in model.states or out not in model.outputs:
                    raise InputError("option", "state_outputs",
                                     f"unknown state or output in {pair!r}")
                j, i = model.states.index(st), model.outputs.index(out)
                if list(np.flatnonzero(nzH[i])) != [j]:
                    raise InputError(src, f"matrices.H[{i}]", f"output {out!r} must measure "
                                     f"state {st!r} alone (one nonzero H entry, in its column)")
                meas[j] = i
        else:
            for i in range(len(model.outputs)):
                cols = np.flatnonzero(nzH[i])
                if cols.size == 1 and int(cols[0]) not in meas:
                    meas[int(cols[0])] = i
        self.meas = meas
        H0 = written_values(model, model.theta0)["H"]
        for j, i in meas.items():
            if H0[i, j] == 0.0:
                raise InputError(src, f"matrices.H[{i}][{j}]", "is zero at the start values: "
                                 f"state {model.states[j]!r} cannot be reconstructed from "
                                 f"output {model.outputs[i]!r}")
        U = [j for j in range(n) if j not in meas]
        self.U = U
        if U and options["unmeasured"] == "error":
            raise InputError(src, "outputs", "states " + ", ".join(model.states[j] for j in U)
                             + " are measured by no output (a row of H with one nonzero entry):"
                             " equation error needs every state measured (unmeasured=simulate "
                             "reconstructs input-driven ones)")
        held = set()
        if U:
            Mset = set(meas)
            nzW = nonzero(noise)
            for r in U:
                for c in np.flatnonzero(nzA[r]):
                    if int(c) in Mset:
                        raise InputError(src, f"matrices.{self.dyn[0]}[{r}][{c}]",
                                         f"unmeasured state {model.states[r]!r} depends on the "
                                         f"measured state {model.states[c]!r}: equation error "
                                         "cannot reconstruct it (measure it, or "
                                         "state_outputs=...)")
                if nzW[r].any():
                    raise InputError(src, f"matrices.{noise}[{r}]",
                                     f"unmeasured state {model.states[r]!r} is driven by "
                                     "process noise: equation error cannot reconstruct it")
            held = params(self.dyn[0], set(U)) | params(self.dyn[1], set(U))
        # -- measurement parameters φ (rows of H, D that reconstruct states)
        recon_rows = set(meas.values())
        phi = params("H", recon_rows) | params("D", recon_rows)
        elsewhere = (params(self.dyn[0], set(meas)) | params(self.dyn[1], set(meas))
                     | params("H", set(range(len(model.outputs))) - recon_rows)
                     | params("D", set(range(len(model.outputs))) - recon_rows) | phi)
        for name in sorted(held & elsewhere):
            raise InputError(src, f"parameters.{name}", "enters both the equations of the "
                             "unmeasured (simulated) states, where it is held at its start "
                             "value, and other equations: not supported by equation error")
        psi = [nm for nm in names if nm not in phi and nm not in held]
        self.phi_idx = np.array([self.index[nm] for nm in names if nm in phi], dtype=np.int64)
        self.held_idx = np.array([self.index[nm] for nm in names if nm in held], dtype=np.int64)
        self.psi_idx = np.array([self.index[nm] for nm in psi], dtype=np.int64)
        # -- regressed rows
        dep = {j: bool(params("H", {i}) | params("D", {i})) for j, i in meas.items()}
        nzB, nzHall = nonzero(self.dyn[1]), nzH
        rows = []
        for r in sorted(meas):
            has = params(self.dyn[0], {r}) | params(self.dyn[1], {r})
            cols = [int(c) for c in np.flatnonzero(nzA[r])] + [r]
            if has or any(dep.get(c, False) for c in cols):
                rows.append(_Row("state", r, f"{self.dyn[0]} row {model.states[r]}"))
        for i in range(len(model.outputs)):
            if i in recon_rows:
                continue
            has = params("H", {i}) | params("D", {i})
            cols = [int(c) for c in np.flatnonzero(nzHall[i])]
            if has or any(dep.get(c, False) for c in cols):
                rows.append(_Row("output", i, f"output {model.outputs[i]}"))
        self.rows = rows
        self.sim_cache = {}
        used = set()
        psi_set = set(psi)
        for row in rows:
            keys = self.dyn if row.kind == "state" else ("H", "D")
            for key in keys:
                for r, c, ex in mats[key].entries:
                    if r != row.index:
                        continue
                    used |= ex.names
                    bad = ex.names & psi_set
                    if bad and affine_form(ex) is None:
                        raise InputError(src, f"matrices.{key}[{r}][{c}]",
                                         f"parameter {sorted(bad)[0]!r} enters non-affinely: "
                                         "equation error needs the parameters of the regressed "
                                         "equations affine (or measurement scale factors and "
                                         "biases)")
        for name in psi:
            if name not in used:
                where = ("only the process-noise matrix" if name in params(noise)
                         else "no equation that equation error can regress")
                raise InputError(src, f"parameters.{name}", f"enters {where}: equation error "
                                 "has no information on it")
        self.row_nz = []
        for row in rows:
            if row.kind == "state":
                self.row_nz.append((np.flatnonzero(nzA[row.index]), np.flatnonzero(nzB[row.index])))
            else:
                self.row_nz.append((np.flatnonzero(nzH[row.index]),
                                    np.flatnonzero(nonzero("D")[row.index])))
        # constant derivatives of the written matrices with respect to ψ
        ev = model.evaluate(model.theta0)
        self.coef = {k: ev.jacobian(k, model.p)[self.psi_idx] for k in (*self.dyn, "H", "D")}
        if self.cont and any(man.N < 3 for man in problem.dataset.maneuvers):
            raise InputError(src, "dt", "central differences need at least 3 samples")

    @property
    def nonlinear_idx(self):
        return np.concatenate([self.phi_idx, self.held_idx])


def _moving_average(a, h):
    if h == 0 or a.shape[0] == 0:
        return a
    w = 2 * h + 1
    if a.shape[0] < w:
        return a[:0]
    c = np.cumsum(np.vstack([np.zeros((1,) + a.shape[1:]), a]), axis=0)
    return (c[w:] - c[:-w]) / w


def reconstruct(st, theta, man, values):
    """States (N, n) from the measurements (x_j = (z_i − D_i u)/H_ij, NaN where missing)
    and, for the unmeasured set U, from the simulation of their own equations; with them
    (continuous time) the exact interval means (1/dt)∫_{t_k}^{t_k+1} x_U dt, (N−1, |U|),
    else None."""
    model, pr = st.model, st.problem
    N, n = man.N, model.n
    x = np.full((N, n), np.nan)
    H, D = values["H"], values["D"]
    for j, i in st.meas.items():
        col = (man.z[:, i] - man.u @ D[i]) / H[i, j]
        x[:, j] = np.where(man.mask[:, i], col, np.nan)
    means = None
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
    if st.cont:
        dt = st.model.dt
        E = np.zeros((2 * k + nu, 2 * k + nu))
        E[:k, k:2 * k] = np.eye(k)
        E[k:2 * k, k:2 * k], E[k:2 * k, 2 * k:] = A, B
        E = expm(E * dt)
        Phi, Gu = E[k:2 * k, k:2 * k], E[k:2 * k, 2 * k:]
        Ix, Iu = E[:k, k:2 * k] / dt, E[:k, 2 * k:] / dt
    else:
        Phi, Gu = A, B
    xu = np.empty((N, k))
    xu[0] = x0
    for t in range(N - 1):
        xu[t + 1] = Phi @ xu[t] + Gu @ u[t]
    means = xu[:-1] @ Ix.T + u[:-1] @ Iu.T if st.cont else None
    return xu, means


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
    model, pr = st.model, st.problem
    theta = np.asarray(theta, dtype=float)
    tilde = theta.copy()
    tilde[st.psi_idx] = 0.0          # ψ-free part of every regressed entry (affine in ψ)
    values = written_values(model, tilde)
    h = st.options_smooth
    ts, Xs, gs, als = [], [], [], []
    for man, alpha in zip(pr.dataset.maneuvers, pr.dataset.weights):
        x, means = reconstruct(st, theta, man, values)
        pr.passes["regression"] += 1
        u = man.u
        if st.cont:
            y = (x[2:] - x[:-2]) / (2.0 * model.dt)
            xr = 0.25 * (x[:-2] + 2.0 * x[1:-1] + x[2:])
            if means is not None:     # simulated states: the exact window means
                xr[:, st.U] = 0.5 * (means[:-1] + means[1:])
            ur = 0.5 * (u[:-2] + u[1:-1])
        else:
            y, xr, ur = x[1:], x[:-1], u[:-1]
        y, xr, ur = (_moving_average(a, h) for a in (y, xr, ur))
        for g, (row, (cx, cu)) in enumerate(zip(st.rows, st.row_nz)):
            if row.kind == "state":
                r = row.index
                A, B = values[st.dyn[0]][r], values[st.dyn[1]][r]
                CA, CB = st.coef[st.dyn[0]][:, r], st.coef[st.dyn[1]][:, r]
                scale = values["H"][st.meas[r], r]
                lhs, X_, U_ = y[:, r], xr, ur
                ok = np.isfinite(lhs) & np.all(np.isfinite(X_[:, cx]), axis=1)
            else:
                i = row.index
                A, B = values["H"][i], values["D"][i]
                CA, CB = st.coef["H"][:, i], st.coef["D"][:, i]
                scale = 1.0
                lhs, X_, U_ = np.where(man.mask[:, i], man.z[:, i], np.nan), x, u
                ok = np.isfinite(lhs) & np.all(np.isfinite(X_[:, cx]), axis=1)
            if not ok.any():
                continue
            Xc = np.nan_to_num(X_[ok][:, cx])
            Uc = U_[ok][:, cu]
            t = scale * (lhs[ok] - Xc @ A[cx] - Uc @ B[cu])
            R = scale * (Xc @ CA[:, cx].T + Uc @ CB[:, cu].T)
            ts.append(t)
            Xs.append(R.reshape(t.size, st.psi_idx.size))
            gs.append(np.full(t.size, g))
            als.append(np.full(t.size, alpha))
    if not ts:
        raise InputError(st.src, "outputs", "no sample is complete for any regressed equation")
    return (np.concatenate(ts), np.vstack(Xs), np.concatenate(gs).astype(np.int64),
            np.concatenate(als))


class _Engine:
    """Costs, projections and derivatives on top of :func:`build`."""

    def __init__(self, problem, options):
        self.st = _Structure(problem, options)
        self.st.options_smooth = int(options["smooth"])
        if self.st.options_smooth < 0:
            raise InputError("option", "smooth", "must be ≥ 0")
        self.problem = problem
        self.theta0 = problem.model.theta0.copy()
        self.weights = None

    def group_variances(self, e, g, a):
        G = len(self.st.rows)
        num = np.bincount(g, weights=a * e * e, minlength=G)
        den = np.bincount(g, weights=a, minlength=G)
        s2 = np.where(den > 0, num / np.maximum(den, 1e-300), 1.0)
        return s2

    def stage_one(self):
        """w_r = 1/s_r² from the unweighted least squares at the start values."""
        if self.weights is not None:
            return self.weights
        t, X, g, a = build(self.st, self.theta0)
        sw = np.sqrt(a)
        psi = weighted_lstsq(X * sw[:, None], t * sw)
        e = t - X @ psi
        s2 = self.group_variances(e, g, a)
        G = len(self.st.rows)
        scale2 = np.bincount(g, weights=a * t * t, minlength=G) / np.maximum(
            np.bincount(g, weights=a, minlength=G), 1e-300)
        self.weights = 1.0 / np.maximum(s2, 1e-28 * scale2 + 1e-300)
        return self.weights

    def prior_rows(self, idx, values):
        pr = self.problem
        w = pr.prior_weight[idx]
        keep = w > 0
        return np.sqrt(w[keep]), pr.prior_mean[idx][keep], keep

    def solve_psi(self, theta, data=None):
        """ψ̂ minimizing J at fixed φ and held values; returns (θ with ψ̂, data)."""
        st = self.st
        t, X, g, a = data if data is not None else build(st, theta)
        sw = np.sqrt(a * self.stage_one()[g])
        A, rhs = X * sw[:, None], t * sw
        sq, mu, keep = self.prior_rows(st.psi_idx, None)
        if keep.any():
            P = np.zeros((keep.sum(), st.psi_idx.size))
            P[np.arange(keep.sum()), np.flatnonzero(keep)] = sq
            A, rhs = np.vstack([A, P]), np.concatenate([rhs, sq * mu])
        out = np.array(theta, dtype=float)
        if st.psi_idx.size:
            out[st.psi_idx] = weighted_lstsq(A, rhs)
        return out, (t, X, g, a)

    def residual_vector(self, theta, data=None):
        """√(α w) e and the prior rows of all parameters: J = ½‖·‖²."""
        st = self.st
        t, X, g, a = data if data is not None else build(st, theta)
        e = t - X @ np.asarray(theta)[st.psi_idx]
        pr = self.problem
        prior = np.sqrt(pr.prior_weight) * (np.asarray(theta) - pr.prior_mean)
        return np.concatenate([np.sqrt(a * self.stage_one()[g]) * e, prior])

    def cost(self, theta, data=None):
        r = self.residual_vector(theta, data)
        return 0.5 * float(r @ r)

    def cost_gradient(self, theta):
        """J(θ), ∇J(θ): exact in ψ (−XᵀWe + prior), central differences in φ and held."""
        st, pr = self.st, self.problem
        theta = np.asarray(theta, dtype=float)
        data = build(st, theta)
        t, X, g, a = data
        w = a * self.stage_one()[g]
        e = t - X @ theta[st.psi_idx]
        J = self.cost(theta, data)
        grad = pr.prior_weight * (theta - pr.prior_mean)
        grad[st.psi_idx] += -X.T @ (w * e)
        for i in st.nonlinear_idx:
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            grad[i] = (self.cost(up) - self.cost(dn)) / (2.0 * step)
        return J, grad

    def information(self, theta):
        """M = ∂eᵀW∂e + Θ⁻¹ over ψ and φ at θ, w re-estimated from the residuals at θ
        (∂e/∂ψ = −X exactly; ∂e/∂φ by central differences)."""
        st, pr = self.st, self.problem
        t, X, g, a = build(st, theta)
        e = t - X @ theta[st.psi_idx]
        s2 = self.group_variances(e, g, a)
        w = a / np.maximum(s2[g], 1e-300)
        est = np.concatenate([st.psi_idx, st.phi_idx])
        Jac = np.zeros((t.size, est.size))
        Jac[:, :st.psi_idx.size] = -X
        for col, i in enumerate(st.phi_idx, start=st.psi_idx.size):
            step = FD_STEP * max(1.0, abs(theta[i]))
            up, dn = theta.copy(), theta.copy()
            up[i] += step
            dn[i] -= step
            tu, Xu, _, _ = build(st, up)
            td, Xd, _, _ = build(st, dn)
            Jac[:, col] = ((tu - Xu @ up[st.psi_idx]) - (td - Xd @ dn[st.psi_idx])) / (2 * step)
        M = Jac.T @ (w[:, None] * Jac) + np.diag(pr.prior_weight[est])
        return 0.5 * (M + M.T), est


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

    def evaluate(self, problem, theta, options):
        eng = _Engine(problem, options)
        try:
            return eng.cost_gradient(np.asarray(theta, dtype=float))
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            return math.inf, None

    def fit(self, problem, options):
        eng = _Engine(problem, options)
        st, model = eng.st, problem.model
        p = model.p
        theta0 = model.theta0.copy()
        J0, g0 = eng.cost_gradient(theta0)
        trace = [Iteration(0, J0, theta0.copy(), g0)]
        message = "linear least squares"
        if st.phi_idx.size:
            def projected(phi):
                th = theta0.copy()
                th[st.phi_idx] = phi
                th, data = eng.solve_psi(th)
                return eng.residual_vector(th, data)

            sol = least_squares(projected, theta0[st.phi_idx], jac="3-point", method="trf",
                                x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                                max_nfev=max(100, 50 * st.phi_idx.size))
            theta = theta0.copy()
            theta[st.phi_idx] = sol.x
            theta, _ = eng.solve_psi(theta)
            converged = bool(sol.success)
            message = (f"variable projection over the measurement parameters "
                       f"({', '.join(model.names[i] for i in st.phi_idx)}): {sol.message}")
        else:
            theta, _ = eng.solve_psi(theta0.copy())
            converged = True
        J, g = eng.cost_gradient(theta)
        trace.append(Iteration(1, J, theta.copy(), g))
        M, est = eng.information(theta)
        crb = np.full(p, math.inf)
        sub, ok = crb_from_information(M)
        crb[est] = sub
        if not ok:
            message += "; information matrix not positive definite: CRB infinite"
        if st.held_idx.size:
            message += ("; held at start values (they enter only the equations of the "
                        "simulated unmeasured states " + ", ".join(model.states[j] for j in st.U)
                        + "): " + ", ".join(model.names[i] for i in st.held_idx))
        values = written_values(model, theta)
        x0s = []
        for man in problem.dataset.maneuvers:
            x, _ = reconstruct(st, theta, man, values)
            x0s.append(np.where(np.isfinite(x[0]), x[0], problem.x0bar))
        nman = len(problem.dataset.maneuvers)
        return FitResult(method=self.name, names=model.names, estimates=theta, crb=crb,
                         cost=J, converged=converged, iterations=1, trace=tuple(trace),
                         passes=dict(problem.passes),
                         gradient_passes=nman * (2 + 2 * st.nonlinear_idx.size),
                         initial_states=tuple(x0s), message=message, options=dict(options))
