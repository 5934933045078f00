"""Filter-error maximum likelihood (issue 3; docs/methods.md §3, paper §III eqs. 11–25).

Every reference is computed here, independently of idbench.filtering: the scalar closed
forms of eqs. 18–23, central differences of J_ml, a dense joint-Gaussian likelihood
(Cholesky of the covariance of all present measurements), its argmin by scipy, and the
exact Fisher information of the paper's scalar design (docs/methods.md §5).
"""
import json
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from idbench import filter_ml
from idbench import filtering as flt
from idbench.cli import main
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario, simulate_outputs

METHOD = get_method("filter-error-ml")
MODULE = filter_ml          # the engine of the method: filter passes and sensitivities


def options(**kw):
    """Parsed options; this file tests the paper's sensitivity method unless a test asks for
    gradient=adjoint."""
    kw.setdefault("gradient", "sensitivity")
    return METHOD.parse_options({k: str(v).lower() for k, v in kw.items()})


# -- models ---------------------------------------------------------------------------------

def scalar_doc(a=0.9, h=0.5, q=0.01, r=0.1):
    return {"states": ["x"], "inputs": ["u"], "outputs": ["z"], "noises": ["w"],
            "matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "Gamma_w": [[1.0]],
                         "H": [["h"]]},
            "noise": {"Q": [[q]], "R": [[r]]},
            "initial_state": {"mean": [0.0], "covariance": [[0.0]]},
            "parameters": {"a": {"initial": a}, "h": {"initial": h}}}


RICH = dict(a=0.9, b=0.8, c=0.6, g=1.0, s=0.7, hh=0.5, d=0.3)


def rich_doc(time="discrete"):
    """Two states, two outputs, two noises; θ in every matrix, in products and quotients."""
    if time == "discrete":
        mats = {"Phi": [["a*b", 0.1], [-0.2, "c/(1+b)"]], "Gamma_u": [["g"], [0.5]],
                "Gamma_w": [["s", 0.0], [0.1, 0.3]]}
    else:
        mats = {"A": [["-a/b", 1.0], ["-c*2", "-1/s"]], "B": [["g"], [0.5]],
                "B_w": [["s", 0.0], [0.1, "c+0.3"]]}
    mats.update({"H": [[1.0, "hh"], [0.2, "hh*a"]], "D": [["d"], [0.0]]})
    return {"time": time, "dt": 0.2, "states": ["x1", "x2"], "inputs": ["u"],
            "outputs": ["y1", "y2"], "noises": ["w1", "w2"], "matrices": mats,
            "noise": {"Q": [[0.05, 0.01], [0.01, 0.04]], "R": [[0.1, 0.02], [0.02, 0.2]]},
            "initial_state": {"mean": [0.3, -0.2], "covariance": [[0.5, 0.1], [0.1, 0.4]]},
            "parameters": {k: {"initial": v} for k, v in RICH.items()}}


def square_wave(N, period=10):
    return np.sign(np.sin(np.pi * (np.arange(N) + 0.5) / period))[:, None]


def rich_dataset(model, seed=0, partial=True):
    """Two maneuvers (weights 1, 0.5) with missing samples; ``partial``: also single
    missing channels."""
    rng = np.random.default_rng(seed)
    sys_ = model.system(model.theta0)
    u1, u2 = square_wave(60), square_wave(40, 7)
    z1 = simulate_outputs(sys_, u1, model.x0, rng)
    z2 = simulate_outputs(sys_, u2, model.x0, rng)
    z1[0], z1[20:23], z2[7] = np.nan, np.nan, np.nan
    if partial:
        z1[5, 1] = z1[11, 0] = z2[3, 0] = np.nan
    return Dataset.of([make_maneuver(u1, z1), make_maneuver(u2, z2)], [1.0, 0.5])


# -- scalar closed forms (eqs. 18–23) --------------------------------------------------------

A, H_, Q_, R_ = 0.9, 0.5, 0.01, 0.1


def scalar_P(a, h, q=Q_, r=R_):
    """Positive root of eq. 18, (ah)²P² + (qh² − ra² + r)P − qr = 0 (a-posteriori P)."""
    c2, c1, c0 = (a * h) ** 2, q * h * h - r * a * a + r, -q * r
    return (-c1 + math.sqrt(c1 * c1 - 4 * c2 * c0)) / (2 * c2)


def scalar_dP(a, h, q=Q_, r=R_):
    """∂P/∂a, ∂P/∂h by implicit differentiation of eq. 18."""
    P = scalar_P(a, h, q, r)
    FP = 2 * (a * h) ** 2 * P + q * h * h - r * a * a + r
    Fa = 2 * a * h * h * P * P - 2 * r * a * P
    Fh = 2 * a * a * h * P * P + 2 * q * h * P
    return -Fa / FP, -Fh / FP


