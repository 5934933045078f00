"""The consistency study: bias and RMSE in CRB units against the record length N.

J* (smoothing-id) is the joint MAP of the states and θ, not the likelihood: its minimizer
carries a bias that does not shrink with N while the CRB shrinks like 1/√N
(docs/methods.md §7). This study measures it on the paper's scalar model (a = 0.9,
h = 0.5, q = 0.01, r = 0.1, known x_0 = 0; start a = 0.7, h = 0.3) driven by a random ±1
input held 10 samples, every sample measured, for N = 31 … 10⁶ and several seeds:

    bias_i / CRB_i = mean_s(θ̂_i − θ_i) / CRB_i,     RMSE_i / CRB_i,

with CRB_i the median over seeds of the exact likelihood's CRB (smoothing-ml's Hessian)
at that N — one yardstick for every method. Every method runs at its best: a tight
tolerance (relative change of J below 1e-10), steady-state recursions on long records
(exact on the paper's 31 samples), the augmented smoother only where it is affordable.
Seeds are fixed (numpy SeedSequence([seed, N])).
"""
from __future__ import annotations

import math

import numpy as np

from .data import Dataset, make_maneuver
from .method import get_method
from .problem import Problem
from .simulate import find_scenario, simulate_outputs

COLUMNS = ["method", "N", "seed", "parameter", "estimate", "truth", "crb", "converged",
           "iterations"]
SUMMARY_COLUMNS = ["method", "N", "parameter", "seeds", "bias", "bias_se", "rmse", "crb",
                   "bias_over_crb", "bias_se_over_crb", "rmse_over_crb"]
STUDY = {  # N: seeds
    31: 50, 1000: 50, 10000: 30, 100000: 20, 1000000: 8}
QUICK = {1000: 10, 100000: 6}
AUGMENTED_MAX_N = 10000
METHODS = ("smoothing-id", "smoothing-ml", "filter-error-ml", "augmented-smoother")


def scalar_model():
    """The paper's scalar model as identified (q, r known) and its truth."""
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    return model, sc.truth.theta_true


def record(model, theta, N, seed):
    """One maneuver of N samples: u a random ±1 held 10 samples, x_0 = 0; seeded."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, N]))
    u = np.repeat(rng.choice([-1.0, 1.0], size=N // 10 + 1), 10)[:N, None]
    z = simulate_outputs(model.system(theta), u, np.zeros(model.n), rng)
    return Dataset.of([make_maneuver(u, z, name=f"random{N}")])


def options(method, N):
    long = N > 128
    opts = {"tol": "1e-10", "max_iter": "200"}
    if method.name in ("smoothing-id", "smoothing-ml", "filter-error-ml"):
        opts["steady_state"] = "true" if long else "false"
    if method.name == "filter-error-ml" and long:
        opts["sensitivity"] = "analytic"
    if method.name in ("smoothing-id", "smoothing-ml"):
        opts["crb"] = "hessian"
    return method.parse_options(opts)


def fit_cell(name, N, seed):
    """Rows of one method on one record."""
    model, truth = scalar_model()
    data = record(model, truth, N, seed)
    method = get_method(name)
    with np.errstate(all="ignore"):
        res = method.fit(Problem(model, data), options(method, N))
    return [[name, N, seed, p, float(e), float(t), float(c), bool(res.converged),
             res.iterations] for p, e, t, c in zip(model.names, res.estimates, truth, res.crb)]


def cells(study):
    return [(m, N, s) for N, seeds in study.items() for s in range(1, seeds + 1)
            for m in METHODS if m != "augmented-smoother" or N <= AUGMENTED_MAX_N]


def run(study=None, jobs=1):
    """Every cell's rows (COLUMNS), in cell order."""
    from joblib import Parallel, delayed
    todo = cells(study or STUDY)
    out = Parallel(n_jobs=jobs)(delayed(fit_cell)(*c) for c in todo)
    return [row for rows in out for row in rows]


def summarize(rows):
    """SUMMARY_COLUMNS per method, N and parameter; the CRB yardstick is smoothing-ml's
    median CRB at that N and parameter."""
    import pandas as pd
    df = pd.DataFrame(rows, columns=COLUMNS)
    ref = (df[df.method == "smoothing-ml"].groupby(["N", "parameter"]).crb.median())
    out = []
    for (m, N, par), g in df.groupby(["method", "N", "parameter"], sort=False):
        err = g.estimate - g.truth
        crb = float(ref.get((N, par), math.nan))
        bias, se = float(err.mean()), float(err.std(ddof=1) / math.sqrt(len(err)))
        rmse = float(np.sqrt(np.mean(err ** 2)))
        out.append([m, int(N), par, len(err), bias, se, rmse, crb, bias / crb, se / crb,
                    rmse / crb])
    return out
