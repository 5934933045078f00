"""Filter-error maximum likelihood on the engine: filter passes, innovation covariances,
sensitivities and the information matrix (docs/methods.md §3), for idbench/methods/
filter_error_ml.py.

``filter_pass`` runs the Kalman filter (steady state or exact time varying) on every
maneuver at φ = [θ; x_0 per maneuver] and gives J_T; ``sensitivities`` adds ∇J_T and the
information M of eq. 14 from the sensitivities of every parameter on every maneuver
(analytic: all p in one stacked recursion, docs/methods.md §3, the noise parameters' ∂Q, ∂R
included; or p perturbed filter runs). The method file's docstring states the equations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError

from . import filtering as flt
from .errors import InputError
from .linalg import sym
from .smoother import patterns

CHUNK_DOUBLES = 1 << 23      # bound on the stored sensitivities per chunk (64 MB)
SENS_CHUNK = 128             # samples per chunk of the stacked analytic sensitivities
PERTURB_STEP = 1e-7          # relative forward-difference step of the perturbation variant

FAILURES = (flt.FilterError, LinAlgError, ValueError, FloatingPointError, ZeroDivisionError)
_KEYS = ("Phi", "Gamma_u", "Gamma_w", "H", "D")


@dataclass(frozen=True)
class Settings:
    steady: bool
    analytic: bool
    estimated: bool
    x0_est: bool

    @property
    def exact_tv(self):
        """Time-varying filter weighted by its own Σ_k (not by an estimated R̄)."""
        return not self.steady and not self.estimated


def settings(options):
    """The filter's settings from the options; ``sensitivity`` unset: analytic (the
    stacked sensitivity filters, steady or time varying, noise parameters included)."""
    steady = bool(options.get("steady_state", False))
    sens = options.get("sensitivity") or "analytic"
    return Settings(steady, sens == "analytic",
                    options.get("innovation_covariance") == "estimated",
                    bool(options.get("estimate_initial_state", False)))


class Setup:
    """θ-independent pieces: sizes, measurement patterns, P_0, the x_0 layout."""

    def __init__(self, problem, st):
        model = problem.model
        self.model = model
        self.p, self.n, self.m = model.p, model.n, len(model.outputs)
        self.mans = problem.dataset.maneuvers
        self.alphas = problem.dataset.weights
        self.pats = [patterns(man.mask) for man in self.mans]
        self.x0bar = np.asarray(problem.x0bar, dtype=float)
        n = self.n
        if st.x0_est or problem.x0_known:
            self.P0 = np.zeros((n, n))
        elif problem.P0inv is None:
            if not st.steady:
                raise InputError(model.source, "initial_state.covariance",
                                 "the exact time-varying filter needs a proper P0 (diffuse "
                                 "given); use steady_state=true or estimate_initial_state=true")
            self.P0 = None
        else:
            self.P0 = np.array(model.P0, dtype=float)
        self.x0_prior = problem.P0inv if st.x0_est else None
        self.size = self.p + (n * len(self.mans) if st.x0_est else 0)
        self.st = st

    def x0s(self, phi):
        if not self.st.x0_est:
            return [self.x0bar] * len(self.mans)
        p, n = self.p, self.n
        return [phi[p + j * n:p + (j + 1) * n] for j in range(len(self.mans))]

    def local(self, j):
        """Global indices of the parameters maneuver j's sensitivities are taken for."""
        idx = list(range(self.p))
        if self.st.x0_est:
            idx += [self.p + j * self.n + l for l in range(self.n)]
        return idx


@dataclass
class _Nominal:
    phi: np.ndarray
    system: object
    ss: object
    recs: list
    cost: float


def _system(model, theta):
    try:
        return model.system(theta)
    except InputError as exc:  # an expression that cannot be evaluated at a trial θ
        raise flt.FilterError(exc.message) from None


def _estimate_rbar(setup, recs):
    """Eq. 13 pooled over maneuvers: R̄ = Σ_j α_j Σ_k ν_kν_kᵀ / Σ_j α_j N_j (complete samples)."""
    m = setup.m
    acc, count = np.zeros((m, m)), 0.0
    for (pat, masks), rec, alpha in zip(setup.pats, recs, setup.alphas):
        full = np.flatnonzero(masks.all(axis=1))
        if full.size == 0:
            continue
        v = rec["nu"][pat == full[0]]
        acc += alpha * (v.T @ v)
        count += alpha * v.shape[0]
    if not count > 0:
        raise flt.FilterError("no fully measured sample to estimate R̄ by eq. 13")
    return sym(acc / count)