def test_steady_state_reproduces_scalar_closed_forms():
    system = model_from_dict(scalar_doc()).system([A, H_])
    ss = flt.steady_gains(system)
    P = scalar_P(A, H_)
    assert ss.Pu[0, 0] == pytest.approx(P, rel=1e-12)
    assert ss.K[0, 0] == pytest.approx(H_ * P / R_, rel=1e-12)                 # eq. 19
    assert ss.Rbar[0, 0] == pytest.approx(R_ + H_ ** 2 * (A ** 2 * P + Q_), rel=1e-12)  # 20
    assert ss.P[0, 0] == pytest.approx(A * A * P + Q_, rel=1e-12)


@pytest.mark.parametrize("kron", [True, False], ids=["one-factorization", "per-parameter"])
def test_sensitivity_filters_reproduce_scalar_recursions_22_23(kron, monkeypatch):
    """Eqs. 21–23 with the indexing derived from docs/methods.md §3 (ν(i) = z(i) − h x̄(i)),
    ∂P by either Lyapunov solver (all p at once, or one scipy solve per parameter):

        x̄(i+1)  = a_f x̄(i) + u(i) + aK z(i),                 a_f = a(1 − hK)
        x̄_a(i+1) = a_f x̄_a(i) + ∂a_f/∂a x̄(i) + (K + a∂K/∂a) z(i),   ∇_aν = −h x̄_a
        x̄_h(i+1) = a_f x̄_h(i) + ∂a_f/∂h x̄(i) + a∂K/∂h z(i),         ∇_hν = −x̄ − h x̄_h
    """
    if not kron:
        monkeypatch.setattr(flt, "KRON_STATES", 0)
    rng = np.random.default_rng(3)
    N = 40
    u = square_wave(N)
    z = rng.normal(size=(N, 1))
    model = model_from_dict(scalar_doc())
    theta = np.array([A, H_])
    # the reference recursions
    P = scalar_P(A, H_)
    Pa, Ph = scalar_dP(A, H_)
    K, Ka, Kh = H_ * P / R_, H_ * Pa / R_, (P + H_ * Ph) / R_
    af = A * (1 - H_ * K)
    afa, afh = (1 - H_ * K) - A * H_ * Ka, -A * (K + H_ * Kh)
    xb, xa, xh = 0.0, 0.0, 0.0
    nu, nua, nuh = np.zeros(N), np.zeros(N), np.zeros(N)
    for i in range(N):
        nu[i], nua[i], nuh[i] = z[i, 0] - H_ * xb, -H_ * xa, -(xb + H_ * xh)
        xb, xa, xh = (af * xb + u[i, 0] + A * K * z[i, 0],
                      af * xa + afa * xb + (K + A * Ka) * z[i, 0],
                      af * xh + afh * xb + A * Kh * z[i, 0])
    # the general code
    system, jac = model.system(theta, jacobians=True)
    ss = flt.steady_gains(system)
    dP, dRbar = flt.steady_derivatives(ss, system, jac)
    pat, masks = np.zeros(N, dtype=np.int64), np.ones((1, 1), bool)
    Kp, dK, _ = flt.pattern_gains(ss, system.H, masks, dP, jac["H"], dRbar)
    xbar, xhat, nu_code = flt.run_steady_filter(system, Kp, masks, pat, u, z, [0.0])
    np.testing.assert_allclose(nu_code[:, 0], nu, rtol=1e-12, atol=1e-13)
    for i, ref in enumerate((nua, nuh)):
        dsys = {k: jac[k][i] for k in jac}
        de = flt.run_steady_sensitivity(system, Kp, masks, pat, dsys, dK[i], u, xbar, xhat,
                                        nu_code)
        np.testing.assert_allclose(de[:, 0], ref, rtol=1e-10, atol=1e-12)
    # ∂r̄ from eq. 20, r̄ = r + h²(a²P + q)
    rbar = R_ + H_ ** 2 * (A * A * P + Q_)
    drbar = [H_ ** 2 * (2 * A * P + A * A * Pa), 2 * H_ * (A * A * P + Q_) + H_ ** 2 * A * A * Ph]
    np.testing.assert_allclose(dRbar[:, 0, 0], drbar, rtol=1e-10)
    # gradient: eqs. 24–25 with 1/r̄ (errata) plus the ∂r̄ terms of known noise (docs/methods.md §3)
    grad = [np.sum(nu * d) / rbar - 0.5 * np.sum(nu ** 2) * dr / rbar ** 2 + 0.5 * N * dr / rbar
            for d, dr in zip((nua, nuh), drbar)]
    problem = Problem(model, Dataset.of([make_maneuver(u, z)]))
    J, g = METHOD.evaluate(problem, theta, options(steady_state=True))
    assert J == pytest.approx(0.5 * np.sum(nu ** 2) / rbar + 0.5 * N * math.log(rbar), rel=1e-12)
    np.testing.assert_allclose(g, grad, rtol=1e-9)


