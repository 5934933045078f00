"""Equation error on the engine: the model's structure, the reconstructed states and the
regression rows (docs/methods.md §11), for idbench/methods/equation_error.py.

:class:`Structure` analyses the model once: measured states (an output whose H row has one
nonzero entry, or ``state_outputs``), the measurement parameters φ in those H and D rows,
the unmeasured input-driven states U (``unmeasured=simulate``: simulated from x̄_0 at the
start values of their parameters, which are held; continuous time with their exact window
means, Van Loan 1978), the parameters ψ of the regressed rows (affine), and those rows:
each measured state's equation in the units of its output (times its scale H_ij, so that a
scale factor cannot shrink the residual to zero; central difference and trapezoid in
continuous time) and every other output row holding parameters. :func:`build` makes the
rows at θ (``regression`` += 1 per maneuver, ``simulation`` += 1 per maneuver per new
simulation of U); the residual is e = t − Xψ, solved by :func:`weighted_lstsq`.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .errors import InputError
from .expr import ExprError, affine_form
from .linalg import spd_solve

GRAM_COND = 1e6     # normal equations (equilibrated, Cholesky) below this condition, else SVD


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


class Structure:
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


def moving_average(a, h):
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
        y, xr, ur = (moving_average(a, st.smooth) for a in (y, xr, ur))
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