def filter_pass(problem, setup, phi):
    """One filter pass per maneuver at φ = [θ; x_0s]: the innovations and J_T
    (docs/methods.md §3)."""
    st, model = setup.st, setup.model
    theta = phi[:setup.p]
    x0s = setup.x0s(phi)
    system = _system(model, theta)
    ss = flt.steady_gains(system) if st.steady else None
    recs = []
    for j, man in enumerate(setup.mans):
        pat, masks = setup.pats[j]
        if st.steady:
            K = flt.pattern_gains(ss, system.H, masks)
            xbar, xhat, nu = flt.run_steady_filter(system, K, masks, pat, man.u, man.z, x0s[j])
            rec = {"K": K, "xbar": xbar, "xhat": xhat, "nu": nu}
        else:
            e, S, quad, logdet = flt.run_tv_filter(system, man.mask, man.u, man.z, x0s[j],
                                                   setup.P0)
            rec = {"nu": e, "S": S, "quad": quad, "logdet": logdet}
        problem.passes["filter"] += 1
        recs.append(rec)
    Rbar = _estimate_rbar(setup, recs) if st.estimated else ss.Rbar if st.steady else None
    J, _ = problem.prior_term(theta)
    for j, rec in enumerate(recs):
        pat, masks = setup.pats[j]
        if Rbar is not None:
            Rt, W, logdet_p = flt.pattern_weights(Rbar, masks)
            r = np.empty_like(rec["nu"])
            quad = flt.weigh(Rt, pat, rec["nu"], r)
            counts = np.bincount(pat[pat >= 0], minlength=masks.shape[0]).astype(float)
            cost = quad + 0.5 * float(counts @ logdet_p)
            rec.update(Rt=Rt, W=W, r=r, counts=counts)
        else:
            cost = rec["quad"] + 0.5 * rec["logdet"]
        if setup.x0_prior is not None:
            d = x0s[j] - setup.x0bar
            cost += 0.5 * float(d @ setup.x0_prior @ d)
        J += setup.alphas[j] * cost
    if not math.isfinite(J):
        raise flt.FilterError("cost not finite")
    return _Nominal(np.array(phi, dtype=float), system, ss, recs, float(J))


def _perturbed(setup, theta, system, ss):
    """(δ_i, system, steady state) at θ + δ_i e_i for each θ parameter (−δ_i if + fails)."""
    out = []
    for i in range(setup.p):
        d = PERTURB_STEP * max(1.0, abs(theta[i]))
        for step in (d, -d):
            th = theta.copy()
            th[i] += step
            try:
                sys_i = _system(setup.model, th)
                ss_i = flt.steady_gains(sys_i) if setup.st.steady else None
                break
            except FAILURES:
                sys_i = None
        if sys_i is None:
            raise flt.FilterError(f"filter fails on both sides of parameter {i}")
        out.append((step, sys_i, ss_i))
    return out


def _embedded_blocks(Rbar, masks):
    """R̄_ss embedded per pattern (patterns, m, m)."""
    out = np.zeros((masks.shape[0],) + Rbar.shape)
    for k, sel in enumerate(masks):
        idx = np.flatnonzero(sel)
        out[k][np.ix_(idx, idx)] = Rbar[np.ix_(idx, idx)]
    return out


def information(problem, setup, theta):
    """The eq. 14 information at θ (docs/methods.md §3): one filter pass and the sensitivity
    filters (:func:`sensitivities`); raises one of FAILURES where they cannot be computed."""
    return sensitivities(problem, setup, filter_pass(problem, setup, theta))[1]