# -- gradients vs central differences ----------------------------------------------------------

VARIANTS = [
    dict(steady_state=True),
    dict(steady_state=True, innovation_covariance="estimated"),
    dict(steady_state=True, estimate_initial_state=True),
    dict(steady_state=False, sensitivity="analytic"),
    dict(steady_state=False, sensitivity="analytic", innovation_covariance="estimated"),
    dict(steady_state=False, sensitivity="analytic", estimate_initial_state=True),
]


def central_differences(problem, x, opts, step=1e-6):
    fd = np.zeros_like(x)
    for i in range(x.size):
        h = step * max(1.0, abs(x[i]))
        e = np.zeros_like(x)
        e[i] = h
        fd[i] = (METHOD.evaluate(problem, x + e, opts)[0]
                 - METHOD.evaluate(problem, x - e, opts)[0]) / (2 * h)
    return fd


def assert_gradient_matches_differences(model, variant, spread):
    """The gradient of ``variant`` at θ_0 + spread·(normal draws) (x_0 appended when
    estimated) against central differences of the cost, on rich_dataset."""
    # eq. 13's R̄ is the exact minimizer (envelope theorem) only when every measured sample
    # is complete, so the estimated variants get whole-sample gaps only
    data = rich_dataset(model, partial=variant.get("innovation_covariance") != "estimated")
    problem = Problem(model, data)
    opts = options(**variant)
    theta = model.theta0 + spread * np.random.default_rng(1).normal(size=model.p)
    x = theta if not opts["estimate_initial_state"] else np.concatenate(
        [theta, [0.1, -0.1, 0.05, 0.2]])
    J, g = METHOD.evaluate(problem, x, opts)
    assert np.isfinite(J) and g.shape == x.shape
    fd = central_differences(problem, x, opts)
    # 5e-8 relative (to the largest component; central-difference error is ~1e-9 here, the
    # perturbed filters' forward differences ~5e-7: an approximate gradient fails)
    np.testing.assert_allclose(g, fd, rtol=0, atol=5e-8 * np.max(np.abs(fd)))


@pytest.mark.parametrize("time", ["discrete", "continuous"])
@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: ",".join(f"{k}={v[k]}" for k in v))
def test_analytic_gradient_matches_central_differences(time, variant):
    assert_gradient_matches_differences(model_from_dict(rich_doc(time)), variant, 0.03)


@pytest.mark.parametrize("steady", [True, False])
def test_perturbation_gradient_is_first_order_accurate(steady):
    model = model_from_dict(rich_doc())
    problem = Problem(model, rich_dataset(model))
    opts = options(steady_state=steady, sensitivity="perturbation")
    J, g = METHOD.evaluate(problem, model.theta0, opts)
    fd = central_differences(problem, model.theta0, opts)
    # forward differences with δ = 1e-7·max(1, |θ|): O(δ) truncation
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-5 * np.max(np.abs(fd)))


def test_information_is_independent_of_time_chunking(monkeypatch):
    model = model_from_dict(rich_doc())
    problem = Problem(model, rich_dataset(model))
    for variant in ({"steady_state": True}, {"steady_state": False},
                    {"steady_state": False, "sensitivity": "analytic"}):
        st = MODULE.settings(options(**variant))
        setup = MODULE.Setup(problem, st)
        nom = MODULE.filter_pass(problem, setup, model.theta0)
        g1, M1 = MODULE.sensitivities(problem, setup, nom)
        monkeypatch.setattr(MODULE, "CHUNK_DOUBLES", 150)   # chunks of a few samples
        g2, M2 = MODULE.sensitivities(problem, setup, nom)
        monkeypatch.undo()
        np.testing.assert_allclose(g2, g1, rtol=1e-11, atol=1e-12 * np.max(np.abs(g1)))
        np.testing.assert_allclose(M2, M1, rtol=1e-11, atol=1e-12 * np.max(np.abs(M1)))


# -- the exact time-varying likelihood vs a dense Gaussian oracle ------------------------------

