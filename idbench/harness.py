"""Benchmark campaigns: scenarios × variants × methods × seeds, timed side by side.

Data flow is one way: scenario file → simulated data → method → FitResult → CSV rows
(docs/results.md) → report. Every method gets identical data for a (scenario, variant,
seed). Methods never time themselves: the first seed of each variant is timed here by the
protocol of :mod:`idbench.timing`; the other seeds (Monte Carlo) are fitted serially, by
joblib workers or by dask workers, each of which reads the scenario from its file (the
cells carry the file's path, never a name that could resolve to another file).

Nothing here knows a scenario by name: what a scenario runs is its [bench] table, what its
report shows its [bench.report] table (:mod:`idbench.scenario`).
"""
from __future__ import annotations

import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import timing
from .errors import InputError, quote
from .io import write_json, write_table
from .method import get_method, registry
from .problem import Problem
from .scenario import (MANIFEST, PAPER_METHODS, bench_settings, digest, load,
                       method_options, paper_ratio, paper_table1, ratio_claims, report_spec)
from .simulate import find_scenario, simulate_outputs

RUN_COLUMNS = ["scenario", "variant", "method", "seed", "converged", "iterations", "cost",
               "cpu_total_s", "cpu_gradient_s", "gradient_passes", "optimality"]
ESTIMATE_COLUMNS = ["scenario", "variant", "method", "seed", "parameter", "estimate", "crb",
                    "truth", "crb_method"]
RATIO_COLUMNS = ["scenario", "variant", "measure", "method", "baseline", "ratio",
                 "paper_ratio"]
TRACE_COLUMNS = ["scenario", "variant", "method", "seed", "iteration", "cost",
                 "cost_normalized"]
TIMING_COLUMNS = ["scenario", "variant", "method", "measure", "median_s", "q25_s", "q75_s",
                  "repeats"]
TABLE1_COLUMNS = ["variant", "parameter", "method", "estimate", "crb", "paper_estimate",
                  "paper_crb", "scenario"]
MODE_COLUMNS = ["scenario", "variant", "model", "kind", "value", "zeta"]
X0_COLUMNS = ["scenario", "variant", "method", "seed", "maneuver", "state", "estimate",
              "truth"]
VALIDATION_COLUMNS = ["scenario", "variant", "maneuver", "model", "output", "time", "value"]
CONTOUR_COLUMNS = ["scenario", "variant", "method", "param_x", "x", "param_y", "y", "cost"]
ROW_KINDS = ("runs", "estimates", "trace", "ratios", "timing", "contours", "modes",
             "validation", "initial_states")
STUDIES = ("perf", "scaling", "consistency")   # `idbench bench STUDY`: studies, not scenarios
RATIO_METHOD = "smoothing-id"       # the numerator of every CPU ratio (the paper's method)


class ScenarioChanged(RuntimeError):
    """A worker found the scenario file edited since the campaign started."""


@dataclass(frozen=True)
class Cell:
    """One identification: the scenario (its file's path, or a shipped scenario's name),
    variant, method and noise realization; ``digest`` (optional) the file's hash when the
    campaign started — a worker that finds the file changed refuses to fit."""
    scenario: str
    variant: str
    method: str
    seed: int
    digest: str = ""


def run_cell(cell):
    """Fit one cell (untimed except for its own process CPU); returns its CSV rows."""
    scenario = find_scenario(cell.scenario)
    if cell.digest and digest(scenario.path) != cell.digest:
        raise ScenarioChanged(f"{scenario.path}: the scenario file changed during the "
                              "campaign (run it again)")
    method = get_method(cell.method)
    model = scenario.model(cell.variant)
    problem = Problem(model, scenario.simulate(cell.seed))
    options = method_options(scenario, method, cell.variant, label=cell.method)
    start = time.process_time()
    with np.errstate(all="ignore"):
        result = method.fit(problem, options)
    cpu = time.process_time() - start
    return rows_for(scenario, cell.variant, cell.method, cell.seed, model, result, cpu)


