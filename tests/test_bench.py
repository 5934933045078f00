"""CI checks of the benchmark's claims (issue 5): exact pass counts, and relative CPU —
smoothing-id's gradient is cheaper than filter-error ML's and the augmented smoother's,
and its cost does not grow with the number of parameters while ML's does. Ratios are
medians of interleaved repeats, asserted with wide margins; no absolute time is asserted."""
import csv
from pathlib import Path

import numpy as np
import pytest

from idbench.cli import main
from idbench.data import Dataset
from idbench.method import get_method
from idbench.perf import bo105_model, long_record, time_evaluations
from idbench.problem import Problem
from idbench.simulate import find_scenario

ML_STEADY = {"steady_state": "true", "gradient": "sensitivity"}   # the paper's ML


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
            ("filter-error-ml", {"steady_state": "true", "gradient": "adjoint"},
             {"filter": 1, "adjoint": 1}),
            ("smoothing-ml", {"steady_state": "true"}, {"smoother": 1}),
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
    # ML: p + 1 sensitivity filters, stacked (BLAS 3): 22× the flops at p = 58 as at p = 2
    # (perf.flops), 4× the time measured here as the per-sample overhead dominates p = 2
    assert t[("ml", 58)] > 2.5 * t[("ml", 2)], t
    assert t[("ml", 58)] / t[("ml", 2)] > 1.5 * t[("si", 58)] / t[("si", 2)], t


def test_bench_quick_writes_contract_files(tmp_path):
    assert main(["bench", "scalar-doublet", "--seeds", "2", "--quick", "--output",
                 str(tmp_path)]) == 0
    expected = {
        "runs.csv": ["scenario", "variant", "method", "seed", "converged", "iterations",
                     "cost", "cpu_total_s", "cpu_gradient_s", "gradient_passes", "optimality"],
        "estimates.csv": ["scenario", "variant", "method", "seed", "parameter", "estimate",
                          "crb", "truth"],
        "ratios.csv": ["scenario", "variant", "measure", "method", "baseline", "ratio",
                       "paper_ratio"],
        "table1.csv": ["variant", "parameter", "method", "estimate", "crb", "paper_estimate",
                       "paper_crb"],
    }
    for name, cols in expected.items():   # columns may be added at the end, never moved
        with open(tmp_path / name) as fh:
            rows = list(csv.reader(fh))
        assert rows[0][:len(cols)] == cols, name
        assert len(rows) > 1, name
    with open(tmp_path / "trace.csv") as fh:
        head = next(csv.reader(fh))
    assert head[:7] == ["scenario", "variant", "method", "seed", "iteration", "cost",
                        "cost_normalized"]
    assert {"theta_a", "theta_h", "grad_a", "grad_h"} <= set(head)
    with open(tmp_path / "runs.csv") as fh:
        runs = list(csv.DictReader(fh))
    # seeds × variants × methods (smoothing-id as BFGS and Newton, filter-error-ml with
    # sensitivities and with its adjoint gradient)
    assert len(runs) == 2 * 2 * 6
    passes = {r["method"]: int(r["gradient_passes"]) for r in runs}
    # the measured cost of the first cost-and-gradient evaluation (augmented smoother with
    # the smoothed start: 3 per maneuver)
    # Newton: the first evaluation is the trial's smoothing pass + the tangent pass's own,
    # and as the scalar example's Hessian is indefinite at the start (docs/methods.md §5)
    # a second pair for the Gauss–Newton matrix
    assert passes == {"smoothing-id": 1, "filter-error-ml": 3, "augmented-smoother": 3,
                      "smoothing-ml": 1, "smoothing-id/newton": 4,
                      "filter-error-ml/adjoint": 2}
    # the remaining Newton step at the answer: below 1e-3 CRB where stop=optimal converged
    newton = [r for r in runs if r["method"] == "smoothing-id/newton"]
    assert newton and all(r["converged"] == "True" and float(r["optimality"]) < 1e-3
                          for r in newton)
    with open(tmp_path / "table1.csv") as fh:
        t1 = list(csv.DictReader(fh))
    paper = [r for r in t1 if r["method"] in ("smoothing-id", "filter-error-ml",
                                              "augmented-smoother")]   # the paper's three
    assert len(paper) == 12 and all(float(r["paper_crb"]) > 0 for r in paper)
    assert len(t1) == 24 and all(r["paper_crb"] == "" for r in t1 if r not in paper)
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