def dense_nll(Phi, Gu, Gw, H, D, Q, R, u, z, x0bar, P0):
    """½(eᵀΣ⁻¹e + ln|Σ|) of all present measurements: x_k = Φ^k x_0 + Σ_j Φ^{k-1-j}(Γu u_j +
    Γw w_j) as a linear map of (x_0, w_0..w_{N-2}); Σ = A cov Aᵀ + blockdiag(R)."""
    N, m = z.shape
    n, q = Phi.shape[0], Gw.shape[1]
    nv = n + q * (N - 1)
    T, c = np.zeros((n, nv)), np.zeros(n)
    T[:, :n] = np.eye(n)
    cov = np.zeros((nv, nv))
    cov[:n, :n] = P0
    mean_v = np.concatenate([x0bar, np.zeros(q * (N - 1))])
    rows, mu, obs, chan = [], [], [], []
    for k in range(N):
        for i in range(m):
            if np.isfinite(z[k, i]):
                rows.append(H[i] @ T)
                mu.append(H[i] @ c + D[i] @ u[k])
                obs.append(z[k, i])
                chan.append((k, i))
        if k < N - 1:
            cov[n + q * k:n + q * (k + 1), n + q * k:n + q * (k + 1)] = Q
            T = Phi @ T
            T[:, n + q * k:n + q * (k + 1)] += Gw
            c = Phi @ c + Gu @ u[k]
    Amat = np.array(rows)
    Rbig = np.array([[R[i, j] if k == l else 0.0 for (l, j) in chan] for (k, i) in chan])
    S = Amat @ cov @ Amat.T + Rbig
    e = np.array(obs) - (Amat @ mean_v + np.array(mu))
    L = np.linalg.cholesky(S)
    w = np.linalg.solve(L, e)
    return 0.5 * float(w @ w) + float(np.sum(np.log(np.diag(L))))


def dense_total(model, data, theta):
    s = model.system(theta)
    P0 = np.zeros((model.n, model.n)) if model.P0 is None else model.P0
    return sum(alpha * dense_nll(s.Phi, s.Gamma_u, s.Gamma_w, s.H, s.D, s.Q, s.R, man.u,
                                 np.where(man.mask, man.z, np.nan), model.x0, P0)
               for man, alpha in zip(data.maneuvers, data.weights))


@pytest.mark.parametrize("known", [False, True])
def test_time_varying_likelihood_matches_dense_oracle(known):
    doc = rich_doc()
    if known:
        doc["initial_state"]["covariance"] = [[0.0, 0.0], [0.0, 0.0]]
    model = model_from_dict(doc)
    data = rich_dataset(model)
    problem = Problem(model, data)
    theta = model.theta0 + 0.05
    for sens in ("analytic", "perturbation"):
        J, _ = METHOD.evaluate(problem, theta, options(steady_state=False, sensitivity=sens))
        assert J == pytest.approx(dense_total(model, data, theta), rel=1e-9)


def small_doc():
    return {"states": ["x1", "x2"], "inputs": ["u"], "outputs": ["y1", "y2"], "noises": ["w"],
            "matrices": {"Phi": [["a", 0.2], [-0.3, 0.7]], "Gamma_u": [["b"], [0.3]],
                         "Gamma_w": [[1.0], [0.5]], "H": [[1.0, 0.0], [0.0, "h"]]},
            "noise": {"Q": [[0.02]], "R": {"diag": [0.05, 0.08]}},
            "initial_state": {"mean": [0.2, 0.0], "covariance": {"diag": [0.3, 0.3]}},
            "parameters": {"a": {"initial": 0.5}, "b": {"initial": 0.7},
                           "h": {"initial": 0.8}}}


@pytest.mark.parametrize("sensitivity", ["perturbation", "analytic"])
def test_time_varying_estimate_is_the_oracle_argmin(sensitivity):
    model = model_from_dict(small_doc())
    truth = np.array([0.6, 1.0, 0.9])
    rng = np.random.default_rng(11)
    u = square_wave(50, 6)
    z = simulate_outputs(model.system(truth), u, np.array([0.5, -0.3]), rng)
    z[0], z[17, 1], z[30] = np.nan, np.nan, np.nan
    data = Dataset.of([make_maneuver(u, z)])
    res = METHOD.fit(Problem(model, data),
                     options(steady_state=False, sensitivity=sensitivity))
    assert res.converged, res.message
    ref = minimize(lambda th: dense_total(model, data, th), model.theta0, method="BFGS",
                   options={"gtol": 1e-9})
    assert res.cost == pytest.approx(ref.fun, rel=1e-8)
    assert np.all(np.abs(res.estimates - ref.x) < 0.05 * res.crb), (res.estimates, ref.x)