def truth_of(scenario, model):
    """The true θ of the identified model: its own true values where the variant adds
    parameters (e.g. noise variances), else the scenario's."""
    return model.theta_true if model.theta_true is not None else scenario.truth.theta_true


def rows_for(scenario, variant, method, seed, model, result, cpu_total,
             cpu_gradient=math.nan):
    """The rows of one fit: runs, estimates, trace, initial_states."""
    key = [scenario.name, variant, method, seed]
    truth = truth_of(scenario, model)
    run = key + [bool(result.converged), result.iterations, result.cost, cpu_total,
                 cpu_gradient, result.gradient_passes,
                 float(getattr(result, "optimality", math.nan))]
    crb_method = getattr(result, "crb_method", "")
    est = [key + [n, e, c, t, crb_method] for n, e, c, t in
           zip(model.names, result.estimates, result.crb,
               truth if truth is not None else [math.nan] * model.p)]
    sim = scenario.doc.get("simulation", {})
    x0_truth = [np.asarray(s.get("initial_state", sim.get("initial_state",
                                                          [math.nan] * model.n)), float)
                for s in sim.get("maneuvers", [{}])]
    x0 = [key + [j, model.states[i], float(x[i]),
                 float(x0_truth[j][i]) if j < len(x0_truth) else math.nan]
          for j, x in enumerate(result.initial_states) for i in range(model.n)]
    c0 = result.trace[0].cost if result.trace else math.nan
    trace = [dict(zip(TRACE_COLUMNS, key + [it.iteration, it.cost,
                                            it.cost / c0 if c0 else math.nan]))
             | {f"theta_{n}": v for n, v in zip(model.names, it.theta)}
             | {f"grad_{n}": v for n, v in zip(model.names, it.gradient)}
             for it in result.trace]
    return {"runs": [run], "estimates": est, "trace": trace, "initial_states": x0}


def time_methods(scenario, variant, seed, methods, repeats, batch=None):
    """Median CPU seconds of one gradient (cost + gradient at the start values) and of the
    whole identification, per method, by the protocol of :mod:`idbench.timing`: a warm-up
    evaluation and fit of every method (the fit is the one reported), gradient samples in
    batches of about 2 ms, repeats interleaved across methods (the order rotates by one
    method each repeat), each call on a fresh problem built outside the clock. Returns
    ({(method, measure): (median, q25, q75, repeats)}, {method: FitResult}, model)."""
    model = scenario.model(variant)
    dataset = scenario.simulate(seed)
    theta0 = model.theta0
    insts = {m: get_method(m) for m in methods}
    opts = {m: method_options(scenario, insts[m], variant, label=m) for m in methods}

    def fresh(m, *extra):
        return lambda: (Problem(model, dataset), *extra, opts[m])
    gradient = {m: (insts[m].evaluate, fresh(m, theta0)) for m in methods}
    total = {m: (insts[m].fit, fresh(m)) for m in methods}
    jobs = {}
    for m in methods:
        jobs[(m, "gradient")], jobs[(m, "total")] = gradient[m], total[m]
    with timing.one_thread():
        first = timing.warm_up(gradient)
        results = timing.warm_up(total)
        batches = {(m, "gradient"): batch or timing.batch_size(*gradient[m]) for m in methods}
        samples = timing.interleaved(jobs, repeats, batches,
                                     groups=[[(m, "gradient"), (m, "total")] for m in methods])
    stats = {k: (*timing.quartiles(xs), len(xs)) for k, xs in samples.items()}
    for m in methods:       # an evaluation that failed at the start is not a gradient's time
        if first[m][1] is None or not math.isfinite(first[m][0]):
            stats[(m, "gradient")] = (math.nan, math.nan, math.nan, 0)
    return stats, results, model


def iteration_cpu(result, gradient_cpu):
    """CPU of one iteration: the passes the iterations made (all but the finite-difference
    Hessian passes, kinds ending in "_hessian") in units of one gradient's passes, times
    the measured CPU of one gradient, per iteration. Setup and Cramér–Rao passes that are
    not part of the paper's iteration (a Hessian for H_0 or for the CRB) are left out."""
    used = sum(v for k, v in result.passes.items() if not k.endswith("_hessian"))
    return gradient_cpu * used / max(result.gradient_passes, 1) / max(result.iterations, 1)