# -- scenario files: every seed from the file given; declarations drive the report ---------

SCALAR = Path(find_scenario("scalar-doublet").path)


def _copy_scalar(tmp_path, name="my-scalar", **replace):
    """A copy of scalar-doublet.toml under another name, with text replaced."""
    text = SCALAR.read_text().replace('name = "scalar-doublet"', f'name = "{name}"')
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _fit(scenario, variant, method, seed):
    m = get_method(method)
    from idbench.scenario import method_options
    res = m.fit(Problem(scenario.model(variant), scenario.simulate(seed)),
                method_options(scenario, m, variant))
    return dict(zip(res.names, res.estimates))


def test_edited_copy_is_used_for_every_seed_and_worker(tmp_path):
    """The truth of the copy (a = 0.8) in every seed's truth column, and every seed's
    estimates those of a fit of the copy's data — with joblib workers for seeds 2, 3."""
    path = _copy_scalar(tmp_path, **{"a = { initial = 0.7, true = 0.9 }":
                                     "a = { initial = 0.7, true = 0.8 }"})
    out = tmp_path / "out"
    assert main(["bench", str(path), "--seeds", "3", "--quick", "--jobs", "2", "--methods",
                 "smoothing-id,filter-error-ml", "--output", str(out)]) == 0
    est = _rows(out / "estimates.csv")
    assert {r["seed"] for r in est} == {"1", "2", "3"}
    assert {r["scenario"] for r in est} == {"my-scalar"}
    assert {r["truth"] for r in est if r["parameter"] == "a"} == {"0.8"}
    copy, shipped = find_scenario(str(path)), find_scenario("scalar-doublet")
    for seed in (1, 2, 3):
        for method in ("smoothing-id", "filter-error-ml"):
            got = {r["parameter"]: float(r["estimate"]) for r in est
                   if r["seed"] == str(seed) and r["method"] == method
                   and r["variant"] == "correct-q"}
            assert got == _fit(copy, "correct-q", method, seed), (seed, method)
            assert got != _fit(shipped, "correct-q", method, seed), (seed, method)
    report = (out / "REPORT.md").read_text()
    assert "Table 1" in report and "Scalar example" in report
    assert not (out / ".partial").exists()


def test_dask_workers_read_the_cells_file(tmp_path):
    pytest.importorskip("distributed")
    from idbench.harness import Cell, run_cells
    path = _copy_scalar(tmp_path, **{"h = { initial = 0.3, true = 0.5 }":
                                     "h = { initial = 0.3, true = 0.7 }"})
    cells = [Cell(str(path), "correct-q", "smoothing-id", s) for s in (2, 3)]
    rows = run_cells(cells, jobs=2, progress=False, dask="local")
    truth = {r[7] for out in rows for r in out["estimates"] if r[4] == "h"}
    assert truth == {0.7}
    assert [r["estimates"] for r in rows] == [r["estimates"] for r in
                                              run_cells(cells, jobs=1, progress=False)]