def test_bounded_estimate_is_the_bounded_oracle_argmin():
    doc = small_doc()
    doc["parameters"]["a"]["upper"] = 0.58          # the unbounded optimum is a ≈ 0.63
    model = model_from_dict(doc)
    rng = np.random.default_rng(11)
    u = square_wave(50, 6)
    z = simulate_outputs(model.system([0.6, 1.0, 0.9]), u, np.array([0.5, -0.3]), rng)
    data = Dataset.of([make_maneuver(u, z)])
    res = METHOD.fit(Problem(model, data), options(steady_state=False))
    assert res.converged and res.iterations <= 5, res.message
    assert res.estimates[0] == 0.58
    ref = minimize(lambda th: dense_total(model, data, th), model.theta0, method="L-BFGS-B",
                   bounds=[(None, 0.58), (None, None), (None, None)],
                   options={"ftol": 1e-15, "gtol": 1e-10})
    assert np.all(np.abs(res.estimates - ref.x) < 0.05 * res.crb), (res.estimates, ref.x)


# -- the paper's scalar scenario: CRB vs exact Fisher information (docs/methods.md §5) -------------

def exact_fisher_crb(a, h, q, r=0.1, N=31):
    """z_k = h x_k + v_k, k = 1..N-1 (z_0 missing), x_{k+1} = a x_k + u_k + w_k, x_0 = 0:
    z ~ N(μ, Σ), μ = h T u, Σ = h² q T Tᵀ + r I with T_kj = a^{k-1-j} (j < k);
    F_ij = μ_iᵀΣ⁻¹μ_j + ½ tr(Σ⁻¹Σ_iΣ⁻¹Σ_j), analytic derivatives."""
    u = np.zeros(N)
    u[:10], u[10:20] = 1.0, -1.0
    k, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    low = j < k
    T = np.where(low, a ** np.where(low, k - 1 - j, 0), 0.0)
    Ta = np.where(low & (k - 1 - j >= 1), (k - 1 - j) * a ** np.where(low, k - 2 - j, 0), 0.0)
    T, Ta = T[1:], Ta[1:]
    S = h * h * q * T @ T.T + r * np.eye(N - 1)
    mus = (h * Ta @ u, T @ u)
    Ss = (h * h * q * (Ta @ T.T + T @ Ta.T), 2 * h * q * T @ T.T)
    Si = np.linalg.inv(S)
    F = np.array([[mus[i] @ Si @ mus[l] + 0.5 * np.trace(Si @ Ss[i] @ Si @ Ss[l])
                   for l in range(2)] for i in range(2)])
    return np.sqrt(np.diag(np.linalg.inv(F)))


def test_exact_fisher_reference_reproduces_math_section_5():
    # docs/methods.md §5: ≈ (0.0099, 0.024) with q = 0.01, ≈ (0.020, 0.044) assuming q = 0.1
    np.testing.assert_allclose(exact_fisher_crb(0.9, 0.5, 0.01), [0.0099, 0.024], rtol=0.02)
    np.testing.assert_allclose(exact_fisher_crb(0.9, 0.5, 0.1), [0.020, 0.044], rtol=0.02)


@pytest.mark.parametrize("steady", [False, True])
@pytest.mark.parametrize("variant, q", [("correct-q", 0.01), ("wrong-q", 0.1)])
def test_scalar_scenario_crb_near_exact_fisher(variant, q, steady):
    sc = find_scenario("scalar-doublet")
    res = METHOD.fit(Problem(sc.model(variant), sc.simulate(1)), options(steady_state=steady))
    assert res.converged, res.message
    assert res.trace[0].theta.tolist() == [0.7, 0.3]
    assert 1 <= res.iterations <= 10
    costs = [it.cost for it in res.trace]
    assert all(b < a for a, b in zip(costs, costs[1:]))
    np.testing.assert_allclose(res.crb, exact_fisher_crb(*res.estimates, q), rtol=0.15)
    assert np.all(np.abs(res.estimates - [0.9, 0.5]) < 4 * res.crb)


# -- pass counting, failures, options ------------------------------------------------------

@pytest.mark.parametrize("variant", VARIANTS + [dict(steady_state=False),
                                                dict(steady_state=True,
                                                     sensitivity="perturbation")],
                         ids=lambda v: ",".join(f"{k}={v[k]}" for k in v))