def contour_rows(scenario, methods):
    """Each method's cost on the [bench.grid] of two parameters (Fig. 1), first variant,
    first seed; the other parameters stay at their start values."""
    grid = bench_settings(scenario).get("grid")
    if not grid:
        return []
    variant = scenario.variants[0]
    model = scenario.model(variant)
    dataset = scenario.simulate(int(scenario.doc.get("simulation", {}).get("seed", 0)))
    (n1, (lo1, hi1, k1)), (n2, (lo2, hi2, k2)) = list(grid.items())[:2]
    i1, i2 = model.names.index(n1), model.names.index(n2)
    rows = []
    for m in methods:
        method = get_method(m)
        opts = method_options(scenario, method, variant, label=m)
        for v1 in np.linspace(lo1, hi1, int(k1)):
            for v2 in np.linspace(lo2, hi2, int(k2)):
                theta = model.theta0.copy()
                theta[i1], theta[i2] = v1, v2
                with np.errstate(all="ignore"):
                    J, _ = method.evaluate(Problem(model, dataset), theta, opts)
                rows.append([scenario.name, variant, m, n1, v1, n2, v2, J])
    return rows


def _continuous_A(model, theta):
    ev = model.evaluate(theta)
    if model.time == "continuous":
        return ev.values["A"]
    from scipy.linalg import logm
    return np.real(logm(ev.system.Phi)) / model.dt


def modes_rows(scenario, variant, model, fits):
    """Eigenvalues of A (continuous time) for the truth, the start values and each method's
    estimate: oscillatory pairs as (ω, ζ), real poles as (−λ, nan)."""
    models = {"truth": truth_of(scenario, model), "start": model.theta0, **fits}
    rows = []
    for label, theta in models.items():
        for lam in np.linalg.eigvals(_continuous_A(model, theta)):
            if lam.imag > 1e-9:
                w = abs(lam)
                rows.append([scenario.name, variant, label, "oscillatory", w, -lam.real / w])
            elif abs(lam.imag) <= 1e-9:
                rows.append([scenario.name, variant, label, "real", -lam.real, math.nan])
    return rows


def validation_rows(scenario, variant, model, fits, seed):
    """On the held-out validation maneuvers, the measured outputs and the responses of the
    truth, the start model and each identified model, driven by the measured inputs from
    the trim state (no process noise)."""
    data = scenario.simulate(seed, which="validation")
    outputs = bench_settings(scenario).get("validation_outputs", list(model.outputs))
    idx = [model.outputs.index(o) for o in outputs]
    models = {"truth": truth_of(scenario, model), "start": model.theta0, **fits}
    rows = []
    for man in data.maneuvers:
        series = {"data": np.where(man.mask, man.z, np.nan)}
        for label, theta in models.items():
            s = model.system(theta)
            series[label] = simulate_outputs(s, man.u, np.zeros(model.n), None)
        for label, z in series.items():
            for k in range(man.N):
                for i, o in zip(idx, outputs):
                    rows.append([scenario.name, variant, man.name, label, o, k * model.dt,
                                 z[k, i]])
    return rows


def available(methods):
    """The methods (or "METHOD/LABEL" bench labels) whose method can run here, and the
    plug-in files PATH.py given (checked by the command before anything runs; a missing
    one fails the campaign's first fit, never dropped in silence)."""
    reg = registry()
    return [m for m in methods if m.endswith(".py") or (
        m.split("/", 1)[0] in reg and reg[m.split("/", 1)[0]].cls is not None)]


def _ratio(a, b):
    """a / b, NaN where b is not a positive number (a method that never ran)."""
    return a / b if b > 0 else math.nan


