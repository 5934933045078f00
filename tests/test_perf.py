"""Issue 7: the peers of the performance study compute what idbench computes, statsmodels-ml
fits the same likelihood as filter-error-ml, `bench perf --quick` writes its files, and the
steady smoother's memory grows linearly in N. No test asserts an absolute time."""
import csv
import math

import numpy as np
import pytest

from idbench import perf
from idbench.cli import main
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario
from idbench.smoother import kalman
from oracles import random_system

pytest.importorskip("statsmodels")
LN2PI = math.log(2 * math.pi)


def scalar():
    sc = find_scenario("scalar-doublet")
    return sc.model("correct-q"), sc.simulate(1)


def mimo_model(system, x0, P0):
    """A discrete model file whose matrices are ``system`` (Φ[0, 0] as the parameter a)."""
    n, m = system.H.shape[1], system.H.shape[0]
    q, nu = system.Gamma_w.shape[1], system.Gamma_u.shape[1]
    Phi = system.Phi.tolist()
    Phi[0][0] = "a"
    doc = {"time": "discrete", "states": [f"x{i}" for i in range(n)],
           "inputs": [f"u{i}" for i in range(nu)], "outputs": [f"y{i}" for i in range(m)],
           "noises": [f"w{i}" for i in range(q)],
           "matrices": {"Phi": Phi, "Gamma_u": system.Gamma_u.tolist(),
                        "Gamma_w": system.Gamma_w.tolist(), "H": system.H.tolist(),
                        "D": system.D.tolist()},
           "noise": {"Q": system.Q.tolist(), "R": system.R.tolist()},
           "initial_state": {"mean": list(map(float, x0)), "covariance": P0.tolist()},
           "parameters": {"a": {"initial": float(system.Phi[0, 0])}}}
    return model_from_dict(doc)


def exact_minus_loglike(model, man):
    """idbench's exact likelihood: −ln L = ½Σeᵀ Σ⁻¹e + ½Σ ln|Σ_k| + (count/2) ln 2π."""
    s = model.system(model.theta0)
    P0 = model.P0 if model.P0 is not None else None
    _, _, quad, logdet, count = kalman(s, man, model.x0, P0)
    return quad + 0.5 * logdet + 0.5 * count * LN2PI, count


def test_statsmodels_loglike_equals_exact_likelihood_scalar():
    model, data = scalar()
    man = data.maneuvers[0]
    sm = get_method("statsmodels-ml")
    mod = sm.models(Problem(model, data))[0]
    nll, count = exact_minus_loglike(model, man)
    assert -mod.loglike(model.theta0) == pytest.approx(nll, rel=1e-8)
    ml = get_method("filter-error-ml")
    J, _ = ml.evaluate(Problem(model, data), model.theta0,
                       ml.parse_options({"steady_state": "false"}))
    assert J + 0.5 * count * LN2PI == pytest.approx(nll, rel=1e-8)


def test_statsmodels_loglike_equals_exact_likelihood_mimo():
    rng = np.random.default_rng(21)
    s = random_system(rng, n=4, m=3, q=2, nu=2)
    N = 80
    u, z = rng.normal(size=(N, 2)), rng.normal(size=(N, 3))
    z[3, 1] = np.nan            # one channel missing
    z[10] = np.nan              # a whole sample missing
    x0, P0 = rng.normal(size=4), np.diag(rng.uniform(0.3, 2.0, 4))
    model = mimo_model(s, x0, P0)
    man = make_maneuver(u, z)
    data = Dataset.of([man])
    mod = get_method("statsmodels-ml").models(Problem(model, data))[0]
    nll, count = exact_minus_loglike(model, man)
    assert count == N * 3 - 4
    assert -mod.loglike(model.theta0) == pytest.approx(nll, rel=1e-8)
    ml = get_method("filter-error-ml")
    J, _ = ml.evaluate(Problem(model, data), model.theta0,
                       ml.parse_options({"steady_state": "false"}))
    assert J + 0.5 * count * LN2PI == pytest.approx(nll, rel=1e-8)


def test_statsmodels_ml_matches_filter_error_ml_exact():
    model, data = scalar()
    sm, ml = get_method("statsmodels-ml"), get_method("filter-error-ml")
    r_sm = sm.fit(Problem(model, data), sm.parse_options({}))
    r_ml = ml.fit(Problem(model, data), ml.parse_options({"steady_state": "false"}))
    assert r_sm.converged and r_ml.converged
    assert np.all(np.abs(r_sm.estimates - r_ml.estimates) < 0.05 * r_ml.crb)
    assert r_sm.cost == pytest.approx(r_ml.cost, abs=1e-6)
    # CRBs of the same likelihood: statsmodels' numerical Hessian vs the Fisher information
    np.testing.assert_allclose(r_sm.crb, r_ml.crb, rtol=0.1)
    assert r_sm.passes["filter"] > 0 and r_sm.trace[0].cost > r_sm.cost
    assert r_sm.to_json()["method"] == "statsmodels-ml"


