"""CI checks of the benchmark's claims (issue 5): exact pass counts, and relative CPU —
smoothing-id's gradient is cheaper than filter-error ML's and the augmented smoother's,
and its cost does not grow with the number of parameters while ML's does. Ratios are
medians of interleaved repeats, asserted with wide margins; no absolute time is asserted."""
import csv

import numpy as np
import pytest

from idbench.cli import main
from idbench.data import Dataset
from idbench.method import get_method
from idbench.perf import bo105_model, long_record, time_evaluations
from idbench.problem import Problem
from idbench.simulate import find_scenario

ML_STEADY = {"steady_state": "true"}


def scalar_problem():
    sc = find_scenario("scalar-doublet")
    return sc.model("correct-q"), sc.simulate(1)


def bo105_problem(p, N=300):
    _, model = bo105_model(p)
    return model, Dataset.of([long_record(N)])


@pytest.mark.parametrize("case", ["scalar", "bo105-p2", "bo105-p58"])
def test_exact_pass_counts(case):
    model, data = scalar_problem() if case == "scalar" else bo105_problem(
        int(case.split("p")[-1]), N=60)
    p = model.p
    for name, opts, expected in [
            ("smoothing-id", {}, {"smoother": 1}),
            ("filter-error-ml", ML_STEADY, {"filter": 1, "sensitivity": p}),
            ("augmented-smoother", {}, {"augmented_smoother": 1})]:
        method = get_method(name)
        problem = Problem(model, data)
        J, g = method.evaluate(problem, model.theta0, method.parse_options(opts))
        assert np.isfinite(J) and g.shape == (p,)
        passes = {k: v for k, v in problem.passes.items() if k != "propagation"}
        assert passes == expected, name


def _gradient_times(model, data, repeats):
    jobs = {}
    for name, opts in [("smoothing-id", {"steady_state": "true"}),
                       ("filter-error-ml", ML_STEADY), ("augmented-smoother", {})]:
        method = get_method(name)
        jobs[name] = (method, Problem(model, data), model.theta0, method.parse_options(opts))
    return {k: v[0] for k, v in time_evaluations(jobs, repeats).items()}


@pytest.mark.parametrize("case", ["scalar", "bo105"])
def test_smoothing_gradient_is_cheaper_than_ml_and_augmented(case):
    model, data = scalar_problem() if case == "scalar" else bo105_problem(58, N=200)
    t = _gradient_times(model, data, repeats=15 if case == "scalar" else 3)
    assert t["smoothing-id"] < t["filter-error-ml"], t
    assert t["smoothing-id"] < t["augmented-smoother"], t


def test_p_scaling_smoothing_flat_ml_grows():
    si, ml = get_method("smoothing-id"), get_method("filter-error-ml")
    jobs = {}
    for p in (2, 58):
        model, data = bo105_problem(p, N=8000)
        jobs[("si", p)] = (si, Problem(model, data), model.theta0,
                           si.parse_options({"steady_state": "true"}))
        jobs[("ml", p)] = (ml, Problem(model, data), model.theta0, ml.parse_options(ML_STEADY))
    t = {k: v[0] for k, v in time_evaluations(jobs, repeats=3).items()}
    assert t[("si", 58)] < 2.0 * t[("si", 2)], t
    assert t[("ml", 58)] > 10.0 * t[("ml", 2)], t


def test_bench_quick_writes_contract_files(tmp_path):
    assert main(["bench", "scalar-doublet", "--seeds", "2", "--quick", "--output",
                 str(tmp_path)]) == 0
    expected = {
        "runs.csv": ["scenario", "variant", "method", "seed", "converged", "iterations",
                     "cost", "cpu_total_s", "cpu_gradient_s", "gradient_passes"],
        "estimates.csv": ["scenario", "variant", "method", "seed", "parameter", "estimate",
                          "crb", "truth"],
        "ratios.csv": ["scenario", "variant", "measure", "method", "baseline", "ratio",
                       "paper_ratio"],
        "table1.csv": ["variant", "parameter", "method", "estimate", "crb", "paper_estimate",
                       "paper_crb"],
    }
    for name, cols in expected.items():
        with open(tmp_path / name) as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == cols, name
        assert len(rows) > 1, name
    with open(tmp_path / "trace.csv") as fh:
        head = next(csv.reader(fh))
    assert head[:7] == ["scenario", "variant", "method", "seed", "iteration", "cost",
                        "cost_normalized"]
    assert {"theta_a", "theta_h", "grad_a", "grad_h"} <= set(head)
    with open(tmp_path / "runs.csv") as fh:
        runs = list(csv.DictReader(fh))
    assert len(runs) == 2 * 2 * 3  # seeds × variants × methods
    passes = {r["method"]: int(r["gradient_passes"]) for r in runs}
    assert passes == {"smoothing-id": 1, "filter-error-ml": 3, "augmented-smoother": 1}
    with open(tmp_path / "table1.csv") as fh:
        t1 = list(csv.DictReader(fh))
    assert len(t1) == 12 and all(float(r["paper_crb"]) > 0 for r in t1)
    report = (tmp_path / "REPORT.md").read_text()
    assert "Table 1" in report and "CPU ratios" in report
    assert (tmp_path / "fig1_gradients.png").stat().st_size > 10000
    assert (tmp_path / "fig2_convergence.png").stat().st_size > 10000


def test_monte_carlo_results_do_not_depend_on_jobs(tmp_path):
    from idbench.harness import Cell, run_cells
    cells = [Cell("scalar-doublet", v, m, s) for s in (3, 4) for v in ("correct-q", "wrong-q")
             for m in ("smoothing-id", "filter-error-ml")]
    serial = run_cells(cells, jobs=1, progress=False)
    parallel = run_cells(cells, jobs=2, progress=False)
    assert [r["estimates"] for r in serial] == [r["estimates"] for r in parallel]


def test_dask_local_cluster_gives_the_serial_results():
    """A real LocalCluster with two worker processes fits the cells; identical rows."""
    pytest.importorskip("distributed")
    from idbench.harness import Cell, run_cells
    cells = [Cell("scalar-doublet", v, m, s) for s in (5, 6) for v in ("correct-q", "wrong-q")
             for m in ("smoothing-id", "augmented-smoother")]
    serial = run_cells(cells, jobs=1, progress=False)
    on_dask = run_cells(cells, jobs=2, progress=False, dask="local")
    assert [r["estimates"] for r in serial] == [r["estimates"] for r in on_dask]
    assert [r["trace"] for r in serial] == [r["trace"] for r in on_dask]