def test_evaluate_makes_one_filter_and_p_sensitivity_passes_per_maneuver(variant):
    model = model_from_dict(rich_doc())
    problem = Problem(model, rich_dataset(model))
    opts = options(**variant)
    p = model.p + (model.n if opts["estimate_initial_state"] else 0)
    METHOD.evaluate(problem, model.theta0, opts)
    assert dict(problem.passes) == {"filter": 2, "sensitivity": 2 * p}
    METHOD.evaluate(problem, model.theta0, opts)
    assert dict(problem.passes) == {"filter": 4, "sensitivity": 4 * p}
    res = METHOD.fit(Problem(model, rich_dataset(model)), dict(opts, max_iter=1))
    assert res.gradient_passes == 2 * (p + 1)
    assert len(res.trace) == res.iterations + 1


def test_unstable_undetectable_point_returns_inf():
    # a = 1.5 with h = 0: an unstable mode the output does not see — no stabilizing DARE
    problem = Problem(model_from_dict(scalar_doc()),
                      Dataset.of([make_maneuver(square_wave(20), np.ones((20, 1)))]))
    J, g = METHOD.evaluate(problem, [1.5, 0.0], options(steady_state=True))
    assert J == math.inf and g is None


def test_diffuse_initial_state_needs_steady_or_estimated_x0(capsys, tmp_path):
    doc = scalar_doc()
    doc["initial_state"]["covariance"] = "diffuse"
    model = model_from_dict(doc, source="m.toml")
    sc = find_scenario("scalar-doublet")
    problem = Problem(model, sc.simulate(1))
    from idbench.errors import InputError
    with pytest.raises(InputError) as err:
        METHOD.fit(problem, options(steady_state=False))
    assert err.value.field == "initial_state.covariance"
    for opts in (options(steady_state=True), options(estimate_initial_state=True)):
        assert METHOD.fit(Problem(model, sc.simulate(1)), opts).converged


# -- command line, every option variant --------------------------------------------------------

@pytest.fixture(scope="module")
def scalar_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("scalar")
    assert main(["simulate", "scalar-doublet", "--output", str(out)]) == 0
    return out


@pytest.mark.parametrize("x0", [False, True])
@pytest.mark.parametrize("inncov", ["riccati", "estimated"])
@pytest.mark.parametrize("sens", ["analytic", "perturbation"])
@pytest.mark.parametrize("steady", [False, True])
def test_identify_end_to_end(scalar_files, tmp_path, capsys, steady, sens, inncov, x0):
    target = tmp_path / "fit.json"
    code = main(["identify", str(scalar_files / "model.toml"), str(scalar_files / "doublet.csv"),
                 "--method", "filter-error-ml", "--option", f"steady_state={str(steady).lower()}",
                 "--option", f"sensitivity={sens}", "--option", f"innovation_covariance={inncov}",
                 "--option", f"estimate_initial_state={str(x0).lower()}",
                 "--option", "gradient=sensitivity", "--output", str(target)])
    assert code == 0, capsys.readouterr().err
    doc = json.loads(target.read_text())
    assert doc["method"] == "filter-error-ml" and doc["converged"] is True
    assert set(doc["parameters"]) == {"a", "h"}
    assert all(0 < v["crb"] < 1 for v in doc["parameters"].values())
    assert doc["passes"]["sensitivity"] == (2 + x0) * (doc["iterations"] + 1)


@pytest.mark.parametrize("scenario, variant, extra", [
    ("scalar-doublet", "correct-q", {"steady_state": "true"}),
    ("scalar-doublet", "correct-q", {}),                               # exact time varying
    ("scalar-multi", "x0-unknown", {"steady_state": "true", "estimate_initial_state": "true"}),
])
def test_adjoint_gradient_reaches_the_sensitivity_optimum(scenario, variant, extra):
    """gradient=adjoint (quasi-Newton on the reverse-mode gradient) and the paper's
    sensitivity Gauss–Newton maximize the same likelihood: the same θ̂ to well under the
    optimality tolerance (1e-3 CRB each), the same eq. 14 CRBs."""
    sc = find_scenario(scenario)
    model, data = sc.model(variant), sc.simulate(2)
    res = {g: METHOD.fit(Problem(model, data), options(gradient=g, **extra))
           for g in ("adjoint", "sensitivity")}
    a, s = res["adjoint"], res["sensitivity"]
    assert a.converged and s.converged, (a.message, s.message)
    assert np.all(np.abs(a.estimates - s.estimates) / s.crb < 2e-3)
    np.testing.assert_allclose(a.crb, s.crb, rtol=1e-3)
    assert a.passes["adjoint"] == a.passes["filter"] and "sensitivity" not in a.passes
    assert a.options["gradient"] == "adjoint" and s.options["gradient"] == "sensitivity"


# -- the information matrix (eq. 14) against an independent filter -----------------------------

