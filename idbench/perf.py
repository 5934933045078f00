"""Speed studies: CPU per cost-and-gradient evaluation vs the number of parameters p and
the record length N, on the 12-state BO-105 model (scaling.csv), and the engine's own
speed goal (perf.csv): one smoothing pass plus all gradients, 58 parameters, N up to 1e5.

Timing protocol as the harness: process CPU, BLAS pinned to one thread, compiled first,
repeats interleaved across implementations, medians.
"""
from __future__ import annotations

import resource
import statistics
import time

import numpy as np

from .data import Dataset, make_maneuver
from .method import get_method
from .model import model_from_dict
from .problem import Problem
from .simulate import find_scenario, fix_parameters, simulate_outputs

BO105 = "bo105-3211"
PERF_COLUMNS = ["implementation", "n", "m", "nu", "p", "N", "seconds", "q25_s", "q75_s",
                "repeats", "peak_mb"]
SCALING_COLUMNS = ["study", "method", "n", "p", "N", "seconds", "q25_s", "q75_s", "repeats"]


def bo105_model(p=None, variant="x0-fixed"):
    """The BO-105 identification model; with ``p`` only the first p parameters stay free
    (the others fixed at their start values)."""
    sc = find_scenario(BO105)
    doc = sc.doc
    if p is not None and p < len(doc["parameters"]):
        doc = fix_parameters(doc, list(doc["parameters"])[:p])
    return sc, model_from_dict({k: v for k, v in doc.items()
                                if k not in ("simulation", "variants", "bench")}, sc.path)


def long_record(N, seed=7):
    """N samples of the BO-105 truth driven by random steps (4 % amplitude, 0.5 s holds)
    on the four controls, the constant bias input and the scenario's noise; seeded."""
    sc = find_scenario(BO105)
    truth = sc.truth
    rng = np.random.default_rng(seed)
    holds = -(-N // 10)
    u = np.repeat(rng.choice([-4.0, 4.0], size=(holds, 4)), 10, axis=0)[:N]
    u = np.column_stack([u, np.ones(N)])
    z = simulate_outputs(truth.system(truth.theta_true), u, np.zeros(truth.n), rng)
    return make_maneuver(u, z, name=f"random{N}")


def _median(xs):
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return statistics.median(xs), q[0], q[2]


def time_evaluations(jobs, repeats):
    """``jobs``: {label: (method, problem, θ, options)} → {label: (median, q25, q75)} of one
    ``evaluate`` each, interleaved, after a warm-up."""
    from threadpoolctl import threadpool_limits
    samples = {k: [] for k in jobs}
    with threadpool_limits(limits=1), np.errstate(all="ignore"):
        for method, problem, theta, opts in jobs.values():
            method.evaluate(problem, theta, opts)
        for r in range(repeats):
            keys = list(jobs)
            keys = keys[r % len(keys):] + keys[:r % len(keys)]
            for k in keys:
                method, problem, theta, opts = jobs[k]
                t0 = time.process_time()
                method.evaluate(problem, theta, opts)
                samples[k].append(time.process_time() - t0)
    return {k: _median(v) for k, v in samples.items()}


def core_speed(sizes=(1000, 10000, 100000), repeats=5):
    """perf.csv rows for the engine: smoothing-id (exact time-varying) and
    smoothing-id-steady, p = 58 and p = 2, at each N."""
    si = get_method("smoothing-id")
    rows = []
    for N in sizes:
        man = long_record(N)
        jobs = {}
        for p in (58, 2):
            _, model = bo105_model(p)
            for label, steady in (("smoothing-id", False), ("smoothing-id-steady", True)):
                opts = si.parse_options({"steady_state": str(steady).lower()})
                jobs[(label, p)] = (si, Problem(model, Dataset.of([man])), model.theta0, opts)
        times = time_evaluations(jobs, repeats)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        for (label, p), (med, q25, q75) in times.items():
            rows.append([label, 12, 11, 5, p, N, med, q25, q75, repeats, peak])
    return rows


def scaling(ps=(2, 5, 10, 20, 40, 58), N=1000, Ns=(250, 1000, 4000), p_for_N=20,
            methods=("smoothing-id", "filter-error-ml", "augmented-smoother"), repeats=3):
    """scaling.csv rows: CPU per gradient vs p (at N) and vs N (at p_for_N)."""
    insts = {}
    for m in methods:
        try:
            insts[m] = get_method(m)
        except Exception:  # unavailable methods are left out of the study
            continue
    rows = []
    studies = [("p", p, N) for p in ps] + [("N", p_for_N, n_) for n_ in Ns]
    records = {n_: long_record(n_) for n_ in {s[2] for s in studies}}
    for study, p, n_ in studies:
        _, model = bo105_model(p)
        jobs = {m: (inst, Problem(model, Dataset.of([records[n_]])), model.theta0,
                    inst.parse_options(_speed_options(m))) for m, inst in insts.items()}
        for m, (med, q25, q75) in time_evaluations(jobs, repeats).items():
            rows.append([study, m, 12, p, n_, med, q25, q75, repeats])
    return rows


def _speed_options(method):
    """Each method in the configuration its users would time: ML with the steady-state
    filter and analytic sensitivities (the paper's §III set-up), SI exact."""
    return {"filter-error-ml": {"steady_state": "true"}}.get(method, {})
