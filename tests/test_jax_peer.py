"""The JAX peer of `idbench bench perf` (idbench.jax_peer, issue 17 item 3): its matrices,
costs and gradients equal idbench's own — computed by idbench's engine (the hand-written
adjoint filters, the smoother), independent implementations — and without JAX the
perf study runs and says JAX is not installed."""
import sys

import numpy as np
import pytest

from idbench import jax_peer, perf
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem

NAMES = ["a", "b", "c", "tau", "d", "e", "f", "g"]
THETA = [1.1, 0.4, 0.7, 0.8, 0.3, -0.2, 0.15, 0.4]
N = 300


def small_model(time="discrete"):
    """Expressions with products and divisions in every matrix, a proper P_0, a prior on
    one parameter; 3 states, 2 outputs, 2 noises; continuous time: the ZOH through expm."""
    if time == "discrete":
        keys = ("Phi", "Gamma_u", "Gamma_w")
        A = [["0.9 - a/4", 0.1, 0.0], ["b*c/2", "0.8 - 0.2/tau", 0.2], [0.0, "c/(1+b)/3", 0.5]]
    else:
        keys = ("A", "B", "B_w")
        A = [["-a/4", 0.1, 0.0], ["b*c", "-1/tau + 0.5", 0.2], [0.0, "c/(1+b)", "-0.3"]]
    doc = {
        "time": time, "dt": 0.1, "states": ["x1", "x2", "x3"],
        "inputs": ["u1", "u2"], "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
        "matrices": {keys[0]: A, keys[1]: [["b", 0.0], [1.0, "d"], [0.0, 0.5]],
                     keys[2]: [[1.0, 0.0], ["e", 1.0], [0.0, 0.3]],
                     "H": [[1.0, "f", 0.0], [0.0, 1.0, "g*2"]],
                     "D": [["d - e", 0.0], [0.0, 0.0]]},
        "noise": {"Q": [[0.1, 0.02], [0.02, 0.2]], "R": {"diag": [0.05, 0.08]}},
        "initial_state": {"mean": [0.1, 0.0, -0.2], "covariance": {"diag": [1.0, 2.0, 0.5]}},
        "parameters": {k: {"initial": v} for k, v in zip(NAMES, THETA)},
    }
    doc["parameters"]["b"].update(prior_mean=0.5, prior_std=0.2)
    return model_from_dict(doc)


def small_record(n, seed=4):
    rng = np.random.default_rng(seed)
    return make_maneuver(rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), name=f"r{n}")


# idbench's own evaluation of the same cost: the hand-written adjoint filters for the
# likelihoods (idbench.adjoint), the smoother (envelope gradient) for J*
IDBENCH = {"jax-ml-exact": ("filter-error-ml", {"steady_state": "false", "gradient": "adjoint"}),
           "jax-ml-steady": ("filter-error-ml", {"steady_state": "true", "gradient": "adjoint"}),
           "jax-jstar-steady": ("smoothing-id", {"steady_state": "true"})}


@pytest.fixture(scope="module")
def peer():
    pytest.importorskip("jax")
    return jax_peer.Peer(small_model(), small_record(N))


def idbench_result(model, label):
    method, opts = IDBENCH[label]
    m = get_method(method)
    return m.evaluate(Problem(model, Dataset.of([small_record(N)])), model.theta0,
                      m.parse_options(opts))


def assert_equal_to_idbench(peer, model, label):
    J_ref, g_ref = idbench_result(model, label)
    peer.compile(label)
    J, g = peer.result(label)
    assert J == pytest.approx(J_ref, rel=1e-8)
    np.testing.assert_allclose(g, g_ref, rtol=1e-8, atol=1e-8 * np.max(np.abs(g_ref)))
    assert np.all(g != 0)                   # every parameter reaches the cost
    return J_ref, g_ref