def plain_filter(s, u, z, x0, P0, steady):
    """Innovations e_k and covariances Σ_k of the present channels (lists), written here:
    the time-varying filter in standard form, or the steady one (P from scipy's DARE)."""
    from scipy.linalg import solve_discrete_are
    GQG = s.Gamma_w @ s.Q @ s.Gamma_w.T
    x, P = np.array(x0, float), np.array(P0, float)
    if steady:
        P = solve_discrete_are(s.Phi.T, s.H.T, GQG, s.R)
    es, Ss = [], []
    for k in range(z.shape[0]):
        sel = np.isfinite(z[k])
        Hs = s.H[sel]
        e = z[k, sel] - Hs @ x - s.D[sel] @ u[k]
        S = Hs @ P @ Hs.T + s.R[np.ix_(sel, sel)]
        K = np.linalg.solve(S, Hs @ P).T
        es.append(e)
        Ss.append(S)
        xh, Pu = x + K @ e, P - K @ Hs @ P
        x = s.Phi @ xh + s.Gamma_u @ u[k]
        if not steady:
            P = s.Phi @ Pu @ s.Phi.T + GQG
    return es, Ss


def information_by_differences(model, data, theta, steady, step=1e-6):
    """Σ_k ∂_ieᵀΣ⁻¹∂_je + ½ tr(Σ⁻¹∂_iΣΣ⁻¹∂_jΣ), summed over maneuvers with α_j, the
    derivatives by central differences of plain_filter."""
    p = theta.size
    M = np.zeros((p, p))
    for man, alpha in zip(data.maneuvers, data.weights):
        z = np.where(man.mask, man.z, np.nan)
        P0 = np.zeros((model.n, model.n)) if model.P0 is None else model.P0

        def run(th, u=man.u, z=z, P0=P0):
            return plain_filter(model.system(th), u, z, model.x0, P0, steady)
        es, Ss = run(theta)
        de, dS = [], []
        for i in range(p):
            h = step * max(1.0, abs(theta[i]))
            plus, minus = run(theta + h * np.eye(p)[i]), run(theta - h * np.eye(p)[i])
            de.append([(a - b) / (2 * h) for a, b in zip(plus[0], minus[0])])
            dS.append([(a - b) / (2 * h) for a, b in zip(plus[1], minus[1])])
        for k, S in enumerate(Ss):
            if S.size == 0:
                continue
            X = [np.linalg.solve(S, dS[i][k]) for i in range(p)]
            for i in range(p):
                for j in range(p):
                    M[i, j] += alpha * (de[i][k] @ np.linalg.solve(S, de[j][k])
                                        + 0.5 * np.trace(X[i] @ X[j]))
    return M


@pytest.mark.parametrize("steady", [True, False])
def test_information_matches_differences_of_an_independent_filter(steady):
    """The stacked sensitivities' M (all parameters in one recursion) is eq. 14 plus the
    ½ tr(Σ⁻¹∂ΣΣ⁻¹∂Σ) of known noise; the time-varying case with single missing channels."""
    model = model_from_dict(rich_doc())
    data = rich_dataset(model, partial=not steady)
    problem = Problem(model, data)
    theta = model.theta0 + 0.03 * np.random.default_rng(2).normal(size=model.p)
    st = MODULE.settings(options(steady_state=steady, sensitivity="analytic"))
    setup = MODULE.Setup(problem, st)
    _, M = MODULE.sensitivities(problem, setup, MODULE.filter_pass(problem, setup, theta))
    ref = information_by_differences(model, data, theta, steady)
    np.testing.assert_allclose(M, ref, rtol=0, atol=1e-6 * np.max(np.abs(ref)))


# -- noise parameters: Q and R entries in θ (docs/methods.md §3) -----------------------------

def noise_doc(time="discrete", full_r=True):
    """rich_doc with Q's diagonal and R (full 2×2 with ``full_r``, else its diagonal) as
    parameters, beside the seven in Φ, Γu, Γw, H, D."""
    doc = rich_doc(time)
    doc["noise"] = {"Q": [["q1", 0.01], [0.01, "q2"]],
                    "R": [["r1", "r12"], ["r12", "r2"]] if full_r else {"diag": ["r1", "r2"]}}
    doc["parameters"].update({"q1": {"initial": 0.05}, "q2": {"initial": 0.04},
                              "r1": {"initial": 0.1}, "r2": {"initial": 0.2}})
    if full_r:
        doc["parameters"]["r12"] = {"initial": 0.02}
    return doc


NOISE_VARIANTS = [
    ("discrete", True, dict(steady_state=True)),
    ("discrete", True, dict(steady_state=False)),
    ("discrete", False, dict(steady_state=False, estimate_initial_state=True)),
    ("continuous", False, dict(steady_state=True)),
    ("continuous", True, dict(steady_state=False)),
    ("continuous", True, dict(steady_state=True, innovation_covariance="estimated")),
    ("discrete", False, dict(steady_state=False, innovation_covariance="estimated")),
]