def sensitivities(problem, setup, nom, want_info=True):
    """∇J_T and the information M (eq. 14) at nom.phi: p sensitivities per maneuver — the
    analytic ones as one stacked recursion of all p (docs/methods.md §3; ∂Q, ∂R of noise
    parameters in ∂R̄ or ∂Σ_k, the gains and the Riccati derivative), the perturbation
    variant as p perturbed filter runs. With the model's Q, R (innovation_covariance=
    riccati) g is the exact gradient, Σ r_kᵀ∂ν_k − ½Σ r_kᵀ∂R̄r_k + ½Σ tr(R̄⁻¹∂R̄) (R̄ → Σ_k
    when time varying), and M adds ½Σ tr(R̄⁻¹∂_iR̄R̄⁻¹∂_jR̄) to Σ ∂_iνᵀR̄⁻¹∂_jν."""
    st, model = setup.st, setup.model
    p = setup.p
    theta = nom.phi[:p]
    x0s = setup.x0s(nom.phi)
    system, ss = nom.system, nom.ss
    g = np.zeros(setup.size)
    M = np.zeros((setup.size, setup.size))
    _, gp = problem.prior_term(theta)
    g[:p] += gp
    M[:p, :p] += np.diag(problem.prior_weight)
    jac = dP = dRbar = pert = None
    if st.analytic:
        _, jac = model.system(theta, jacobians=True)
        if st.steady:
            dP, dRbar = flt.steady_derivatives(ss, system, jac)
    else:
        pert = _perturbed(setup, theta, system, ss)
    for j, man in enumerate(setup.mans):
        rec = nom.recs[j]
        pat, masks = setup.pats[j]
        locs = setup.local(j)
        Pj = len(locs)
        if st.analytic:
            g_loc, M_loc, dRp = _analytic(st, setup, man, rec, pat, masks, system, ss, jac,
                                          dP, dRbar, x0s[j], Pj, want_info)
        else:
            g_loc, M_loc, dRp = _perturbation(st, setup, man, rec, pat, masks, system, ss,
                                              pert, x0s[j], Pj, want_info)
        problem.passes["sensitivity"] += Pj
        if st.steady and not st.estimated:
            # ∂R̄ terms of the exact gradient and ½N tr(R̄⁻¹∂_iR̄R̄⁻¹∂_jR̄) (docs/methods.md §3)
            npat = masks.shape[0]
            r, counts, Rt = rec["r"], rec["counts"], rec["Rt"]
            Sr = np.zeros((npat, setup.m, setup.m))
            for k in range(npat):
                rr = r[pat == k]
                Sr[k] = rr.T @ rr
            X = np.einsum("kab,ikbc->ikac", Rt, dRp)
            g_loc = g_loc + (-0.5 * np.einsum("ikab,kab->i", dRp, Sr)
                             + 0.5 * np.einsum("k,ikaa->i", counts, X))
            if want_info:
                M_loc = M_loc + 0.5 * np.einsum("k,ikab,jkba->ij", counts, X, X)
        alpha = setup.alphas[j]
        g[locs] += alpha * g_loc
        if want_info:
            M[np.ix_(locs, locs)] += alpha * M_loc
        if setup.x0_prior is not None:
            blk = locs[p:]
            g[blk] += alpha * setup.x0_prior @ (x0s[j] - setup.x0bar)
            M[np.ix_(blk, blk)] += alpha * setup.x0_prior
    if not np.all(np.isfinite(g)):
        raise flt.FilterError("gradient not finite")
    return g, sym(M)


