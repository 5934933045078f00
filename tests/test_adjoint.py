"""Adjoint gradient of the filter-error ML cost (idbench.adjoint; docs/methods.md §3).

References: the cost of filter-error-ml's own filter pass (steady state) and of
idbench.smoother.kalman (exact, time varying); central differences of those costs with
respect to every entry of Φ, Γu, Γw, H, D, Q, R, x̄_0 (and P_0); filter-error-ml's
sensitivity-filter gradient through a Model with expression parameters.
"""

import numpy as np
import pytest

from idbench import filter_ml
from idbench import filtering as flt
from idbench.adjoint import dataset_gradient, steady_cost_gradient, tv_cost_gradient
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import System, model_from_dict
from idbench.problem import Problem
from idbench.smoother import kalman

ML = get_method("filter-error-ml")
MATS = ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")
SYMMETRIC = ("Q", "R", "P0")


# -- reference costs (not the code under test) -----------------------------------------------

def steady_reference(system, man, x0bar):
    """filter-error-ml's steady cost (steady_state=true, riccati), assembled from the same
    idbench.filtering functions as its filter_pass."""
    pat, masks = man.patterns
    ss = flt.steady_gains(system)
    K = flt.pattern_gains(ss, system.H, masks)
    _, _, nu = flt.run_steady_filter(system, K, masks, pat, man.u, man.z, x0bar)
    Rt, _, logdet = flt.pattern_weights(ss.Rbar, masks)
    quad = flt.weigh(Rt, pat, nu, np.empty_like(nu))
    counts = np.bincount(pat[pat >= 0], minlength=masks.shape[0]).astype(float)
    return quad + 0.5 * float(counts @ logdet)


def tv_reference(system, man, x0bar, P0):
    _, _, quad, logdet, _ = kalman(system, man, x0bar, P0)
    return quad + 0.5 * logdet


# -- random MIMO models and records -------------------------------------------------------------

CASES = [  # n, m, q, nu, N, seed
    (2, 1, 1, 1, 40, 1),
    (3, 2, 2, 1, 60, 2),
    (4, 3, 2, 2, 25, 3),
    (3, 3, 1, 2, 50, 4),
]


