"""Classical methods: output error, equation error, EM (methods/output_error.py,
equation_error.py, em.py).

Every reference is computed here, independently of the code under test: the joint Gaussian
of all present measurements (dense covariance, Cholesky) and its argmin by scipy; the dense
posterior of the states; deterministic simulations written out with numpy / scipy's expm;
scipy.optimize.least_squares on them; noise-free data for equation error.
"""
import math
import sys

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import least_squares, minimize

from idbench import em_steps
from idbench.data import Dataset, make_maneuver
from idbench.errors import InputError
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario, input_design


@pytest.fixture(autouse=True)
def one_blas_thread():
    """Small dense matrices: a multi-threaded BLAS only spins (and is slow on a busy host)."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        yield


def _module(name):
    return sys.modules[type(get_method(name)).__module__]


def fit(name, model, dataset, **opts):
    method = get_method(name)
    problem = Problem(model, dataset)
    res = method.fit(problem, method.parse_options({k: str(v) for k, v in opts.items()}))
    return res, problem


def evaluate(name, model, dataset, theta, **opts):
    method = get_method(name)
    return method.evaluate(Problem(model, dataset), np.asarray(theta, float),
                           method.parse_options({k: str(v) for k, v in opts.items()}))


# -- independent references ------------------------------------------------------------------

def propagation(Phi, Gu, Gw, u):
    """x_k = T_k v + c_k, v = [x_0; w_0; ...; w_{N-2}] (docs/methods.md §1 unrolled)."""
    N, n, q = u.shape[0], Phi.shape[0], Gw.shape[1]
    T = np.zeros((N, n, n + q * (N - 1)))
    c = np.zeros((N, n))
    T[0][:, :n] = np.eye(n)
    for k in range(N - 1):
        T[k + 1] = Phi @ T[k]
        T[k + 1][:, n + q * k:n + q * (k + 1)] += Gw
        c[k + 1] = Phi @ c[k] + Gu @ u[k]
    return T, c


def joint(s, u, z, x0bar, P0):
    """The present measurements as one Gaussian: (A, μ, Σ_v, R_big, e-index, v mean)."""
    N, n, q = u.shape[0], s.Phi.shape[0], s.Gamma_w.shape[1]
    T, c = propagation(s.Phi, s.Gamma_u, s.Gamma_w, u)
    Sv = np.zeros((n + q * (N - 1),) * 2)
    Sv[:n, :n] = P0
    for k in range(N - 1):
        Sv[n + q * k:n + q * (k + 1), n + q * k:n + q * (k + 1)] = s.Q
    vbar = np.concatenate([x0bar, np.zeros(q * (N - 1))])
    ks, is_ = np.nonzero(np.isfinite(z))             # present (sample, channel) pairs
    A = np.einsum("pj,pjv->pv", s.H[is_], T[ks])
    mu = np.einsum("pj,pj->p", s.H[is_], c[ks]) + np.einsum("pj,pj->p", s.D[is_], u[ks])
    mu = mu + A @ vbar
    Rb = s.R[np.ix_(is_, is_)] * (ks[:, None] == ks[None, :])
    zz = z[ks, is_]
    return T, c, A, mu, Sv, Rb, zz, vbar


def dense_nll(s, u, z, x0bar, P0):
    """½(eᵀΣ⁻¹e + ln|Σ|) of all present measurements, Σ = AΣ_vAᵀ + R (Cholesky); inf where
    Σ is numerically not positive definite (an exploding Φ far from the optimum)."""
    _, _, A, mu, Sv, Rb, zz, _ = joint(s, u, z, x0bar, P0)
    try:
        L = np.linalg.cholesky(A @ Sv @ A.T + Rb)
    except np.linalg.LinAlgError:
        return math.inf
    w = np.linalg.solve(L, zz - mu)
    return 0.5 * float(w @ w) + float(np.sum(np.log(np.diag(L))))


def dense_posterior_cov(s, u, z, x0bar, P0):
    """Cov(x_k | Z) and Cov(x_{k+1}, x_k | Z) from the dense Gaussian posterior of v."""
    T, _, A, _, Sv, Rb, _, _ = joint(s, u, z, x0bar, P0)
    S = A @ Sv @ A.T + Rb
    Cv = Sv - Sv @ A.T @ np.linalg.solve(S, A @ Sv)
    Ps = np.einsum("kij,jl,kml->kim", T, Cv, T)
    Plag = np.einsum("kij,jl,kml->kim", T[1:], Cv, T[:-1])
    return Ps, Plag


def nan_z(man):
    return np.where(man.mask, man.z, np.nan)


def simulate_noisy(s, u, x0, rng, q=True):
    N, m = u.shape[0], s.H.shape[0]
    x = np.array(x0, float)
    z = np.empty((N, m))
    Lq = np.linalg.cholesky(s.Q) if q else None
    Lr = np.linalg.cholesky(s.R)
    for k in range(N):
        z[k] = s.H @ x + s.D @ u[k] + Lr @ rng.standard_normal(m)
        x = s.Phi @ x + s.Gamma_u @ u[k]
        if q:
            x = x + s.Gamma_w @ (Lq @ rng.standard_normal(s.Gamma_w.shape[1]))
    return z


def test_inputs(N, seed):
    """A 3211 on top of a seeded random binary sequence (rich excitation)."""
    rng = np.random.default_rng(seed)
    u = input_design({"design": "3211", "width": 4, "start": 2}, N, "test")
    return (u + 0.5 * np.repeat(rng.choice([-1.0, 1.0], size=N // 5 + 1), 5)[:N])[:, None]


test_inputs.__test__ = False  # a helper, not a test


# -- EM ---------------------------------------------------------------------------------------

EM_TRUE = dict(a=0.8, c=-0.3, g=0.5, h=1.2, d=0.2)


def em_doc(P0=None):
    return {"name": "em2", "time": "discrete", "states": ["x1", "x2"], "inputs": ["u"],
            "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
            "matrices": {"Phi": [["a", 0.2], ["c", 0.6]], "Gamma_u": [[1.0], ["g"]],
                         "Gamma_w": [[1.0, 0.0], [0.3, 1.0]],
                         "H": [[1.0, 0.0], [0.0, "h"]], "D": [[0.0], ["d"]]},
            "noise": {"Q": {"diag": [0.02, 0.01]}, "R": {"diag": [0.05, 0.04]}},
            "initial_state": {"mean": [0.1, -0.1],
                              "covariance": P0 if P0 is not None else {"diag": [0.2, 0.1]}},
            "parameters": {"a": {"initial": 0.6}, "c": {"initial": -0.1},
                           "g": {"initial": 0.3}, "h": {"initial": 0.9},
                           "d": {"initial": 0.0}}}


def em_case(N=80, seed=3):
    model = model_from_dict(em_doc())
    s = model.system(np.array(list(EM_TRUE.values())))
    u = test_inputs(N, seed)
    z = simulate_noisy(s, u, model.x0, np.random.default_rng(seed))
    z[5, 1] = z[7, 0] = np.nan           # missing channels (per-channel masks)
    z[N // 2, :] = np.nan                # a missing sample
    return model, Dataset.of([make_maneuver(u, z)])


def test_em_cost_is_the_exact_likelihood_and_gradient_the_exact_score():
    model, data = em_case()
    man = data.maneuvers[0]
    th = model.theta0 + np.array([0.05, -0.02, 0.04, 0.1, 0.03])

    def oracle(t):
        return dense_nll(model.system(t), man.u, nan_z(man), model.x0, model.P0)

    J, g = evaluate("em", model, data, th)
    assert J == pytest.approx(oracle(th), rel=1e-11)
    step = 1e-6
    fd = [(oracle(th + step * e) - oracle(th - step * e)) / (2 * step) for e in np.eye(5)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)   # Fisher's identity: exact


@pytest.mark.parametrize("known", [False, True])
def test_em_smoothed_covariances_equal_the_dense_posterior(known):
    model, data = em_case(N=25)
    man = data.maneuvers[0]
    s = model.system(np.array(list(EM_TRUE.values())))
    P0 = np.zeros((2, 2)) if known else model.P0
    Ps, Plag = em_steps.smoothed_covariances(s, man, P0)
    Ps_ref, Plag_ref = dense_posterior_cov(s, man.u, nan_z(man), model.x0, P0)
    np.testing.assert_allclose(Ps, Ps_ref, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(Plag, Plag_ref, rtol=1e-9, atol=1e-13)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # oracle: inf
def test_em_converges_to_the_dense_likelihood_optimum():
    model, data = em_case()
    man = data.maneuvers[0]

    def oracle(t):
        return dense_nll(model.system(t), man.u, nan_z(man), model.x0, model.P0)

    ref = minimize(oracle, list(EM_TRUE.values()), method="BFGS", options={"gtol": 1e-10}).x
    # polish the oracle's argmin with Newton steps on a central-difference Hessian
    h = 1e-4
    E = np.eye(5) * h
    for _ in range(2):
        g = np.array([(oracle(ref + e) - oracle(ref - e)) / (2 * h) for e in E])
        Hs = np.array([[(oracle(ref + a + b) - oracle(ref + a - b) - oracle(ref - a + b)
                         + oracle(ref - a - b)) / (4 * h * h) for b in E] for a in E])
        ref = ref - np.linalg.solve(Hs, g)
    res, problem = fit("em", model, data, tol=1e-13, max_iter=5000)
    assert res.converged, res.message
    np.testing.assert_allclose(res.estimates, ref, rtol=0, atol=2e-6)
    assert res.cost == pytest.approx(oracle(res.estimates), rel=1e-11)
    costs = [it.cost for it in res.trace]
    assert all(b <= a + 1e-9 for a, b in zip(costs, costs[1:]))   # EM is monotone
    assert res.trace[0].theta.tolist() == model.theta0.tolist()
    # CRB from the observed information (central differences of the exact score) against
    # the inverse of the oracle's Hessian at its optimum
    crb_ref = np.sqrt(np.diag(np.linalg.inv(0.5 * (Hs + Hs.T))))
    np.testing.assert_allclose(res.crb, crb_ref, rtol=2e-3)
    assert set(problem.passes) == {"filter", "smoother", "covariance", "smoother_hessian",
                                   "covariance_hessian"}
    assert res.gradient_passes == 3


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["matrices"].update(Gamma_w=[["s", 0.0], [0.0, 1.0]]) or
     d["parameters"].update(s={"initial": 1.0}), "parameters.s"),
    (lambda d: d["matrices"].update(Phi=[["a*a", 0.2], ["c", 0.6]]), "matrices.Phi[0][0]"),
    (lambda d: d.update(time="continuous", dt=0.1, matrices={
        "A": [["a", 0.2], ["c", -0.6]], "B": [[1.0], ["g"]], "B_w": [[1.0, 0], [0, 1.0]],
        "H": [[1.0, 0.0], [0.0, "h"]], "D": [[0.0], ["d"]]}), "time"),
    (lambda d: d["initial_state"].update(covariance="diffuse"), "initial_state.covariance"),
    (lambda d: d["matrices"].update(Gamma_w=[[1.0], [0.0]]) or d.update(noises=["w"]) or
     d["noise"].update(Q=[[0.02]]), "parameters.c"),
])
def test_em_refuses_what_it_cannot_handle(edit, field):
    doc = em_doc()
    edit(doc)
    model = model_from_dict(doc)
    _, data = em_case(N=10)
    with pytest.raises(InputError) as exc:
        fit("em", model, data)
    assert exc.value.field == field


# -- output error -----------------------------------------------------------------------------

OE_TRUE = dict(a=0.85, b=-0.3, g=0.8, h=1.5)


def oe_doc(covariance=None):
    return {"name": "oe2", "time": "discrete", "states": ["x1", "x2"], "inputs": ["u"],
            "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
            "matrices": {"Phi": [["a", 0.1], ["b", 0.7]], "Gamma_u": [[0.0], ["g"]],
                         "Gamma_w": [[1.0, 0.0], [0.0, 1.0]],
                         "H": [[1.0, 0.0], [0.0, "h"]], "D": [[0.0], [0.0]]},
            "noise": {"Q": {"diag": [1e-10, 1e-10]}, "R": {"diag": [0.02, 0.05]}},
            "initial_state": {"mean": [0.2, -0.1],
                              "covariance": covariance or [[0.0, 0.0], [0.0, 0.0]]},
            "parameters": {"a": {"initial": 0.7}, "b": {"initial": -0.1},
                           "g": {"initial": 0.5}, "h": {"initial": 1.0}}}


def oe_case(N=60, seed=5):
    model = model_from_dict(oe_doc())
    s = model.system(np.array(list(OE_TRUE.values())))
    u = test_inputs(N, seed)
    z = simulate_noisy(s, u, model.x0, np.random.default_rng(seed), q=False)
    z[4, 0] = z[9, 1] = np.nan
    z[0, :] = np.nan
    return model, Dataset.of([make_maneuver(u, z)])


def simulate_outputs_dense(Phi, Gu, H, D, u, x0):
    x, ys = np.array(x0, float), []
    for k in range(u.shape[0]):
        ys.append(H @ x + D @ u[k])
        x = Phi @ x + Gu @ u[k]
    return np.array(ys)


def test_output_error_equals_filter_error_ml_as_q_goes_to_zero():
    """The exact time-varying likelihood with Q = 1e-10·I (dense oracle, x_0 known) has the
    argmin of the output-error cost: the ½Σln|Σ_k| term is constant to O(1e-10)."""
    model, data = oe_case()
    man = data.maneuvers[0]

    def oracle(t):
        return dense_nll(model.system(t), man.u, nan_z(man), model.x0, np.zeros((2, 2)))

    ref = minimize(oracle, list(OE_TRUE.values()), method="BFGS", options={"gtol": 1e-9}).x
    res, problem = fit("output-error", model, data, tol=1e-14)
    assert res.converged, res.message
    np.testing.assert_allclose(res.estimates, ref, rtol=0, atol=1e-6)
    # the output-error cost = the oracle minus its θ-independent ½ln|R| terms (Q → 0)
    logdet = 0.5 * np.sum(man.mask * np.log(np.diag(model.R))[None, :])
    assert res.cost == pytest.approx(oracle(res.estimates) - logdet, rel=1e-8)
    # gradient at the start against central differences of the oracle
    J, g = evaluate("output-error", model, data, model.theta0)
    step = 1e-6
    fd = [(oracle(model.theta0 + step * e) - oracle(model.theta0 - step * e)) / (2 * step)
          for e in np.eye(4)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    assert problem.passes["sensitivity"] > 0 and problem.passes["simulation"] > 0
    assert res.gradient_passes == 5


def test_output_error_agrees_with_filter_error_ml_at_tiny_q():
    """Two algorithms that must agree: filter-error ML (exact time-varying filter, Q = 1e-10·I
    in the model) and output error reach the same θ."""
    from idbench.method import registry
    entry = registry().get("filter-error-ml")
    if entry is None or entry.cls is None:
        pytest.skip("filter-error-ml is not available")
    model, data = oe_case()
    oe, _ = fit("output-error", model, data, tol=1e-14, crb="model")   # both assume R
    ml, _ = fit("filter-error-ml", model, data, tol=1e-14)
    np.testing.assert_allclose(ml.estimates, oe.estimates, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ml.crb, oe.crb, rtol=1e-4)


def test_output_error_crb_is_the_gauss_newton_information_of_the_simulation():
    model, data = oe_case()
    man = data.maneuvers[0]
    res, _ = fit("output-error", model, data, tol=1e-14, crb="model")

    def outputs(t):
        s = model.system(t)
        return simulate_outputs_dense(s.Phi, s.Gamma_u, s.H, s.D, man.u, model.x0)[man.mask]

    step = 1e-7
    Jac = np.column_stack([(outputs(res.estimates + step * e) - outputs(res.estimates - step * e))
                           / (2 * step) for e in np.eye(4)])
    Rinv = np.tile(1.0 / np.diag(model.R), (man.N, 1))[man.mask]
    M = Jac.T @ (Rinv[:, None] * Jac)
    np.testing.assert_allclose(res.crb, np.sqrt(np.diag(np.linalg.inv(M))), rtol=1e-5)


def test_output_error_optimality_uses_the_estimated_residual_covariance_throughout():
    """The judge's remaining Newton step is the Gauss–Newton step of the simulation (it does
    not depend on R's scale), measured in CRB units of R̂ = s·R: computed here from a dense
    simulation and central differences, after one iteration (a sizeable step), and the same
    with R × 100 in the model (R̂ and the step unchanged)."""
    doc = oe_doc()
    model, data = oe_case()
    man = data.maneuvers[0]
    res, _ = fit("output-error", model, data, max_iter=1)
    doc["noise"]["R"] = {"diag": [2.0, 5.0]}
    res100, _ = fit("output-error", model_from_dict(doc), data, max_iter=1)

    def outputs(t):
        s = model.system(t)
        return simulate_outputs_dense(s.Phi, s.Gamma_u, s.H, s.D, man.u, model.x0)[man.mask]

    th, step = res.estimates, 1e-6
    Jac = np.column_stack([(outputs(th + step * e) - outputs(th - step * e)) / (2 * step)
                           for e in np.eye(4)])
    Rinv = np.tile(1.0 / np.diag(model.R), (man.N, 1))[man.mask]
    nu = man.z[man.mask] - outputs(th)
    M = Jac.T @ (Rinv[:, None] * Jac)
    delta = np.linalg.solve(M, Jac.T @ (Rinv * nu))
    s_hat = float(nu @ (Rinv * nu)) / nu.size
    crb = np.sqrt(s_hat * np.diag(np.linalg.inv(M)))
    expected = float(np.max(np.abs(delta) / crb))
    assert expected > 1e-2                                   # a step left: the test bites
    assert res.optimality == pytest.approx(expected, rel=1e-4)
    np.testing.assert_allclose(res100.estimates, res.estimates, rtol=0, atol=1e-12)
    assert res100.optimality == pytest.approx(res.optimality, rel=1e-6)


def test_output_error_continuous_with_estimated_initial_state():
    """Continuous model (ZOH through expm, exact ∂Φ, ∂Γu by Fréchet derivatives) and x_0 as
    parameters, two maneuvers: the argmin of ½ΣνᵀR⁻¹ν over (θ, x_0) by scipy's
    least_squares on a simulation written here."""
    doc = {"name": "ct2", "time": "continuous", "dt": 0.1, "states": ["x1", "x2"],
           "inputs": ["u"], "outputs": ["y1", "y2"], "noises": [],
           "matrices": {"A": [[0.0, 1.0], ["a21", "a22"]], "B": [[0.0], ["b2"]],
                        "H": [[1.0, 0.0], [0.0, "h2"]]},
           "noise": {"R": {"diag": [0.01, 0.02]}},
           "initial_state": {"mean": [0.0, 0.0], "covariance": "diffuse"},
           "parameters": {"a21": {"initial": -3.0}, "a22": {"initial": -0.6},
                          "b2": {"initial": 1.5}, "h2": {"initial": 0.8}}}
    model = model_from_dict(doc)
    true = np.array([-4.0, -1.0, 2.0, 1.0])
    s = model.system(true)
    mans = []
    for j, x0 in enumerate(([0.3, -0.2], [-0.1, 0.4])):
        u = test_inputs(70, 10 + j)
        y = simulate_outputs_dense(s.Phi, s.Gamma_u, s.H, s.D, u, x0)
        z = y + np.random.default_rng(j).normal(size=y.shape) * np.sqrt([0.01, 0.02])
        mans.append(make_maneuver(u, z))
    data = Dataset.of(mans, [1.0, 0.5])

    def residuals(v):
        th, out = v[:4], []
        A = np.array([[0.0, 1.0], [th[0], th[1]]])
        B = np.array([[0.0], [th[2]]])
        E = expm(np.block([[A, B], [np.zeros((1, 3))]]) * 0.1)
        H = np.array([[1.0, 0.0], [0.0, th[3]]])
        for j, (man, a) in enumerate(zip(mans, [1.0, 0.5])):
            y = simulate_outputs_dense(E[:2, :2], E[:2, 2:], H, np.zeros((2, 1)), man.u,
                                       v[4 + 2 * j:6 + 2 * j])
            out.append(np.sqrt(a) * ((man.z - y) / np.sqrt([0.01, 0.02])).ravel())
        return np.concatenate(out)

    ref = least_squares(residuals, np.concatenate([model.theta0, np.zeros(4)]),
                        xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    res, _ = fit("output-error", model, data, tol=1e-14, estimate_initial_state="true")
    assert res.converged, res.message
    np.testing.assert_allclose(res.estimates, ref[:4], rtol=1e-7)
    np.testing.assert_allclose(np.concatenate(res.initial_states), ref[4:], atol=1e-7)
    assert res.gradient_passes == 2 * (4 + 1) + 2 * 2
    J, g = evaluate("output-error", model, data, ref, estimate_initial_state="true")
    _, g0 = evaluate("output-error", model, data, np.concatenate([model.theta0, ref[4:]]),
                     estimate_initial_state="true")
    assert g.shape == (8,) and np.max(np.abs(g)) < 1e-8 * np.max(np.abs(g0))


def test_output_error_refuses_a_parameter_only_in_gamma_w():
    doc = oe_doc()
    doc["matrices"]["Gamma_w"] = [["s", 0.0], [0.0, 1.0]]
    doc["parameters"]["s"] = {"initial": 1.0}
    _, data = oe_case(N=10)
    with pytest.raises(InputError) as exc:
        fit("output-error", model_from_dict(doc), data)
    assert exc.value.field == "parameters.s"


# -- equation error ---------------------------------------------------------------------------

def noise_free(model, theta, u, x0):
    s = model.system(theta)
    return simulate_outputs_dense(s.Phi, s.Gamma_u, s.H, s.D, u, x0)


def ee_discrete_doc():
    return {"name": "ee2", "time": "discrete", "states": ["x1", "x2"], "inputs": ["u1", "u2"],
            "outputs": ["y1", "y2"], "noises": ["w"],
            "matrices": {"Phi": [["a", "b"], ["c", 0.6]], "Gamma_u": [["g", 0.0], [1.0, "e"]],
                         "Gamma_w": [[1.0], [0.0]], "H": [[1.0, 0.0], [0.0, 1.0]]},
            "noise": {"Q": [[0.01]], "R": {"diag": [0.01, 0.01]}},
            "initial_state": {"mean": [0.0, 0.0], "covariance": "diffuse"},
            "parameters": {"a": {"initial": 0.5}, "b": {"initial": 0.0},
                           "c": {"initial": 0.0}, "g": {"initial": 1.0},
                           "e": {"initial": 0.0}}}


def test_equation_error_is_exact_on_noise_free_discrete_data():
    model = model_from_dict(ee_discrete_doc())
    true = np.array([0.7, 0.2, -0.4, 0.9, -0.5])
    u = np.hstack([test_inputs(50, 1), test_inputs(50, 2)])
    z = noise_free(model, true, u, [0.3, -0.2])
    z[7, 0] = np.nan                     # a missing value drops the rows that use it
    res, problem = fit("equation-error", model, Dataset.of([make_maneuver(u, z)]))
    assert res.converged, res.message
    np.testing.assert_allclose(res.estimates, true, rtol=1e-8)
    assert np.all(np.isfinite(res.crb))
    assert res.trace[0].theta.tolist() == model.theta0.tolist() and len(res.trace) == 2
    assert problem.passes["regression"] > 0


def test_equation_error_scale_factor_by_variable_projection_is_exact():
    """The scalar scenario's model z = h x: h scales the only measurement of x, estimated by
    variable projection; noise-free data from the truth (a, h) = (0.9, 0.5)."""
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    man = sc.simulate(1).maneuvers[0]
    z = noise_free(model, np.array([0.9, 0.5]), man.u, [0.0])
    z[0] = np.nan
    res, _ = fit("equation-error", model, Dataset.of([make_maneuver(man.u, z)]))
    np.testing.assert_allclose(res.estimates, [0.9, 0.5], rtol=1e-8)
    assert "variable projection" in res.message


def ct_ee_model():
    doc = {"name": "ct-ee", "time": "continuous", "dt": 0.02, "states": ["x1", "x2"],
           "inputs": ["u"], "outputs": ["y1", "y2"], "noises": ["w"],
           "matrices": {"A": [["a11", 1.0], ["a21", "a22"]], "B": [[0.0], ["b2"]],
                        "B_w": [[0.0], [1.0]], "H": [[1.0, 0.0], [0.0, 1.0]]},
           "noise": {"Q": [[0.01]], "R": {"diag": [0.01, 0.01]}},
           "initial_state": {"mean": [0.0, 0.0], "covariance": "diffuse"},
           "parameters": {"a11": {"initial": -0.1}, "a21": {"initial": -1.0},
                          "a22": {"initial": -0.1}, "b2": {"initial": 1.0}}}
    return doc


@pytest.mark.parametrize("smooth", [0, 2])
def test_equation_error_continuous_within_the_trapezoid_error(smooth):
    """ẋ by central differences over [t_k−1, t_k+1] = A·mean(x) + B·mean(u) exactly under
    ZOH; mean(u) = (u_k−1 + u_k)/2 is exact and the trapezoid mean of x errs by
    (dt²/12)·ẍ-terms, so θ is off by O((ω dt)²) ≈ (2.3·dt)²/12 relative (ω ≈ 2.3 rad/s
    here): 1.8e-4 at dt = 0.02, times a factor of order one for how the equation errors map
    onto θ (observed 2.6; 10 allowed). Halving dt must divide the error by ≈ 4 (second
    order; 3.5 … 4.5 allowed for the higher-order terms)."""
    true = np.array([-0.5, -5.0, -0.8, 2.0])
    errs = []
    for dt in (0.02, 0.01):
        doc = ct_ee_model()
        doc["dt"] = dt
        model = model_from_dict(doc)
        steps = int(round(0.02 / dt))
        u = np.repeat(test_inputs(400, 4), steps, axis=0)       # the same ZOH input in time
        z = noise_free(model, true, u, [0.5, 0.0])
        res, _ = fit("equation-error", model, Dataset.of([make_maneuver(u, z)]),
                     smooth=smooth * steps)
        errs.append(np.max(np.abs(res.estimates - true) / np.abs(true)))
    leading = (math.sqrt(5.4) * 0.02) ** 2 / 12           # (ω dt)²/12, ω² = det A = 5.4
    assert errs[0] < 10 * leading                           # observed ≈ 2.6 × leading
    assert 3.5 < errs[0] / errs[1] < 4.5                    # observed 4.01


def test_equation_error_bo105_partial_support():
    """BO-105 (noise-free data, τ_c started at the truth): lag states simulated from the
    inputs, τ_c held (CRB inf), k_u.., b_p, b_q by variable projection, the rest by linear
    least squares; what remains is the O((ω dt)²) trapezoid error of the measured states at
    dt = 0.05 s with the roll pole at 8.5 rad/s, (8.5·0.05)²/12 ≈ 1.5 %, largest (2.9 %
    observed) in the small derivatives sharing a row with the big kinematic terms
    (Y_r − U0 ≈ −39): 5 % allowed, relative to max(|θ|, 0.05)."""
    sc = find_scenario("bo105-3211")
    truth = sc.truth
    tt = truth.theta_true
    names = truth.names
    s = truth.system(tt)
    data = sc.simulate(1)
    mans = [make_maneuver(m.u, simulate_outputs_dense(s.Phi, s.Gamma_u, s.H, s.D, m.u,
                                                      spec["initial_state"]))
            for m, spec in zip(data.maneuvers, sc.doc["simulation"]["maneuvers"])]
    model = sc.model("x0-fixed")
    tau = [names.index(t) for t in ("tau_lon", "tau_lat", "tau_ped", "tau_col")]
    start = model.theta0.copy()
    start[tau] = tt[tau]
    res, _ = fit("equation-error", model.with_initial(start), Dataset.of(mans))
    assert np.all(np.isinf(res.crb[tau])) and "tau_lon" in res.message
    others = np.setdiff1d(np.arange(len(names)), tau)
    assert np.all(np.isfinite(res.crb[others]))
    rel = np.abs(res.estimates - tt) / np.maximum(np.abs(tt), 0.05)
    assert np.max(rel[others]) < 0.05
    for name in ("k_u", "k_v", "k_w", "b_p", "b_q"):
        i = names.index(name)
        assert res.estimates[i] == pytest.approx(tt[i], rel=5e-3, abs=1e-5)


@pytest.mark.parametrize("edit, field", [
    # x2 measured by nobody and coupled to x1
    (lambda d: d["matrices"].update(H=[[1.0, 0.0], [0.0, 0.0]]), "matrices.Phi[1][0]"),
    (lambda d: d["matrices"].update(Phi=[["a*b", "b"], ["c", 0.6]]), "matrices.Phi[0][0]"),
    (lambda d: d["matrices"].update(Gamma_w=[["s"], [0.0]]) or
     d["parameters"].update(s={"initial": 1.0}), "parameters.s"),
])
def test_equation_error_refuses_models_outside_its_assumptions(edit, field):
    doc = ee_discrete_doc()
    edit(doc)
    model = model_from_dict(doc)
    u = np.hstack([test_inputs(20, 1), test_inputs(20, 2)])
    data = Dataset.of([make_maneuver(u, np.zeros((20, 2)))])
    with pytest.raises(InputError) as exc:
        fit("equation-error", model, data)
    assert exc.value.field == field


def test_equation_error_unmeasured_states_simulated_or_refused():
    doc = ee_discrete_doc()
    doc["matrices"]["Phi"] = [["a", "b"], [0.0, 0.6]]       # x2 input-driven, unmeasured
    doc["matrices"]["H"] = [[1.0, 0.0], [0.0, 0.0]]
    doc["parameters"].pop("c")
    model = model_from_dict(doc)                          # θ = (a, b, g, e)
    true = np.array([0.7, 0.2, 0.9, -0.5])
    u = np.hstack([test_inputs(40, 1), test_inputs(40, 2)])
    z = noise_free(model, true, u, [0.0, 0.0])
    data = Dataset.of([make_maneuver(u, z)])
    with pytest.raises(InputError) as exc:
        fit("equation-error", model, data, unmeasured="error")
    assert exc.value.field == "outputs"
    # simulate (the default): x2 from its own equation at the start value of e (held; here
    # the truth, so the regression of x1's equation is exact)
    start = model.theta0.copy()
    start[3] = true[3]
    res, problem = fit("equation-error", model.with_initial(start), data)
    np.testing.assert_allclose(res.estimates, true, rtol=1e-8)
    assert math.isinf(res.crb[3]) and np.all(np.isfinite(res.crb[:3]))
    assert "e" in res.message.split("held")[1]
    assert problem.passes["simulation"] >= 1


def test_equation_error_state_outputs_option():
    doc = ee_discrete_doc()
    doc["outputs"] = ["y1", "y2", "y3"]
    doc["matrices"]["H"] = [[1.0, 0.0], [0.0, 2.0], [0.0, 1.0]]
    doc["noise"]["R"] = {"diag": [0.01, 0.01, 0.01]}
    model = model_from_dict(doc)
    true = np.array([0.7, 0.2, -0.4, 0.9, -0.5])
    u = np.hstack([test_inputs(50, 1), test_inputs(50, 2)])
    z = noise_free(model, true, u, [0.3, -0.2])
    data = Dataset.of([make_maneuver(u, z)])
    res, _ = fit("equation-error", model, data, state_outputs="x1=y1,x2=y3")
    np.testing.assert_allclose(res.estimates, true, rtol=1e-8)
    with pytest.raises(InputError) as exc:
        fit("equation-error", model, data, state_outputs="x2=y1")
    assert exc.value.field == "matrices.H[0]"
