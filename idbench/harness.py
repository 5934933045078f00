"""The benchmark harness: scenarios × variants × methods × seeds, timed side by side.

Data flow is one way: scenario → data → method → FitResult → CSV rows (CONTRACT §4) →
report. Every method gets identical data for a (scenario, variant, seed). Methods never
time themselves: this module measures process CPU time with BLAS pinned to one thread,
numba compiled beforehand (a warm-up call), repeats interleaved across methods, medians.
"""
from __future__ import annotations

import csv
import io
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import atomic_write
from .errors import InputError
from .method import get_method, registry
from .problem import Problem
from .simulate import find_scenario, simulate_outputs

REFERENCE = Path(__file__).resolve().parent / "reference"
DEFAULT_SCENARIOS = ("scalar-doublet",)
PAPER_METHODS = ("smoothing-id", "filter-error-ml", "augmented-smoother")

RUN_COLUMNS = ["scenario", "variant", "method", "seed", "converged", "iterations", "cost",
               "cpu_total_s", "cpu_gradient_s", "gradient_passes"]
ESTIMATE_COLUMNS = ["scenario", "variant", "method", "seed", "parameter", "estimate", "crb",
                    "truth"]
RATIO_COLUMNS = ["scenario", "variant", "measure", "method", "baseline", "ratio",
                 "paper_ratio"]
TRACE_COLUMNS = ["scenario", "variant", "method", "seed", "iteration", "cost",
                 "cost_normalized"]
TIMING_COLUMNS = ["scenario", "variant", "method", "measure", "median_s", "q25_s", "q75_s",
                  "repeats"]


@dataclass(frozen=True)
class Cell:
    """One identification: which scenario, variant, method and noise realization."""
    scenario: str
    variant: str
    method: str
    seed: int


def bench_settings(scenario):
    """The scenario's [bench] table: methods, per-method options, repeats, Fig. 1 grid."""
    return scenario.doc.get("bench", {})


def method_options(scenario, method, variant=None):
    """A method's options from the scenario's [bench.options.METHOD] (variant merged)."""
    opts = scenario.settings(variant).get("bench", {}).get("options", {}).get(method.name, {})
    return method.parse_options({k: str(v).lower() if isinstance(v, bool) else str(v)
                                 for k, v in opts.items()})


def run_cell(cell):
    """Fit one cell (untimed except for its own process CPU); returns CSV rows."""
    scenario = find_scenario(cell.scenario)
    method = get_method(cell.method)
    model = scenario.model(cell.variant)
    problem = Problem(model, scenario.simulate(cell.seed))
    options = method_options(scenario, method, cell.variant)
    start = time.process_time()
    with np.errstate(all="ignore"):
        result = method.fit(problem, options)
    cpu = time.process_time() - start
    return rows_for(cell, scenario, model, result, cpu)


def rows_for(cell, scenario, model, result, cpu_total, cpu_gradient=math.nan):
    key = [cell.scenario, cell.variant, cell.method, cell.seed]
    truth = scenario.truth.theta_true
    run = key + [bool(result.converged), result.iterations, result.cost, cpu_total,
                 cpu_gradient, result.gradient_passes]
    est = [key + [n, e, c, t] for n, e, c, t in
           zip(model.names, result.estimates, result.crb,
               truth if truth is not None else [math.nan] * model.p)]
    x0_truth = [np.asarray(s.get("initial_state", scenario.doc.get("simulation", {}).get(
        "initial_state", [math.nan] * model.n)), float)
        for s in scenario.doc.get("simulation", {}).get("maneuvers", [{}])]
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


def _cpu(func, args, batch=1):
    """Process CPU seconds of one ``func(*args)``, averaged over a batch of calls."""
    t0 = time.process_time()
    for _ in range(batch):
        func(*args)
    return (time.process_time() - t0) / batch