def timed_variant(scenario, variant, methods, seed, repeats, claims):
    """Rows of the timed first seed of one variant: every method fitted on identical data,
    CPU measured side by side, ratios beside the paper's claims, modes and validation
    responses (scenarios with validation maneuvers)."""
    rows = {k: [] for k in ROW_KINDS}
    stats, results, model = time_methods(scenario, variant, seed, methods, repeats)
    for m in methods:
        out = rows_for(scenario, variant, m, seed, model, results[m],
                       stats[(m, "total")][0], stats[(m, "gradient")][0])
        for k, v in out.items():
            rows[k] += v
        for measure in ("gradient", "total"):
            med, q25, q75, n = stats[(m, measure)]
            rows["timing"].append([scenario.name, variant, m, measure, med, q25, q75, n])
    per_iter = {m: iteration_cpu(results[m], stats[(m, "gradient")][0]) for m in methods}
    subjects = [m for m in methods if m.split("/", 1)[0] == RATIO_METHOD]
    for si in subjects:            # the paper's BFGS and any other labelled variant of it
        for measure in ("gradient", "total", "iteration"):
            for base_m in methods:
                if base_m in subjects:
                    continue
                if measure == "iteration":
                    ratio = _ratio(per_iter[si], per_iter[base_m])
                else:
                    ratio = _ratio(stats[(si, measure)][0], stats[(base_m, measure)][0])
                paper = (paper_ratio(claims, measure, si, base_m, variant) if si == RATIO_METHOD
                         else math.nan)
                rows["ratios"].append([scenario.name, variant, measure, si, base_m, ratio,
                                       paper])
    if scenario.doc.get("simulation", {}).get("validation"):
        fits = {m: results[m].estimates[:model.p] for m in methods}
        rows["modes"] += modes_rows(scenario, variant, model, fits)
        rows["validation"] += validation_rows(scenario, variant, model, fits, seed)
    return rows


def run_scenario(spec, methods, seeds, jobs, repeats, progress=True, store=None, dask=None):
    """All rows of one scenario (a shipped name, a path or a loaded Scenario): the timed
    first seed of every variant + the Monte Carlo seeds. With a ``store``, finished pieces
    are kept on disk and reused (``--resume``), keyed by the scenario file's content."""
    scenario = spec if hasattr(spec, "doc") else load(spec)
    settings = bench_settings(scenario)
    seeds = seeds or int(settings.get("seeds", 1))
    per_variant = {v: available(methods or scenario.settings(v).get("bench", {}).get(
        "methods", settings.get("methods", PAPER_METHODS))) for v in scenario.variants}
    methods = available(methods or settings.get("methods", PAPER_METHODS))
    base = int(scenario.doc.get("simulation", {}).get("seed", 0))
    tag = (scenario.path, digest(scenario.path))
    store = store or Store(None)
    rows = {k: [] for k in ROW_KINDS}
    rows["contours"] = store.cached(("contours", tag, tuple(methods)),
                                    lambda: contour_rows(scenario, methods))
    claims = ratio_claims(report_spec(scenario))
    repeats = repeats or int(settings.get("repeats", 30))
    for variant in scenario.variants:   # a variant may name its own methods
        vm = per_variant[variant]
        part = store.cached(("timed", tag, variant, tuple(vm), base, repeats),
                            lambda v=variant, vm=vm: timed_variant(scenario, v, vm, base,
                                                                   repeats, claims))
        for k, v in part.items():
            rows[k] += v
    cells = [Cell(scenario.path, v, m, base + i, tag[1]) for i in range(1, seeds)
             for v in scenario.variants for m in per_variant[v]]
    for out in run_cells(cells, jobs, progress, store, dask):
        for k, v in out.items():
            rows[k] += v
    return rows