def test_filterpy_filtered_states_equal_idbench_kalman():
    pytest.importorskip("filterpy")
    rng = np.random.default_rng(5)
    s = random_system(rng, n=3, m=2, q=3, nu=1)
    from idbench.model import System
    s = System(s.Phi, np.zeros((3, 0)), s.Gamma_w, s.H, np.zeros((2, 0)), s.Q, s.R)
    N = 50
    man = make_maneuver(np.zeros((N, 0)), rng.normal(size=(N, 2)))
    x0, P0 = rng.normal(size=3), np.eye(3) * 0.6
    _, xfilt, _, _, _ = kalman(s, man, x0, P0)
    mu, _ = perf.filterpy_filter_smoother(s, man, x0, P0)
    np.testing.assert_allclose(mu, xfilt, rtol=1e-9, atol=1e-10)


def test_bench_perf_quick_writes_all_columns(tmp_path, monkeypatch):
    # the --quick code path end to end, on short records so that it stays fast
    monkeypatch.setattr(perf, "QUICK_SIZES", (300,))
    monkeypatch.setattr(perf, "QUICK_MEMORY_SIZES", (300,))
    monkeypatch.setattr(perf, "PEAK_N_QUICK", 400)
    monkeypatch.setattr(perf.jax_peer, "available", lambda: False)  # tests/test_jax_peer.py
    assert main(["bench", "perf", "--quick", "--output", str(tmp_path)]) == 0
    with open(tmp_path / "perf.csv") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames[:8] == ["implementation", "n", "m", "nu", "p", "N",
                                         "seconds", "peak_mb"]
        assert {"flops", "fraction_of_peak", "extrapolated"} <= set(reader.fieldnames)
        rows = list(reader)
    got = {(r["implementation"], r["n"]) for r in rows}
    assert got == {(i, n) for i in perf.IMPLEMENTATIONS for n in ("1", "12")
                   if n == "12" or i not in perf.P_STUDY}
    # smoothing-ml's p study: the same BO-105 record with 2 and with 58 + 11 parameters
    assert {r["p"] for r in rows if r["implementation"] in perf.P_STUDY} == {"2", "69"}
    for r in rows:
        assert float(r["seconds"]) > 0
        if r["flops"]:          # the adjoint and likelihood rows have no flop model
            assert float(r["flops"]) > 0 and 0 < float(r["fraction_of_peak"]) < 1
    steady = [r for r in rows if r["implementation"] == "smoothing-id-steady" and r["n"] == "12"]
    assert float(steady[0]["peak_mb"]) > 0
    assert (tmp_path / "perf.png").stat().st_size > 0
    assert "Goals" in (tmp_path / "perf.md").read_text()


def test_steady_smoother_memory_grows_linearly():
    (p1, _), (p2, _) = perf.peak_memory(200_000), perf.peak_memory(400_000)
    per_sample = (p2 - p1) * 2 ** 20 / 200_000
    assert 0 < per_sample < 40 * 12 * 8, per_sample   # O(n) doubles per sample


def test_timing_protocol_interleaves_and_counts():
    """idbench.timing, the one protocol behind every CPU number: rounds rotate the order,
    each job gets its count of samples, a batch is timed as one sample."""
    from idbench import timing
    calls = []
    jobs = {k: (calls.append, (k,)) for k in "abc"}
    samples = timing.interleaved(jobs, {"a": 3, "b": 1, "c": 2}, batches={"c": 4})
    assert calls == ["a", "b"] + ["c"] * 4 + ["c"] * 4 + ["a"] + ["a"]
    assert {k: len(v) for k, v in samples.items()} == {"a": 3, "b": 1, "c": 2}
    calls.clear()
    timing.interleaved(jobs, 2, groups=[["a", "b"], ["c"]])
    assert calls == ["a", "b", "c", "c", "a", "b"]
    assert timing.quartiles([2.0]) == (2.0, 2.0, 2.0)
    assert timing.quartiles([1.0, 2.0, 3.0, 4.0, 5.0])[0] == 3.0


def test_perf_calls_repeated_at_a_length_are_warmed_up_first():
    """perf.time_calls: an untimed first call of every implementation timed more than once,
    none for one timed once; then the interleaved samples."""
    calls = []
    jobs = {k: (lambda k=k: calls.append(k)) for k in "abc"}
    samples = perf.time_calls(jobs, {"a": 2, "b": 1})
    assert calls == ["a", "a", "b", "a"]
    assert {k: len(v) for k, v in samples.items()} == {"a": 2, "b": 1}


def test_one_writer_for_every_table(tmp_path):
    from idbench.io import write_table
    path = tmp_path / "t.csv"
    write_table(path, ["x", "y", "z"], [[0.1, math.nan, np.bool_(True)],
                                        [np.int64(3), 1e-300, "s"]])
    assert path.read_text() == "x,y,z\n0.1,,True\n3,1e-300,s\n"
    assert not list(tmp_path.glob(".*.tmp"))