def time_methods(scenario, variant, seed, methods, repeats, batch=None):
    """Median CPU seconds of one gradient (cost + gradient at the start values) and of the
    whole identification, per method; repeats interleaved across methods (the order
    rotates each repeat), after a warm-up that compiles every kernel."""
    from threadpoolctl import threadpool_limits
    model = scenario.model(variant)
    dataset = scenario.simulate(seed)
    theta0 = model.theta0
    insts = {m: get_method(m) for m in methods}
    opts = {m: method_options(scenario, insts[m], variant) for m in methods}
    samples = {(m, k): [] for m in methods for k in ("gradient", "total")}
    results = {}
    with threadpool_limits(limits=1), np.errstate(all="ignore"):
        for m in methods:  # warm-up: numba compilation and caches
            insts[m].evaluate(Problem(model, dataset), theta0, opts[m])
            results[m] = insts[m].fit(Problem(model, dataset), opts[m])
        batches = {}
        for m in methods:
            one = _cpu(insts[m].evaluate, (Problem(model, dataset), theta0, opts[m]))
            batches[m] = batch or max(1, min(200, int(2e-3 / max(one, 1e-7))))
        for r in range(repeats):
            order = methods[r % len(methods):] + methods[:r % len(methods)]
            for m in order:
                samples[(m, "gradient")].append(_cpu(
                    insts[m].evaluate, (Problem(model, dataset), theta0, opts[m]), batches[m]))
                samples[(m, "total")].append(_cpu(insts[m].fit, (Problem(model, dataset),
                                                                 opts[m])))
    stats = {}
    for (m, measure), xs in samples.items():
        q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
        stats[(m, measure)] = (statistics.median(xs), q[0], q[2], len(xs))
    return stats, results, model


def iteration_cpu(result, gradient_cpu):
    """CPU of one iteration: the passes the iterations made (all but the finite-difference
    Hessian passes, kinds ending in "_hessian") in units of one gradient's passes, times
    the measured CPU of one gradient, per iteration. Setup and Cramér–Rao passes that are
    not part of the paper's iteration (a Hessian for H_0 or for the CRB) are left out."""
    used = sum(v for k, v in result.passes.items() if not k.endswith("_hessian"))
    return gradient_cpu * used / max(result.gradient_passes, 1) / max(result.iterations, 1)


def paper_claims(scenario):
    """(measure, method, baseline[, variant]) → the paper's CPU ratio for a scenario
    (reference/paper_claims.csv: §III for the scalar example, §V for the BO-105)."""
    out = {}
    with open(REFERENCE / "paper_claims.csv") as fh:
        for row in csv.DictReader(fh):
            claim = row["claim"]
            for measure, tag in (("gradient", "gradient_cpu_ratio"), ("total", "total_cpu_ratio"),
                                 ("iteration", "per_iteration_cpu_ratio")):
                prefix = f"{tag} smoothing-id/"
                if not claim.startswith(prefix):
                    continue
                base = claim[len(prefix):].split(" ")[0]
                if scenario == "scalar-doublet" and "scalar" in claim:
                    out[(measure, "smoothing-id", base)] = float(row["value"])
                if scenario == "bo105-3211" and "BO-105" in claim:  # ML without x0
                    out[(measure, "smoothing-id", base, "x0-fixed")] = float(row["value"])
    return out


def paper_table1():
    with open(REFERENCE / "paper_table1.csv") as fh:
        return {(r["variant"], r["parameter"], r["method"]): (float(r["estimate"]),
                                                              float(r["crb"]))
                for r in csv.DictReader(fh)}