@pytest.mark.parametrize("time", ["discrete", "continuous"])
def test_matrices_equal_idbench(time):
    jax = pytest.importorskip("jax")
    jax_peer.load()
    model = small_model(time)
    mine = jax.jit(jax_peer.system_function(model))(np.array(THETA))
    ref = model.system(np.array(THETA))
    for X, name in zip(mine, ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")):
        np.testing.assert_allclose(np.asarray(X), getattr(ref, name), rtol=0, atol=1e-13)
    if time == "continuous":
        assert np.all(ref.Gamma_w[2] != 0)      # the ZOH filled what B_w leaves empty


@pytest.mark.parametrize("label", jax_peer.LABELS)
def test_cost_and_gradient_equal_idbench(peer, label):
    J_ref, g_ref = assert_equal_to_idbench(peer, small_model(), label)
    peer.check_system()
    peer.check(label, J_ref, g_ref)
    with pytest.raises(AssertionError, match=label):
        peer.check(label, J_ref * (1 + 1e-6), g_ref)
    with pytest.raises(AssertionError, match=label):
        peer.check(label, J_ref, g_ref * (1 + 1e-6))


def test_continuous_model_gradient_through_expm():
    pytest.importorskip("jax")
    model = small_model("continuous")
    assert_equal_to_idbench(jax_peer.Peer(model, small_record(N)), model, "jax-ml-steady")


def test_jstar_freezes_gains_inside_the_record(peer):
    """The transient of jax-jstar-steady ends inside the record, so the J* test compares
    the frozen-gain part too."""
    assert 8 < peer.transient < N // 2


def _small_study(monkeypatch):
    """perf's study on the small model (labelled bo105, so that the JAX rows run) with the
    three idbench rows the JAX rows are checked against."""
    keep = set(jax_peer.REFERENCE.values())
    calls = perf._calls
    monkeypatch.setattr(perf, "_workloads",
                        lambda: [("bo105", small_model(), small_record, {})])
    monkeypatch.setattr(perf, "_calls", lambda model, man, others=None: {
        k: f for k, f in calls(model, man, others).items() if k in keep})
    rows, peak = perf.perf_rows(sizes=(N,), memory_sizes=(), quick=True, peak=1e10,
                                progress=False)
    return rows, perf.summary(rows, peak)


def test_perf_rows_with_jax(monkeypatch):
    pytest.importorskip("jax")
    monkeypatch.setattr(perf, "JAX_MIN_N_QUICK", N)      # the JAX rows start at this short record
    rows, md = _small_study(monkeypatch)
    got = {r[0]: dict(zip(perf.PERF_COLUMNS, r)) for r in rows}
    assert set(perf.JAX_IMPLEMENTATIONS) <= set(got)
    for k in perf.JAX_IMPLEMENTATIONS:
        r = got[k]
        assert r["seconds"] > 0 and not r["extrapolated"] and r["repeats"] >= 1
        assert r["compile_s"] > 0 and r["temp_mb"] >= 0
    assert "| jax-ml-exact | 300 |" in md and "adjoint ML / JAX ML, steady" in md
    assert "JAX J* steady / steady smoothing pass" in md and jax_peer.MISSING not in md


def test_without_jax_the_study_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "jax", None)       # import jax → ImportError
    assert not jax_peer.available()
    with pytest.raises(ImportError, match="pip install idbench"):
        jax_peer.Peer(small_model(), small_record(N))
    rows, md = _small_study(monkeypatch)
    assert {r[0] for r in rows} == set(jax_peer.REFERENCE.values())
    assert jax_peer.MISSING in md and "JAX J*" not in md


def test_no_jax_rows_below_their_first_record_length(monkeypatch):
    """XLA compiles per record length: below JAX_MIN_N (JAX_MIN_N_QUICK in --quick) the
    study compiles no JAX row and writes none (nor an extrapolated one)."""
    pytest.importorskip("jax")
    monkeypatch.setattr(perf, "JAX_MIN_N_QUICK", N + 1)
    monkeypatch.setattr(jax_peer.Peer, "compile", lambda self, k: pytest.fail("compiled"))
    rows, md = _small_study(monkeypatch)
    assert {r[0] for r in rows} == set(jax_peer.REFERENCE.values())
