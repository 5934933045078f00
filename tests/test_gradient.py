"""Smoothing-id gradient (paper eq. 7, docs/methods.md §2) vs central differences of the dense J*.

The test writes the matrices as plain Python functions of θ (and, in continuous time, the
zero-order hold with scipy's expm) so that the reference shares no code with idbench.
"""
import numpy as np
import pytest
from scipy.linalg import expm

from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import System, model_from_dict
from idbench.problem import Problem
from oracles import dense_map

NAMES = ["a", "b", "c", "tau", "d", "e", "f", "g"]
THETA = np.array([1.1, 0.4, 0.7, 0.8, 0.3, -0.2, 0.15, 0.4])
Q = np.array([[0.1, 0.02], [0.02, 0.2]])
R = np.diag([0.05, 0.08])


def doc(time):
    A = "Phi" if time == "discrete" else "A"
    B = "Gamma_u" if time == "discrete" else "B"
    Bw = "Gamma_w" if time == "discrete" else "B_w"
    return {
        "time": time, "dt": 0.1, "states": ["x1", "x2", "x3"], "inputs": ["u1", "u2"],
        "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
        "matrices": {A: [["-a/4", 0.1, 0.0], ["b*c", "-1/tau + 0.5", 0.2],
                         [0.0, "c/(1+b)", "-0.3"]],
                     B: [["b", 0.0], [1.0, "d"], [0.0, 0.5]],
                     Bw: [[1.0, 0.0], ["e", 1.0], [0.0, 0.3]],
                     "H": [[1.0, "f", 0.0], [0.0, 1.0, "g*2"]],
                     "D": [["d - e", 0.0], [0.0, 0.0]]},
        "noise": {"Q": Q.tolist(), "R": {"diag": [0.05, 0.08]}},
        "initial_state": {"mean": [0.1, 0.0, -0.2], "covariance": {"diag": [1.0, 2.0, 0.5]}},
        "parameters": {k: {"initial": float(v)} for k, v in zip(NAMES, THETA)},
    }


def matrices(theta, time):
    a, b, c, tau, d, e, f, g = theta
    A = np.array([[-a / 4, 0.1, 0.0], [b * c, -1 / tau + 0.5, 0.2], [0.0, c / (1 + b), -0.3]])
    B = np.array([[b, 0.0], [1.0, d], [0.0, 0.5]])
    Bw = np.array([[1.0, 0.0], [e, 1.0], [0.0, 0.3]])
    H = np.array([[1.0, f, 0.0], [0.0, 1.0, 2 * g]])
    D = np.array([[d - e, 0.0], [0.0, 0.0]])
    if time == "continuous":
        M = np.zeros((7, 7))
        M[:3, :3], M[:3, 3:5], M[:3, 5:] = A, B, Bw
        E = expm(M * 0.1)
        A, B, Bw = E[:3, :3], E[:3, 3:5], E[:3, 5:]
    return System(A, B, Bw, H, D, Q, R)


@pytest.mark.parametrize("time", ["discrete", "continuous"])
def test_gradient_matches_central_differences_of_dense_cost(time):
    rng = np.random.default_rng(11)
    N = 30
    u = rng.normal(size=(N, 2))
    z = rng.normal(size=(N, 2))
    z[4, 1] = np.nan
    z[9] = np.nan
    model = model_from_dict(doc(time))
    P0 = np.diag([1.0, 2.0, 0.5])
    x0bar = np.array([0.1, 0.0, -0.2])
    method = get_method("smoothing-id")
    problem = Problem(model, Dataset.of([make_maneuver(u, z)]))
    J, grad = method.evaluate(problem, THETA, method.parse_options({}))

    def dense(theta):
        return dense_map(matrices(theta, time), u, z, x0bar, P0)[2]

    assert J == pytest.approx(dense(THETA), rel=1e-9)
    fd = np.zeros_like(THETA)
    for i in range(THETA.size):
        h = 1e-5 * max(1.0, abs(THETA[i]))
        e = np.zeros_like(THETA)
        e[i] = h
        fd[i] = (dense(THETA + e) - dense(THETA - e)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_multi_maneuver_gradient_is_weighted_sum():
    """Eq. 40: ∇J_T = Σ α_j ∇J_j, and J_T = Σ α_j J_j (eq. 37), checked against dense J*."""
    rng = np.random.default_rng(5)
    model = model_from_dict(doc("continuous"))
    mans = [make_maneuver(rng.normal(size=(N, 2)), rng.normal(size=(N, 2))) for N in (20, 35)]
    method = get_method("smoothing-id")
    opts = method.parse_options({})
    alphas = (0.7, 1.8)
    JT, gT = method.evaluate(Problem(model, Dataset.of(mans, alphas)), THETA, opts)
    parts = [method.evaluate(Problem(model, Dataset.of([m])), THETA, opts) for m in mans]
    assert JT == pytest.approx(sum(a * p[0] for a, p in zip(alphas, parts)), rel=1e-12)
    np.testing.assert_allclose(gT, sum(a * p[1] for a, p in zip(alphas, parts)), rtol=1e-10)
    x0bar, P0 = np.array([0.1, 0.0, -0.2]), np.diag([1.0, 2.0, 0.5])
    dense = sum(a * dense_map(matrices(THETA, "continuous"), m.u,
                              np.where(m.mask, m.z, np.nan), x0bar, P0)[2]
                for a, m in zip(alphas, mans))
    assert JT == pytest.approx(dense, rel=1e-9)


def test_one_smoothing_pass_per_maneuver_whatever_p():
    model = model_from_dict(doc("discrete"))
    rng = np.random.default_rng(0)
    mans = [make_maneuver(rng.normal(size=(25, 2)), rng.normal(size=(25, 2))) for _ in range(3)]
    problem = Problem(model, Dataset.of(mans))
    method = get_method("smoothing-id")
    method.evaluate(problem, THETA, method.parse_options({}))
    assert dict(problem.passes) == {"smoother": 3}


def test_prior_term_enters_cost_and_gradient():
    d = doc("discrete")
    d["parameters"]["a"].update(prior_mean=1.0, prior_std=0.5)
    rng = np.random.default_rng(2)
    man = make_maneuver(rng.normal(size=(20, 2)), rng.normal(size=(20, 2)))
    method = get_method("smoothing-id")
    opts = method.parse_options({})
    J1, g1 = method.evaluate(Problem(model_from_dict(d), Dataset.of([man])), THETA, opts)
    J0, g0 = method.evaluate(Problem(model_from_dict(doc("discrete")), Dataset.of([man])),
                             THETA, opts)
    assert J1 - J0 == pytest.approx(0.5 * ((1.1 - 1.0) / 0.5) ** 2, rel=1e-12)
    assert g1[0] - g0[0] == pytest.approx((1.1 - 1.0) / 0.25, rel=1e-10)