def _cell(v):
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else repr(float(v))
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_csv(path, columns, rows):
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(v) for v in row])
    atomic_write(path, buf.getvalue())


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
        opts = method_options(scenario, method, variant)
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
    estimate: oscillatory pairs as (ω, ζ), real poles as (−λ, nan). Table 4."""
    models = {"truth": scenario.truth.theta_true, "start": model.theta0, **fits}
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
    """Figs. 3–4: on the held-out validation maneuvers, the measured outputs and the
    responses of the truth, the start model and each identified model, driven by the
    measured inputs from the trim state (no process noise)."""
    data = scenario.simulate(seed, which="validation")
    outputs = scenario.doc.get("bench", {}).get("validation_outputs", list(model.outputs))
    idx = [model.outputs.index(o) for o in outputs]
    models = {"truth": scenario.truth.theta_true, "start": model.theta0, **fits}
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
    reg = registry()
    return [m for m in methods if m in reg and reg[m].cls is not None]


def timed_variant(scenario, variant, methods, seed, repeats, claims):
    """Rows of the timed first seed of one variant: every method fitted on identical data,
    CPU measured side by side, ratios against the paper, modes and validation responses."""
    rows = {k: [] for k in ROW_KINDS}
    stats, results, model = time_methods(scenario, variant, seed, methods, repeats)
    for m in methods:
        out = rows_for(Cell(scenario.name, variant, m, seed), scenario, model, results[m],
                       stats[(m, "total")][0], stats[(m, "gradient")][0])
        for k, v in out.items():
            rows[k] += v
        for measure in ("gradient", "total"):
            med, q25, q75, n = stats[(m, measure)]
            rows["timing"].append([scenario.name, variant, m, measure, med, q25, q75, n])
    per_iter = {m: iteration_cpu(results[m], stats[(m, "gradient")][0]) for m in methods}
    for measure in ("gradient", "total", "iteration"):
        for base_m in methods:
            if base_m == "smoothing-id" or "smoothing-id" not in methods:
                continue
            if measure == "iteration":
                ratio = per_iter["smoothing-id"] / per_iter[base_m]
            else:
                ratio = stats[("smoothing-id", measure)][0] / stats[(base_m, measure)][0]
            paper = claims.get((measure, "smoothing-id", base_m, variant),
                               claims.get((measure, "smoothing-id", base_m), math.nan))
            rows["ratios"].append([scenario.name, variant, measure, "smoothing-id", base_m,
                                   ratio, paper])
    if scenario.doc.get("simulation", {}).get("validation"):
        fits = {m: results[m].estimates[:model.p] for m in methods}
        rows["modes"] += modes_rows(scenario, variant, model, fits)
        rows["validation"] += validation_rows(scenario, variant, model, fits, seed)
    return rows


def run_scenario(name, methods, seeds, jobs, repeats, progress=True, store=None, dask=None):
    """All rows of one scenario: timed first seed (interleaved) + Monte Carlo seeds.
    With a ``store``, finished pieces are kept on disk and reused (``--resume``)."""
    scenario = find_scenario(name)
    settings = bench_settings(scenario)
    seeds = seeds or int(settings.get("seeds", 1))
    methods = available(methods or settings.get("methods", PAPER_METHODS))
    base = int(scenario.doc.get("simulation", {}).get("seed", 0))
    store = store or Store(None)
    rows = {k: [] for k in ROW_KINDS}
    rows["contours"] = store.cached(("contours", name, tuple(methods)),
                                    lambda: contour_rows(scenario, methods))
    claims = paper_claims(name)
    repeats = repeats or int(settings.get("repeats", 30))
    for variant in scenario.variants:
        part = store.cached(("timed", name, variant, tuple(methods), base, repeats),
                            lambda v=variant: timed_variant(scenario, v, methods, base,
                                                            repeats, claims))
        for k, v in part.items():
            rows[k] += v
    cells = [Cell(scenario.name, v, m, base + i) for i in range(1, seeds) for v in
             scenario.variants for m in methods]
    for out in run_cells(cells, jobs, progress, store, dask):
        for k, v in out.items():
            rows[k] += v
    return rows


def _dask_results(cells, address, jobs):
    """Results of ``run_cell`` over the cells, in order, computed by dask workers. The
    workers import idbench (installed at the same path, so that methods/ and scenarios/
    are found) and run one cell per task."""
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


ROW_KINDS = ("runs", "estimates", "trace", "ratios", "timing", "contours", "modes",
             "validation", "initial_states")


class Store:
    """Finished pieces of a campaign, one JSON file each under DIR/.partial/ (written
    atomically), so that an interrupted ``idbench bench`` resumes where it stopped. A
    ``None`` folder keeps nothing."""

    def __init__(self, folder):
        self.folder = Path(folder) if folder else None

    def _path(self, key):
        import hashlib
        digest = hashlib.sha1(repr(key).encode()).hexdigest()[:20]
        return self.folder / f"{digest}.json"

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
            import json
            atomic_write(self._path(key), json.dumps(value, default=_json_default))
        return value

    def cached(self, key, compute):
        got = self.get(key)
        return got if got is not None else self.put(key, compute())

    def clear(self):
        if self.folder is not None and self.folder.exists():
            import shutil
            shutil.rmtree(self.folder)


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.bool_):
        return bool(v)
    raise TypeError(type(v).__name__)


def run_cells(cells, jobs, progress=True, store=None, dask=None):
    """Fit cells serially, with joblib (``jobs``) or on a dask.distributed cluster (``dask``:
    a scheduler address, or "local" for a LocalCluster of ``jobs`` worker processes); the
    same rows whatever the backend. Cells found in the ``store`` are not fitted again; each
    fitted cell is stored as it finishes."""
    store = store or Store(None)
    key = lambda c: ("cell", c.scenario, c.variant, c.method, c.seed)
    done = {c: store.get(key(c)) for c in cells}
    todo = [c for c in cells if done[c] is None]
    if todo:
        from tqdm import tqdm
        bar = dict(total=len(todo), disable=not progress or len(todo) < 20, desc="fits",
                   mininterval=2.0)
        if dask:
            results = _dask_results(todo, dask, jobs)
        elif jobs == 1:
            results = (run_cell(c) for c in todo)
        else:
            from joblib import Parallel, delayed
            results = Parallel(n_jobs=jobs, return_as="generator", batch_size=8)(
                delayed(run_cell)(c) for c in todo)
        for c, out in zip(todo, tqdm(results, **bar)):
            done[c] = store.put(key(c), out)
    return [done[c] for c in cells]


def table1_rows(rows):
    """Table 1 (paper §III): estimates and CRBs of the first seed, the paper's beside."""
    paper = paper_table1()
    first = {}
    for r in rows["estimates"]:
        scen, variant, method, seed, par, est, crb, _ = r
        if scen != "scalar-doublet":
            continue
        first.setdefault((variant, method), seed)
        if seed == first[(variant, method)]:
            pe, pc = paper.get((variant, par, method), (math.nan, math.nan))
            yield [variant, par, method, est, crb, pe, pc]