def _bad_bench(capsys, tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    code = main(["bench", str(path), "--seeds", "2", "--quick", "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(path) in err and field in err, err
    assert not out.exists()          # nothing written, no .partial/ left behind


def test_scenario_file_is_checked_before_anything_runs(tmp_path, capsys):
    text = SCALAR.read_text()
    no_sim = text.split("[simulation]")[0] + "[variants.correct-q]\n"
    _bad_bench(capsys, tmp_path, no_sim, "simulation")
    cases = [
        (text.replace("a = { initial = 0.7, true = 0.9 }", "a = { initial = 0.7 }"),
         "parameters.a"),
        (text.replace('methods = ["smoothing-id"', 'methods = ["no-such"'), "bench.methods"),
        (text.replace("[bench.options.filter-error-ml]\nsteady_state = true",
                      "[bench.options.filter-error-ml]\nsteady_state = 7"),
         "bench.options.filter-error-ml.steady_state"),
        (text.replace("a = [0.55, 1.05, 41]", "b = [0.55, 1.05, 41]"), "bench.grid.b"),
        (text.replace('design = "doublet"', 'design = "wiggle"'), "design"),
        (text.replace('sections = ["table1"', 'sections = ["tables"'), "bench.report.sections"),
        (text.replace('"iterations smoothing-id (scalar example)"', '"iterations of nothing"'),
         "bench.report.claims[5]"),
        (text.replace('parameter = "a"', 'parameter = "q"'), "bench.report.fig2.parameter"),
        (text + "\n[bench.report.extra]\nx = 1\n", "bench.report.extra"),
    ]
    for bad, field in cases:
        _bad_bench(capsys, tmp_path, bad, field)


def test_two_scenarios_with_one_name_are_an_input_error(tmp_path, capsys):
    copy = _copy_scalar(tmp_path, name="scalar-doublet")
    code = main(["bench", "scalar-doublet", str(copy), "--output", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "name" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_scenario_without_report_table_gets_the_generic_report(tmp_path):
    """Any file with [simulation] and [bench]: estimates, Monte Carlo, initial states
    (diffuse x0), the convergence figure, CPU ratios — and no paper claims."""
    text = SCALAR.read_text().split("# What `idbench report` shows")[0]
    text = text.replace('name = "scalar-doublet"', 'name = "plain"').replace(
        "covariance = [[0.0]]", 'covariance = "diffuse"').replace("[bench.grid]", "[x]")
    text = text.split("[x]")[0]
    path = tmp_path / "plain.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["bench", str(path), "--seeds", "3", "--quick", "--output", str(out)]) == 0
    report = (out / "REPORT.md").read_text()
    for heading in ("## Scenario plain", "### Estimates ± CRB (correct-q, seed 1)",
                    "### Monte Carlo check", "### Initial states", "### Convergence",
                    "## CPU ratios", "## Iterations to convergence"):
        assert heading in report, heading
    assert "### Table 1" not in report and not (out / "fig1_gradients.png").exists()
    assert (out / "fig2_convergence.png").stat().st_size > 10000
    assert {r["paper_ratio"] for r in _rows(out / "ratios.csv")} == {""}
    assert _rows(out / "table1.csv") == []


def test_no_scenario_name_in_harness_or_report():
    from idbench.simulate import list_scenarios
    root = Path(__file__).resolve().parent.parent / "idbench"
    for module in ("harness.py", "report.py"):
        text = (root / module).read_text()
        for name in list_scenarios():
            assert name not in text, (module, name)


def test_layers_have_no_cycle():
    """perf and report do not import the harness (the campaigns sit above them)."""
    import subprocess
    import sys
    code = ("import sys, idbench.perf, idbench.report, idbench.timing, idbench.io; "
            "assert 'idbench.harness' not in sys.modules, 'harness imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_progress_bar_reaches_100_percent(capsys):
    from idbench.harness import Cell, run_cells
    cells = [Cell("scalar-doublet", "correct-q", "smoothing-id", s) for s in range(2, 22)]
    run_cells(cells, jobs=1, progress=True)
    err = capsys.readouterr().err
    assert "20/20" in err and "100%" in err, err


def test_input_error_during_the_campaign_leaves_no_partial(tmp_path, capsys, monkeypatch):
    from idbench import harness

    def no_scheduler(cells, address, jobs):
        raise harness.InputError("option", "--dask", f"no scheduler at {address}")
    monkeypatch.setattr(harness, "_dask_results", no_scheduler)
    out = tmp_path / "out"
    code = main(["bench", "scalar-doublet", "--seeds", "2", "--quick", "--dask", "nowhere",
                 "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "--dask" in err, err
    assert not out.exists()