def _chunk(N, doubles_per_sample):
    """Samples per chunk: at most SENS_CHUNK (cache-sized work arrays) and within the
    CHUNK_DOUBLES memory bound."""
    return max(1, min(N, SENS_CHUNK, CHUNK_DOUBLES // max(1, doubles_per_sample)))


def _analytic(st, setup, man, rec, pat, masks, system, ss, jac, dP, dRbar, x0, Pj,
              want_info):
    """(g, M, ∂R̄ per pattern) of one maneuver from the analytic sensitivities of all Pj
    local parameters at once (θ, then this maneuver's x_0 with ∂x̄_0 = e_l)."""
    p, n, m = setup.p, setup.n, setup.m
    npat = masks.shape[0]
    extra = Pj - p
    jac_j = {k: np.concatenate([jac[k], np.zeros((extra,) + jac[k].shape[1:])])
             if extra else jac[k] for k in _KEYS + ("Q", "R") if k in jac}
    dX0 = np.zeros((n, Pj))
    dX0[:, p:] = np.eye(n)[:, :extra]
    dRp = np.zeros((Pj, npat, m, m))
    if st.steady:
        _, dK_t, dR_t = flt.pattern_gains(ss, system.H, masks, dP, jac["H"], dRbar)
        dK = np.zeros((Pj, npat, n, m))
        dK[:p], dRp[:p] = dK_t, dR_t
        chunks = flt.steady_sensitivity_chunks(system, rec["K"], dK, masks, pat, man.mask,
                                               jac_j, man.u, rec["xbar"], rec["xhat"],
                                               rec["nu"], dX0, _chunk(man.N, 5 * n * Pj))
        g_loc, M_loc = flt.weigh_sensitivities(chunks, rec["r"], rec["W"], pat, want_info)
    else:
        w = m * (m + 1) // 2 + 3 * m if want_info and st.exact_tv else m
        g_loc, M_loc = flt.tv_sensitivity_totals(
            system, jac_j, man.mask, pat, man.u, man.z, x0, setup.P0, dX0, want_info,
            _chunk(man.N, w * Pj), None if st.exact_tv else (rec["r"], rec["W"]))
    return g_loc, M_loc, dRp


def _perturbation(st, setup, man, rec, pat, masks, system, ss, pert, x0, Pj, want_info):
    """(g, M, ∂R̄ per pattern) of one maneuver from p perturbed filter runs (forward
    differences), interleaved over time chunks."""
    p, n, m = setup.p, setup.n, setup.m
    N, npat = man.N, masks.shape[0]
    tv = not st.steady
    dx0 = np.zeros((Pj, n))
    steps = np.ones(Pj)
    psys, pK = [system] * Pj, [rec.get("K")] * Pj
    dRp = np.zeros((Pj, npat, m, m))   # steady: ∂R̄_ss per pattern (riccati extras)
    base = _embedded_blocks(ss.Rbar, masks) if st.steady else None
    for i in range(p):
        steps[i], psys[i] = pert[i][0], pert[i][1]
        if st.steady:
            pK[i] = flt.pattern_gains(pert[i][2], psys[i].H, masks)
            dRp[i] = (_embedded_blocks(pert[i][2].Rbar, masks) - base) / steps[i]
    for l in range(Pj - p):
        steps[p + l] = PERTURB_STEP * max(1.0, abs(x0[l]))
        dx0[p + l, l] = steps[p + l]
    xs = np.tile(np.asarray(x0, float), (Pj, 1)) + dx0
    if tv:
        Ps = np.tile(setup.P0, (Pj, 1, 1))
    width = m * (1 + (m if tv else 0))
    B = max(1, min(N, CHUNK_DOUBLES // max(1, (Pj if want_info else 1) * width)))
    eps = np.zeros((Pj, B if want_info else 0, m))
    A = np.zeros((Pj, B if want_info and st.exact_tv else 0, m, m))
    de = np.empty((B, m))
    dS = np.empty((B, m, m)) if tv else None
    buf = ((np.empty((B, n)), np.empty((B, n)), np.empty((B, m))) if st.steady else
           (None, None, np.empty((B, m)), np.empty((B, m, m))))
    g_loc = np.zeros(Pj)
    M_loc = np.zeros((Pj, Pj))
    for k0 in range(0, N, B):
        k1 = min(N, k0 + B)
        b = k1 - k0
        for i in range(Pj):
            _perturbed_chunk(st, man, rec, pat, masks, psys[i], pK[i], steps[i], k0, k1,
                             xs[i], Ps[i] if tv else None, de, dS, buf)
            if st.exact_tv:
                g_loc[i] += flt.whiten_tv(man.mask, rec["nu"], rec["S"], de[:b], dS[:b],
                                          k0, eps[i, :b], A[i, :b])
            else:
                g_loc[i] += flt.whiten_pattern(rec["W"], pat, rec["r"], de[:b], k0,
                                               eps[i, :b])
        if want_info:
            E = eps[:, :b].reshape(Pj, -1)
            M_loc += E @ E.T
            if st.exact_tv:
                Aw = A[:, :b].reshape(Pj, -1)
                M_loc += Aw @ Aw.T
    return g_loc, M_loc, dRp


def _perturbed_chunk(st, man, rec, pat, masks, psys, pK, step, k0, k1, x, P, de, dS, buf):
    """∂ν (and ∂Σ for the time-varying filter) of one parameter on samples k0..k1-1 by a
    forward difference of the filter at θ + δe_i (the filter state carried in x, P)."""
    b = k1 - k0
    if st.steady:
        xb, xh, nu = buf[0][:b], buf[1][:b], buf[2][:b]
        flt.steady_filter(psys.Phi, psys.Gamma_u, psys.H, psys.D, pK, masks, pat, man.u, man.z,
                          k0, k1, x, xb, xh, nu)
        np.subtract(nu, rec["nu"][k0:k1], out=de[:b])
        de[:b] /= step
    else:
        e, S = buf[2][:b], buf[3][:b]
        _, _, ok = flt.tv_filter(psys.Phi, psys.Gamma_u, psys.Gamma_w, psys.H, psys.D, psys.Q,
                                 psys.R, man.mask, man.u, man.z, k0, k1, x, P, e, S)
        if not ok:
            raise flt.FilterError("innovation covariance not positive definite")
        np.subtract(e, rec["nu"][k0:k1], out=de[:b])
        de[:b] /= step
        np.subtract(S, rec["S"][k0:k1], out=dS[:b])
        dS[:b] /= step