def write_results(out, rows):
    """CONTRACT §4 files, each written atomically."""
    out = Path(out)
    write_csv(out / "runs.csv", RUN_COLUMNS, rows["runs"])
    write_csv(out / "estimates.csv", ESTIMATE_COLUMNS, rows["estimates"])
    write_csv(out / "ratios.csv", RATIO_COLUMNS, rows["ratios"])
    write_csv(out / "timing.csv", TIMING_COLUMNS, rows["timing"])
    write_csv(out / "table1.csv", ["variant", "parameter", "method", "estimate", "crb",
                                   "paper_estimate", "paper_crb"], list(table1_rows(rows)))
    write_trace(out / "trace.csv", rows["trace"])
    for name, cols in (("modes", ["scenario", "variant", "model", "kind", "value", "zeta"]),
                       ("initial_states", ["scenario", "variant", "method", "seed", "maneuver",
                                           "state", "estimate", "truth"]),
                       ("validation", ["scenario", "variant", "maneuver", "model", "output",
                                       "time", "value"])):
        if rows.get(name):
            write_csv(out / f"{name}.csv", cols, rows[name])
    if rows.get("contours"):
        write_csv(out / "contours.csv", ["scenario", "variant", "method", "param_x", "x",
                                         "param_y", "y", "cost"], rows["contours"])


def write_trace(path, trace_rows):
    """trace.csv: one row per iteration; ``theta_<name>``, ``grad_<name>`` per parameter.
    Scenarios with different parameters share the file: the columns are the union, in
    order of appearance (θ columns first), blank where a scenario lacks the parameter."""
    extra = list(dict.fromkeys(k for r in trace_rows for k in r if k not in TRACE_COLUMNS))
    extra = [k for k in extra if k.startswith("theta_")] + [k for k in extra
                                                            if k.startswith("grad_")]
    cols = TRACE_COLUMNS + extra
    write_csv(path, cols, ([r.get(c, math.nan) for c in cols] for r in trace_rows))


def run_bench(args):
    """``idbench bench``: the scenarios given (default: the paper's) into ``args.output``.

    Results are written only when the campaign is complete (each file atomically); with
    ``--resume`` the pieces finished before an interruption (SIGINT, SIGTERM) are reused.
    """
    if args.seeds is not None and args.seeds < 1:
        raise InputError("option", "--seeds", "must be ≥ 1")
    if args.jobs < 1:
        raise InputError("option", "--jobs", "must be ≥ 1")
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    for m in methods or []:
        get_method(m)
    names = args.scenarios or list(DEFAULT_SCENARIOS)
    special = {"perf", "scaling"}
    for name in names:
        if name not in special:
            find_scenario(name)
    out = Path(args.output)
    store = Store(out / ".partial")
    if not getattr(args, "resume", False):
        store.clear()
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        rows = {k: [] for k in ROW_KINDS}
        for name in names:
            if name in special:
                continue
            part = run_scenario(name, methods, args.seeds, args.jobs,
                                repeats=5 if args.quick else None, store=store,
                                dask=getattr(args, "dask", None))
            for k, v in part.items():
                rows[k] += v
        if any(rows.values()):
            write_results(out, rows)
        if "scaling" in names:
            from . import perf
            kw = dict(ps=(2, 10, 58), Ns=(250, 1000), repeats=2) if args.quick else {}
            scaling = store.cached(("scaling", args.quick), lambda: perf.scaling(**kw))
            write_csv(out / "scaling.csv", perf.SCALING_COLUMNS, scaling)
        if "perf" in names:
            from . import perf
            perf.run_perf(out, quick=args.quick)
    finally:
        signal.signal(signal.SIGTERM, previous)
    from .report import write_report
    write_report(out)
    store.clear()
    print(f"wrote {out}")
    return 0