def random_case(n, m, q, nu, N, seed, stable=True):
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, n))
    Phi *= (0.9 if stable else 1.05) / np.max(np.abs(np.linalg.eigvals(Phi)))
    A = rng.normal(size=(q, q))
    B = rng.normal(size=(m, m))
    system = System(Phi, rng.normal(size=(n, nu)), rng.normal(size=(n, q)),
                    rng.normal(size=(m, n)), rng.normal(size=(m, nu)),
                    0.3 * (A @ A.T / q + np.eye(q)), 0.2 * (B @ B.T / m + np.eye(m)))
    u = rng.normal(size=(N, nu))
    z = rng.normal(size=(N, m))
    z[0] = np.nan                         # missing samples …
    z[N // 3] = np.nan
    if m > 1:                             # … and missing single channels
        z[5, 0] = z[7, m - 1] = z[N // 2, 1] = np.nan
    C = rng.normal(size=(n, n))
    return system, make_maneuver(u, z), rng.normal(size=n), 0.5 * (C @ C.T / n + np.eye(n))


def central_differences(cost, system, x0bar, P0=None, h=1e-6):
    """∂cost/∂(each entry) by central differences; Q, R, P0 by symmetric pairs (the
    symmetric gradient G_ij = G_ji then satisfies dJ = ⟨G, E_ij + E_ji⟩ = 2G_ij)."""
    base = {k: np.array(getattr(system, k), dtype=float) for k in MATS}
    base["x0bar"] = np.array(x0bar, dtype=float)
    if P0 is not None:
        base["P0"] = np.array(P0, dtype=float)

    def at(vals):
        s = System(*(vals[k] for k in MATS))
        return cost(s, vals["x0bar"], vals.get("P0"))

    fd = {}
    for key, X in base.items():
        out = np.zeros_like(X)
        for pos in np.ndindex(X.shape):
            if key in SYMMETRIC and pos[0] > pos[1]:
                continue
            step = h * max(1.0, abs(X[pos]))
            vals = {k: v.copy() for k, v in base.items()}
            plus, minus = vals, {k: v.copy() for k, v in base.items()}
            for d, v in ((step, plus), (-step, minus)):
                v[key][pos] += d
                if key in SYMMETRIC and pos[0] != pos[1]:
                    v[key][pos[::-1]] += d
            dJ = (at(plus) - at(minus)) / (2 * step)
            if key in SYMMETRIC and pos[0] != pos[1]:
                out[pos] = out[pos[::-1]] = dJ / 2
            else:
                out[pos] = dJ
        fd[key] = out
    return fd


def assert_gradients(G, fd, rtol=1e-6):
    scale = max(np.max(np.abs(v)) for v in fd.values())
    for key, ref in fd.items():
        np.testing.assert_allclose(G[key], ref, rtol=rtol, atol=rtol * scale, err_msg=key)


# -- values -------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
def test_steady_value_is_filter_error_mls_cost(case):
    system, man, x0bar, _ = random_case(*case)
    J, _ = steady_cost_gradient(system, man, x0bar)
    assert J == pytest.approx(steady_reference(system, man, x0bar), rel=1e-12)


def test_steady_value_is_filter_pass_cost():
    """Through filter-error-ml's own filter_pass on a Problem (no prior, x̄_0 the model's)."""
    model = model_from_dict(doc("discrete"))
    data = two_maneuvers(model)
    problem = Problem(model, data)
    st = filter_ml.settings(ML.parse_options({"steady_state": "true"}))
    nom = filter_ml.filter_pass(problem, filter_ml.Setup(problem, st), THETA)
    system = model.system(THETA)
    J = sum(a * steady_cost_gradient(system, man, model.x0)[0]
            for man, a in zip(data.maneuvers, data.weights))
    assert J == pytest.approx(nom.cost, rel=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_tv_value_is_kalman_likelihood(case):
    system, man, x0bar, P0 = random_case(*case, stable=False)
    for P in (P0, np.zeros_like(P0)):
        J, _ = tv_cost_gradient(system, man, x0bar, P)
        assert J == pytest.approx(tv_reference(system, man, x0bar, P), rel=1e-12)


# -- gradients vs central differences ---------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
def test_steady_gradient_matches_central_differences(case):
    system, man, x0bar, _ = random_case(*case)
    _, G = steady_cost_gradient(system, man, x0bar)
    fd = central_differences(lambda s, x0, _: steady_reference(s, man, x0), system, x0bar)
    assert_gradients(G, fd)


@pytest.mark.parametrize("case", CASES)
def test_tv_gradient_matches_central_differences(case):
    system, man, x0bar, P0 = random_case(*case, stable=False)
    _, G = tv_cost_gradient(system, man, x0bar, P0)
    fd = central_differences(lambda s, x0, P: tv_reference(s, man, x0, P), system, x0bar, P0)
    assert_gradients(G, fd)


def test_tv_gradient_with_known_initial_state():
    system, man, x0bar, P0 = random_case(3, 2, 2, 1, 30, 9)
    P0 = np.zeros_like(P0)
    _, G = tv_cost_gradient(system, man, x0bar, P0)
    fd = central_differences(lambda s, x0, P: tv_reference(s, man, x0, P), system, x0bar, P0)
    assert_gradients(G, fd)


def checkpoint_case(N, seed, unmeasured=()):
    """random_case's model and record with extra gaps: whole samples ``unmeasured`` and one
    channel missing on either side of every 8-sample boundary counted from the end."""
    system, man, x0bar, P0 = random_case(3, 2, 2, 1, N, seed)
    z = np.where(man.mask, man.z, np.nan)
    z[list(unmeasured)] = np.nan
    for k in range(N % 8 or 8, N, 8):
        z[k - 1, 0] = z[k, 1] = np.nan
    return system, make_maneuver(man.u, z), x0bar, P0


@pytest.mark.parametrize("N, segment, unmeasured", [
    (43, 8, ()),                         # 43 = 3 + 5·8: a short first segment
    (48, 8, range(16, 24)),              # six segments, the third one never measured
], ids=["remainder", "unmeasured-segment"])
def test_tv_checkpointed_gradient_matches_central_differences(N, segment, unmeasured):
    system, man, x0bar, P0 = checkpoint_case(N, 12, unmeasured)
    J, G = tv_cost_gradient(system, man, x0bar, P0, segment=segment)
    assert J == pytest.approx(tv_reference(system, man, x0bar, P0), rel=1e-12)
    fd = central_differences(lambda s, x0, P: tv_reference(s, man, x0, P), system, x0bar, P0)
    assert_gradients(G, fd)


def test_tv_segments_agree_with_one_segment():
    """Segments of 5, 64 (= CHUNK: aligned chunks), 100 and 299 samples against one segment
    of all 300, also with a workspace reused across segment lengths."""
    from idbench.smoother import Workspace
    system, man, x0bar, P0 = checkpoint_case(300, 13, unmeasured=(63, 64, 200))
    J1, G1 = tv_cost_gradient(system, man, x0bar, P0, segment=300)
    ws = Workspace()
    for segment in (5, 64, 100, 299, 5):
        for w in (None, ws):
            J, G = tv_cost_gradient(system, man, x0bar, P0, w, segment=segment)
            assert J == pytest.approx(J1, rel=1e-12)
            for key, ref in G1.items():
                np.testing.assert_allclose(G[key], ref, rtol=1e-12,
                                           atol=1e-12 * np.max(np.abs(ref)),
                                           err_msg=f"{key}, segment {segment}")


def test_channel_never_measured_and_short_records():
    """A channel missing throughout (one pattern that is not the full one), N = 1 and 2."""
    system, man, x0bar, P0 = random_case(3, 3, 2, 1, 30, 6)
    z = np.where(man.mask, man.z, np.nan)
    z[:, 1] = np.nan
    for zz in (z, z[:1], z[:2]):
        m2 = make_maneuver(man.u[:zz.shape[0]], zz)
        J, G = steady_cost_gradient(system, m2, x0bar)
        assert J == pytest.approx(steady_reference(system, m2, x0bar), rel=1e-12, abs=1e-14)
        assert_gradients(G, central_differences(
            lambda s, x0, _, m2=m2: steady_reference(s, m2, x0), system, x0bar))
        J, G = tv_cost_gradient(system, m2, x0bar, P0)
        assert J == pytest.approx(tv_reference(system, m2, x0bar, P0), rel=1e-12, abs=1e-14)
        assert_gradients(G, central_differences(
            lambda s, x0, P, m2=m2: tv_reference(s, m2, x0, P), system, x0bar, P0))


def test_noise_free_decaying_state_is_flushed_not_subnormal():
    """A state without process noise whose variance decays below 1e-300 within the record
    (BO-105's lag states with a proper P_0): the flushed covariances change nothing visible."""
    Phi = np.array([[0.9, 0.1, 0.0], [-0.2, 0.8, 0.0], [0.0, 0.0, 0.3]])
    system = System(Phi, np.array([[1.0], [0.5], [1.0]]), np.array([[1.0], [0.3], [0.0]]),
                    np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]), np.zeros((2, 1)),
                    np.array([[0.1]]), np.diag([0.05, 0.08]))
    rng = np.random.default_rng(8)
    N = 700
    man = make_maneuver(rng.normal(size=(N, 1)), rng.normal(size=(N, 2)))
    x0bar, P0 = np.zeros(3), np.eye(3)
    J, G = tv_cost_gradient(system, man, x0bar, P0)
    assert J == pytest.approx(tv_reference(system, man, x0bar, P0), rel=1e-12)
    fd = central_differences(lambda s, x0, P: tv_reference(s, man, x0, P), system, x0bar, P0)
    assert_gradients(G, {k: fd[k] for k in ("Phi", "H", "R", "P0")})


def test_workspace_reuse_and_direct_pull_back():
    from idbench.smoother import Workspace
    model = model_from_dict(doc("continuous"))
    data = two_maneuvers(model)
    ws = Workspace()
    for steady in (True, False):
        ref = dataset_gradient(model, THETA, data, model.x0, model.P0, steady)
        for _ in range(2):
            got = dataset_gradient(model, THETA, data, model.x0, model.P0, steady, ws)
            assert got[0] == ref[0]
            np.testing.assert_array_equal(got[1], ref[1])
        # the raw G of one maneuver pulls back as it is (x0bar, P0 keys are ignored)
        man = data.maneuvers[0]
        system = model.system(THETA)
        J, G = (steady_cost_gradient(system, man, model.x0) if steady else
                tv_cost_gradient(system, man, model.x0, model.P0))
        one = dataset_gradient(model, THETA, Dataset.of([man]), model.x0, model.P0, steady)
        np.testing.assert_allclose(model.pull_back(THETA, G), one[1], rtol=1e-13)


def test_gradients_are_symmetric_where_the_matrix_is():
    system, man, x0bar, P0 = random_case(4, 3, 2, 2, 30, 5)
    for _, G in (steady_cost_gradient(system, man, x0bar),
                 tv_cost_gradient(system, man, x0bar, P0)):
        for key in SYMMETRIC:
            if key in G:
                np.testing.assert_array_equal(G[key], G[key].T)


# -- through a Model: against filter-error-ml's sensitivity gradient -------------------------

NAMES = ["a", "b", "c", "tau", "d", "e", "f", "g"]
THETA = np.array([1.1, 0.4, 0.7, 0.8, 0.3, -0.2, 0.15, 0.4])


def doc(time, P0=True):
    """tests/test_gradient.py's model: expressions in every matrix, three states, two outputs."""
    A = "Phi" if time == "discrete" else "A"
    B = "Gamma_u" if time == "discrete" else "B"
    Bw = "Gamma_w" if time == "discrete" else "B_w"
    if time == "discrete":
        Amat = [["0.9 - a/4", 0.1, 0.0], ["b*c/2", "0.8 - 0.2/tau", 0.2],
                [0.0, "c/(1+b)/3", 0.5]]
    else:
        Amat = [["-a/4", 0.1, 0.0], ["b*c", "-1/tau + 0.5", 0.2], [0.0, "c/(1+b)", "-0.3"]]
    return {
        "time": time, "dt": 0.1, "states": ["x1", "x2", "x3"], "inputs": ["u1", "u2"],
        "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
        "matrices": {A: Amat,
                     B: [["b", 0.0], [1.0, "d"], [0.0, 0.5]],
                     Bw: [[1.0, 0.0], ["e", 1.0], [0.0, 0.3]],
                     "H": [[1.0, "f", 0.0], [0.0, 1.0, "g*2"]],
                     "D": [["d - e", 0.0], [0.0, 0.0]]},
        "noise": {"Q": [[0.1, 0.02], [0.02, 0.2]], "R": {"diag": [0.05, 0.08]}},
        "initial_state": {"mean": [0.1, 0.0, -0.2],
                          "covariance": {"diag": [1.0, 2.0, 0.5]} if P0 else
                          [[0.0] * 3] * 3},
        "parameters": {k: {"initial": float(v)} for k, v in zip(NAMES, THETA)},
    }


def two_maneuvers(model, seed=3):
    rng = np.random.default_rng(seed)
    mans = []
    for N in (45, 30):
        u = rng.normal(size=(N, 2))
        z = rng.normal(size=(N, 2))
        z[0] = z[N // 2] = np.nan
        z[4, 1] = z[9, 0] = np.nan
        mans.append(make_maneuver(u, z))
    return Dataset.of(mans, [1.0, 0.6])


@pytest.mark.parametrize("time", ["discrete", "continuous"])
@pytest.mark.parametrize("steady", [True, False], ids=["steady", "tv"])
def test_theta_gradient_matches_filter_error_ml(time, steady):
    model = model_from_dict(doc(time))
    data = two_maneuvers(model)
    opts = ML.parse_options({"steady_state": str(steady).lower(), "sensitivity": "analytic",
                             "gradient": "sensitivity"})
    J_ml, g_ml = ML.evaluate(Problem(model, data), THETA, opts)
    J, g = dataset_gradient(model, THETA, data, model.x0, model.P0, steady=steady)
    assert J == pytest.approx(J_ml, rel=1e-12)
    np.testing.assert_allclose(g, g_ml, rtol=1e-8, atol=1e-8 * np.max(np.abs(g_ml)))


def test_noise_parameters_match_central_differences():
    """Q and R entries as expressions (filter-error-ml's analytic sensitivities leave them
    out): ∇θ against central differences of the cost, both filters."""
    d = doc("continuous")
    d["noise"] = {"Q": [["q1", "q12"], ["q12", 0.2]], "R": {"diag": ["r1", 0.08]}}
    extra = {"q1": 0.1, "q12": 0.02, "r1": 0.05}
    d["parameters"].update({k: {"initial": v} for k, v in extra.items()})
    model = model_from_dict(d)
    theta = np.concatenate([THETA, list(extra.values())])
    data = two_maneuvers(model)
    for steady in (True, False):
        def cost(th, steady=steady):
            s = model.system(th)
            return sum(a * (steady_reference(s, man, model.x0) if steady else
                            tv_reference(s, man, model.x0, model.P0))
                       for man, a in zip(data.maneuvers, data.weights))
        _, g = dataset_gradient(model, theta, data, model.x0, model.P0, steady)
        fd = np.array([(cost(theta + h) - cost(theta - h)) / (2 * h.sum())
                       for h in np.eye(theta.size) * 1e-6])
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))


@pytest.mark.parametrize("steady", [True, False], ids=["steady", "tv"])
def test_bo105_gradient_matches_filter_error_ml(steady):
    """The 12-state BO-105 model (p = 58, continuous time, noise-free lag states with a
    proper P_0) on a short closed-loop record."""
    from idbench.perf import bo105_model, long_record
    _, model = bo105_model()
    data = Dataset.of([long_record(300)])
    opts = ML.parse_options({"steady_state": str(steady).lower(), "sensitivity": "analytic",
                             "gradient": "sensitivity"})
    J_ml, g_ml = ML.evaluate(Problem(model, data), model.theta0, opts)
    J, g = dataset_gradient(model, model.theta0, data, model.x0, model.P0, steady=steady)
    assert J == pytest.approx(J_ml, rel=1e-12)
    np.testing.assert_allclose(g, g_ml, rtol=1e-8, atol=1e-8 * np.max(np.abs(g_ml)))