def _dask_results(cells, address, jobs):
    """Results of ``run_cell`` over the cells, in order, computed by dask workers. The
    workers import idbench (installed at the same path, so that the methods are found) and
    read each cell's scenario from its file (same path on every worker) — one cell per
    task."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("option", "--dask", "needs the optional dependencies "
                         "dask and distributed (pip install 'idbench[dask]')") from None
    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(address, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise InputError("option", "--dask", f"no scheduler at {address}: {exc}") from None
    try:
        futures = client.map(run_cell, cells, pure=False)
        for fut in futures:
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class Store:
    """Finished pieces of a campaign, one JSON file each under DIR/.partial/ (written
    atomically), so that an interrupted ``idbench bench`` resumes where it stopped. A
    ``None`` folder keeps nothing."""

    def __init__(self, folder):
        self.folder = Path(folder) if folder else None

    def _path(self, key):
        import hashlib
        d = hashlib.sha1(repr(key).encode()).hexdigest()[:20]
        return self.folder / f"{d}.json"

    def get(self, key):
        if self.folder is None:
            return None
        path = self._path(key)
        if not path.exists():
            return None
        import json
        return json.loads(path.read_text())

    def put(self, key, value):
        if self.folder is not None:
            write_json(self._path(key), value)
        return value

    def cached(self, key, compute):
        got = self.get(key)
        return got if got is not None else self.put(key, compute())

    def clear(self):
        if self.folder is not None and self.folder.exists():
            import shutil
            shutil.rmtree(self.folder)


def _cell_key(c):
    return ("cell", c.scenario, c.digest, c.variant, c.method, c.seed)


def run_cells(cells, jobs, progress=True, store=None, dask=None):
    """Fit cells serially, with joblib (``jobs``) or on a dask.distributed cluster (``dask``:
    a scheduler address, or "local" for a LocalCluster of ``jobs`` worker processes); the
    same rows whatever the backend. Cells found in the ``store`` are not fitted again; each
    fitted cell is stored as it finishes. The progress bar (20 cells or more) counts every
    cell fitted, up to 100 %."""
    store = store or Store(None)
    done = {c: store.get(_cell_key(c)) for c in cells}
    todo = [c for c in cells if done[c] is None]
    if todo:
        from tqdm import tqdm
        if dask:
            results = _dask_results(todo, dask, jobs)
        elif jobs == 1:
            results = (run_cell(c) for c in todo)
        else:
            from joblib import Parallel, delayed
            results = Parallel(n_jobs=jobs, return_as="generator", batch_size=8)(
                delayed(run_cell)(c) for c in todo)
        with tqdm(total=len(todo), disable=not progress or len(todo) < 20, desc="fits",
                  mininterval=2.0) as bar:
            for c, out in zip(todo, results):
                done[c] = store.put(_cell_key(c), out)
                bar.update(1)
    return [done[c] for c in cells]


def table1_rows(rows, specs):
    """The paper's Table 1 beside the estimates and CRBs of the first seed, for the
    scenarios whose report declares the section ``table1``."""
    paper = paper_table1()
    wanted = {s["name"] for s in specs if "table1" in s["sections"]}
    first = {}
    for r in rows["estimates"]:
        scen, variant, method, seed, par, est, crb = r[:7]
        if scen not in wanted:
            continue
        first.setdefault((scen, variant, method), seed)
        if seed == first[(scen, variant, method)]:
            pe, pc = paper.get((variant, par, method), (math.nan, math.nan))
            yield [variant, par, method, est, crb, pe, pc, scen]


def write_results(out, rows, specs=()):
    """The files of docs/results.md, each written atomically, and the scenarios' report
    declarations (scenarios.json) for ``idbench report``."""
    out = Path(out)
    write_table(out / "runs.csv", RUN_COLUMNS, rows["runs"])
    write_table(out / "estimates.csv", ESTIMATE_COLUMNS, rows["estimates"])
    write_table(out / "ratios.csv", RATIO_COLUMNS, rows["ratios"])
    write_table(out / "timing.csv", TIMING_COLUMNS, rows["timing"])
    write_table(out / "table1.csv", TABLE1_COLUMNS, list(table1_rows(rows, specs)))
    write_trace(out / "trace.csv", rows["trace"])
    for name, cols in (("modes", MODE_COLUMNS), ("initial_states", X0_COLUMNS),
                       ("validation", VALIDATION_COLUMNS), ("contours", CONTOUR_COLUMNS)):
        if rows.get(name):
            write_table(out / f"{name}.csv", cols, rows[name])
    if specs:
        write_json(out / MANIFEST, {"scenarios": list(specs)}, indent=1)


def write_trace(path, trace_rows):
    """trace.csv: one row per iteration; ``theta_<name>``, ``grad_<name>`` per parameter.
    Scenarios with different parameters share the file: the columns are the union, in
    order of appearance (θ columns first), blank where a scenario lacks the parameter."""
    extra = list(dict.fromkeys(k for r in trace_rows for k in r if k not in TRACE_COLUMNS))
    extra = [k for k in extra if k.startswith("theta_")] + [k for k in extra
                                                            if k.startswith("grad_")]
    cols = TRACE_COLUMNS + extra
    write_table(path, cols, ([r.get(c, math.nan) for c in cols] for r in trace_rows))


def default_scenarios():
    """The shipped scenarios a bare ``idbench bench`` runs: those with
    ``[bench] default = true``."""
    from .simulate import list_scenarios
    return [n for n in list_scenarios() if find_scenario(n).doc.get("bench", {}).get("default")]


# what bench may replace in its --output folder (checked before anything runs)
OUTPUT_PATTERNS = ("*.csv", "*.png", "*.md", "*.json")
JOBS_PER_CPU = 4                 # --jobs at most JOBS_PER_CPU × the CPUs (at least 4)
ROW_BYTES = 100                  # memory of one CSV cell kept in a campaign's rows (Python)
TRACE_ROWS = 20                  # iterations assumed per fit in the memory estimate
DASK_ADDRESS = re.compile(r"(?:(?:tcp|tls)://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9]"
                          r"(?:[A-Za-z0-9.-]*[A-Za-z0-9])?):([0-9]{1,5})", re.ASCII)


def max_jobs():
    return max(4, JOBS_PER_CPU * (os.cpu_count() or 1))


def physical_memory():
    """Bytes of RAM of this machine (None when the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_dask(address):
    """``--dask``: ``local``, ``tcp://HOST:PORT``, ``tls://HOST:PORT`` or ``HOST:PORT``
    (port 1 … 65535), and the dask extra installed — before anything runs."""
    if address is None:
        return
    if address != "local":
        m = DASK_ADDRESS.fullmatch(address)
        if not m or not 1 <= int(m.group(2)) <= 65535:
            raise InputError("option", "--dask", f"{quote(address)} is not a scheduler "
                             "address: give tcp://HOST:PORT, HOST:PORT or local")
    import importlib.util
    if importlib.util.find_spec("distributed") is None:
        raise InputError("option", "--dask", "needs the optional dependencies dask and "
                         "distributed (pip install 'idbench[dask]')")


def campaign_bytes(scenarios, seeds, methods):
    """A (generous) estimate of the memory the campaign's rows take: fits × (runs,
    estimates, initial-state and trace cells) × :data:`ROW_BYTES`."""
    total = 0
    for sc in scenarios:
        settings = bench_settings(sc)
        n_seeds = seeds or int(settings.get("seeds", 1))
        truth = sc.truth
        p, n = truth.p, truth.n
        mans = max(len(sc.doc.get("simulation", {}).get("maneuvers", []) or [1]), 1)
        fits = 0
        for v in sc.variants:
            fits += len(methods or sc.settings(v).get("bench", {}).get(
                "methods", settings.get("methods", PAPER_METHODS)))
        cells = 20 + 8 * p + 8 * n * mans + TRACE_ROWS * (10 + 2 * p)
        total += n_seeds * fits * cells * ROW_BYTES
    return total


def _check_args(args):
    """Every input checked before anything runs or is written: options (``--seeds`` ≤
    10⁶ and within the memory, ``--jobs`` ≤ :func:`max_jobs`, ``--dask`` an address),
    the output folder (writable, not a link; what it holds replaceable), methods, and each
    scenario file (:func:`idbench.scenario.validate`); returns the loaded scenarios."""
    from .io import check_output_dir
    from .scenario import MAX_SEEDS
    if args.seeds is not None and args.seeds < 1:
        raise InputError("option", "--seeds", "must be ≥ 1")
    if args.seeds is not None and args.seeds > MAX_SEEDS:
        raise InputError("option", "--seeds", f"{args.seeds}: at most {MAX_SEEDS:,}")
    if args.jobs < 1:
        raise InputError("option", "--jobs", "must be ≥ 1")
    if args.jobs > max_jobs():
        raise InputError("option", "--jobs", f"{args.jobs}: at most {max_jobs()} "
                         f"({JOBS_PER_CPU} × the {os.cpu_count() or 1} CPUs here)")
    check_dask(getattr(args, "dask", None))
    check_output_dir(args.output, "--output")        # writable: before anything runs
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    for m in methods or []:
        get_method(m)
    names = args.scenarios or default_scenarios()
    scenarios = [load(n) for n in names if n not in STUDIES]
    seen = {}
    for sc in scenarios:
        if sc.name in seen and seen[sc.name] != sc.path:
            raise InputError(sc.path, "name", f"scenario name {quote(sc.name)} is also the name "
                             f"of {seen[sc.name]}: give one of them another name")
        seen[sc.name] = sc.path
    unique = list({sc.path: sc for sc in scenarios}.values())
    out = check_output_dir(args.output, "--output", patterns=OUTPUT_PATTERNS,
                           inputs=[sc.path for sc in unique])
    partial = out / ".partial"
    if partial.is_symlink() or (partial.exists() and not partial.is_dir()):
        raise InputError("option", "--output", f"{partial} exists and is not a directory "
                         "(bench keeps its resumable pieces there)")
    need, have = campaign_bytes(unique, args.seeds, methods), physical_memory()
    if have and need > have / 2:
        raise InputError("option", "--seeds", f"the campaign would keep about "
                         f"{need / 1e9:.3g} GB of result rows in memory, more than half of "
                         f"this machine's {have / 1e9:.3g} GB: use fewer seeds")
    return names, methods, unique


def run_bench(args):
    """``idbench bench``: the scenarios given (default: the shipped ones marked
    ``default``) and the studies ``perf``, ``scaling`` (speed) and ``consistency`` (bias
    against N) into ``args.output``.

    Every scenario file is checked first: an input error stops the command before anything
    runs or is written (exit 2, one line). Results are written only when the campaign is
    complete (each file atomically); with ``--resume`` the pieces finished before an
    interruption (SIGINT, SIGTERM) are reused.
    """
    names, methods, scenarios = _check_args(args)
    out = Path(args.output)
    existed = out.exists()
    store = Store(out / ".partial")
    resume = getattr(args, "resume", False)
    if not resume:
        store.clear()
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        rows = {k: [] for k in ROW_KINDS}
        for scenario in scenarios:
            part = run_scenario(scenario, methods, args.seeds, args.jobs,
                                repeats=5 if args.quick else None, store=store,
                                dask=getattr(args, "dask", None))
            for k, v in part.items():
                rows[k] += v
        if any(rows.values()):
            write_results(out, rows, [report_spec(sc) for sc in scenarios])
        if "scaling" in names:
            from . import perf
            kw = dict(ps=(2, 10, 58), Ns=(250, 1000), repeats=2) if args.quick else {}
            scaling = store.cached(("scaling", args.quick), lambda: perf.scaling(**kw))
            write_table(out / "scaling.csv", perf.SCALING_COLUMNS, scaling)
        if "consistency" in names:
            from . import consistency as cs
            study = cs.QUICK if args.quick else cs.STUDY
            rows_c = store.cached(("consistency", args.quick),
                                  lambda: cs.run(study, jobs=args.jobs or 1))
            write_table(out / "consistency.csv", cs.COLUMNS, rows_c)
            write_table(out / "consistency_summary.csv", cs.SUMMARY_COLUMNS,
                        cs.summarize(rows_c))
        if "perf" in names:
            from . import perf
            perf.run_perf(out, quick=args.quick)
    except InputError:
        if not resume:      # an input error leaves nothing behind (a resumed run's pieces stay)
            store.clear()
            if not existed and out.is_dir() and not any(out.iterdir()):
                out.rmdir()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    from .report import write_report
    write_report(out)
    store.clear()
    print(f"wrote {out}")
    return 0