@pytest.mark.parametrize("time, full_r, variant", NOISE_VARIANTS,
                         ids=lambda v: v if isinstance(v, str) else str(v))
def test_analytic_gradient_with_noise_parameters_matches_central_differences(time, full_r,
                                                                             variant):
    """∂Q through Γw∂QΓwᵀ, ∂R through Σ, the gain and the Riccati recursion: the analytic
    gradient against central differences of the cost, samples and single channels
    missing (analytic named: it was refused with noise parameters, and unset meant the
    perturbed filters, whose forward differences also pass this tolerance)."""
    model = model_from_dict(noise_doc(time, full_r))
    assert len(model.noise_parameters) == 4 + full_r
    assert_gradient_matches_differences(model, dict(variant, sensitivity="analytic"), 0.01)


@pytest.mark.parametrize("time, full_r, steady", [("discrete", True, True),
                                                  ("discrete", True, False),
                                                  ("continuous", False, True),
                                                  ("continuous", False, False)])
def test_information_with_noise_parameters_matches_differences(time, full_r, steady):
    """The noise block and its cross terms of eq. 14 with ½ tr(Σ⁻¹∂_iΣΣ⁻¹∂_jΣ): the stacked
    sensitivities against central differences of this file's plain_filter."""
    model = model_from_dict(noise_doc(time, full_r))
    data = rich_dataset(model)
    problem = Problem(model, data)
    theta = model.theta0 + 0.01 * np.random.default_rng(2).normal(size=model.p)
    st = MODULE.settings(options(steady_state=steady))
    assert st.analytic
    setup = MODULE.Setup(problem, st)
    _, M = MODULE.sensitivities(problem, setup, MODULE.filter_pass(problem, setup, theta))
    ref = information_by_differences(model, data, theta, steady)
    noise = np.isin(model.names, model.noise_parameters)
    assert np.all(np.abs(ref[np.ix_(noise, noise)]).max(axis=1) > 0)
    np.testing.assert_allclose(M, ref, rtol=0, atol=1e-6 * np.max(np.abs(ref)))


def small_noise_doc(**initial):
    """small_doc with Q and R's diagonal as parameters (start values ``initial``)."""
    doc = small_doc()
    doc["noise"] = {"Q": [["q"]], "R": {"diag": ["r1", "r2"]}}
    truth = {"a": 0.6, "b": 1.0, "h": 0.9, "q": 0.02, "r1": 0.05, "r2": 0.08}
    doc["parameters"] = {k: {"initial": initial.get(k, v), "true": v}
                         for k, v in truth.items()}
    return doc


def test_noise_parameters_fit_analytic_as_perturbation_and_crb_from_information():
    """Gauss–Newton with the analytic sensitivities (the default) and with the perturbed
    filters reach the same optimum; the default adjoint fit's CRB is the eq. 14 information
    (an independent filter's, by differences) — before, with noise parameters, the Hessian
    by central differences of the adjoint gradient under eq. 14's label."""
    truth = model_from_dict(small_noise_doc())
    rng = np.random.default_rng(4)
    u = square_wave(300, 9)
    z = simulate_outputs(truth.system(truth.theta_true), u, truth.x0, rng)
    z[40:43], z[100, 1] = np.nan, np.nan
    data = Dataset.of([make_maneuver(u, z)])
    model = model_from_dict(small_noise_doc(a=0.5, b=0.8, h=0.7, q=0.04, r1=0.1, r2=0.1))
    tight = dict(tol=1e-10, max_iter=50)
    a = METHOD.fit(Problem(model, data), options(**tight))
    pt = METHOD.fit(Problem(model, data), options(sensitivity="perturbation", **tight))
    assert a.converged and pt.converged, (a.message, pt.message)
    assert a.options["sensitivity"] == "analytic"
    assert np.all(np.abs(a.estimates - pt.estimates) / a.crb < 1e-3)
    np.testing.assert_allclose(a.crb, pt.crb, rtol=1e-4)
    adj = METHOD.fit(Problem(model, data), options(gradient="adjoint"))
    assert adj.converged and adj.crb_method == "information matrix (paper eq. 14)"
    assert "sensitivity_hessian" in adj.passes and "adjoint_hessian" not in adj.passes
    M = information_by_differences(model, data, adj.estimates, steady=False)
    np.testing.assert_allclose(adj.crb, np.sqrt(np.diag(np.linalg.inv(M))), rtol=1e-5)
