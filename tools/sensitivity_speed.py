"""The forward-sensitivity filters before and after stacking all p sensitivities into one
recursion (issue 17 item 2), side by side in one process.

BEFORE is idbench/filtering.py and idbench/filter_ml.py of a git commit (default HEAD),
read with ``git show <commit>:<path>`` at run time into a package ``idbench_before`` in a
temporary directory (relative imports pointed at the installed idbench for every other
module; numba caches there); AFTER is the working tree. Both compute, on the same Problem
and θ, one filter pass and the sensitivities (``filter_ml.filter_pass`` +
``filter_ml.sensitivities``: what ``filter-error-ml`` with ``gradient=sensitivity`` does per
cost + gradient, and with the eq. 14 information per Gauss–Newton iteration).

* ``--check``: J, ∇J and M of both on the scalar-doublet scenario and on BO-105 for every
  analytic variant (steady / exact time varying / estimated R̄ / x_0 estimated), the largest
  relative difference of each (to the largest entry); ``--fits``: whole Gauss–Newton fits
  (θ̂, J, CRB) on scalar-doublet seeds 1–3 and BO-105 seed 1, steady and exact;
* timing (default): BO-105 (``idbench.perf.bo105_model(58)``, ``long_record``), the exact
  time-varying filter at N = 1e4 and the steady one at N = 1e5, process CPU per call, BLAS
  pinned to one thread, both compiled first, repeats interleaved (the order alternating),
  medians; with the fraction of the single-core peak (``perf.flops`` / time /
  ``perf.peak_flops``).

    .venv/bin/python tools/sensitivity_speed.py --check
    .venv/bin/python tools/sensitivity_speed.py --fits
    .venv/bin/python tools/sensitivity_speed.py --repeats 5
"""
from __future__ import annotations

import argparse
import importlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FILES = ("filtering", "filter_ml")
VARIANTS = {"steady": {"steady_state": "true"},
            "exact": {"steady_state": "false"},
            "steady-estimated": {"steady_state": "true", "innovation_covariance": "estimated"},
            "exact-estimated": {"steady_state": "false", "innovation_covariance": "estimated"},
            "steady-x0": {"steady_state": "true", "estimate_initial_state": "true"},
            "exact-x0": {"steady_state": "false", "estimate_initial_state": "true"}}


def load_before(commit):
    """The commit's filtering and filter_ml as package ``idbench_before`` (a directory per
    commit under the temporary directory, so numba's cache survives between runs)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", commit], capture_output=True,
                         text=True, check=True).stdout.strip()
    pkg = Path(tempfile.gettempdir()) / f"idbench_before_{sha[:12]}" / "idbench_before"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text("")
    for name in FILES:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{sha}:idbench/{name}.py"],
                             capture_output=True, text=True, check=True).stdout
        src = src.replace("from . import filtering", "from idbench_before import filtering")
        src = re.sub(r"^from \.(\w+) import", r"from idbench.\1 import", src, flags=re.M)
        path = pkg / f"{name}.py"
        if not path.exists() or path.read_text() != src:
            path.write_text(src)
    sys.path.insert(0, str(pkg.parent))
    return importlib.import_module("idbench_before.filter_ml"), sha


def engines(commit):
    import idbench.filter_ml as after
    before, sha = load_before(commit)
    return {"before": before, "after": after}, sha


def evaluate(mod, problem, options, theta, want_info):
    """(J, ∇J, M) of one filter pass and the sensitivities of engine ``mod``."""
    from idbench.method import get_method
    opts = get_method("filter-error-ml").parse_options(dict(options, gradient="sensitivity",
                                                            sensitivity="analytic"))
    st = mod.settings(opts)
    setup = mod.Setup(problem, st)
    phi = np.concatenate([theta, *setup.x0s(np.concatenate(
        [theta, np.tile(setup.x0bar, len(setup.mans))]))[:len(setup.mans)]]) \
        if st.x0_est else theta
    nom = mod.filter_pass(problem, setup, phi)
    g, M = mod.sensitivities(problem, setup, nom, want_info=want_info)
    return nom.cost, g, M


def cases(N_exact=300, N_steady=2000):
    from idbench.data import Dataset
    from idbench.perf import bo105_model, long_record
    from idbench.simulate import find_scenario
    sc = find_scenario("scalar-doublet")
    scalar = sc.model("correct-q")
    yield "scalar-doublet", scalar, sc.simulate(1), scalar.theta0
    _, bo = bo105_model(58)
    for N in sorted({N_exact, N_steady}):
        yield f"bo105 N={N}", bo, Dataset.of([long_record(N)]), bo.theta0


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def check(eng):
    from idbench.problem import Problem
    worst = 0.0
    print("| case | variant | J | ∇J | M |\n|---|---|---|---|---|")
    for label, model, data, theta in cases():
        for name, opts in VARIANTS.items():
            if "x0" in name and label.startswith("bo105") and "exact" in name:
                continue     # (the 12 x_0 sensitivities add nothing new to the comparison)
            if label.startswith("bo105") and ("exact" in name) != label.endswith("300"):
                continue
            out = {k: evaluate(mod, Problem(model, data), opts, theta, True)
                   for k, mod in eng.items()}
            (Jb, gb, Mb), (Ja, ga, Ma) = out["before"], out["after"]
            d = (abs(Ja - Jb) / abs(Jb), rel(ga, gb), rel(Ma, Mb))
            worst = max(worst, *d)
            print(f"| {label} | {name} | {d[0]:.1e} | {d[1]:.1e} | {d[2]:.1e} |", flush=True)
    print(f"\nlargest relative difference: {worst:.2e}")
    return worst


def fits(eng, seeds=3):
    """Whole Gauss–Newton fits of filter-error-ml (gradient=sensitivity) with BEFORE's and
    AFTER's ``sensitivities`` (swapped into idbench.filter_ml for the BEFORE run): the
    largest relative difference of θ̂, J and the CRBs."""
    import idbench.filter_ml as fm
    import idbench.methods.filter_error_ml as meth
    from idbench.method import get_method
    from idbench.problem import Problem
    from idbench.simulate import find_scenario
    method = get_method("filter-error-ml")
    worst = 0.0
    print("| scenario | seed | filter | iterations | θ̂ | J | CRB |\n|---|---|---|---|---|---|---|")
    runs = [("scalar-doublet", "correct-q", s) for s in range(1, seeds + 1)]
    runs += [("bo105-3211", None, 1)]
    for scenario, variant, seed in runs:
        sc = find_scenario(scenario)
        model, data = sc.model(variant), sc.simulate(seed)
        for steady in ("true", "false"):
            opts = method.parse_options({"steady_state": steady, "sensitivity": "analytic",
                                         "gradient": "sensitivity"})
            res = {}
            for k, mod in eng.items():
                saved = fm.sensitivities
                fm.sensitivities = mod.sensitivities
                if hasattr(meth, "sensitivities"):
                    meth.sensitivities = mod.sensitivities
                try:
                    res[k] = method.fit(Problem(model, data), opts)
                finally:
                    fm.sensitivities = saved
                    if hasattr(meth, "sensitivities"):
                        meth.sensitivities = saved
            b, a = res["before"], res["after"]
            d = (rel(a.estimates, b.estimates), abs(a.cost - b.cost) / abs(b.cost),
                 rel(a.crb, b.crb))
            worst = max(worst, *d)
            print(f"| {scenario} | {seed} | {'steady' if steady == 'true' else 'exact'} | "
                  f"{b.iterations} / {a.iterations} | {d[0]:.1e} | {d[1]:.1e} | {d[2]:.1e} |",
                  flush=True)
    print(f"\nlargest relative difference: {worst:.2e}")
    return worst


def timing(eng, repeats, N_exact, N_steady, want_info):
    from idbench import perf
    from idbench.data import Dataset
    from idbench.perf import bo105_model, long_record
    from idbench.problem import Problem
    from idbench.timing import one_thread
    _, model = bo105_model(58)
    d = perf._dims(model)
    peak = perf.peak_flops(1200)
    jobs = {}
    for name, N in (("exact", N_exact), ("steady", N_steady)):
        data = Dataset.of([long_record(N)])
        for k, mod in eng.items():
            jobs[(name, k)] = (mod, Problem(model, data), VARIANTS[name], N)
    samples = {key: [] for key in jobs}
    with one_thread():
        warm = Dataset.of([long_record(200)])
        for mod in eng.values():                         # compile (or load the cache)
            for name in ("exact", "steady"):
                evaluate(mod, Problem(model, warm), VARIANTS[name], model.theta0, want_info)
        for r in range(repeats):
            for key in (list(jobs) if r % 2 == 0 else list(jobs)[::-1]):
                mod, problem, opts, N = jobs[key]
                t0 = time.process_time()
                evaluate(mod, problem, opts, model.theta0, want_info)
                samples[key].append(time.process_time() - t0)
                print(f"  {key[0]:6s} {key[1]:6s} N = {N:>6}: {samples[key][-1]:.3f} s",
                      flush=True)
    what = "cost + gradient + information" if want_info else "cost + gradient"
    print(f"\nBO-105 (n = 12, m = 11, p = 58), {what}, one thread, medians of {repeats}; "
          f"peak {peak / 1e9:.1f} GFLOP/s\n")
    print("| filter | N | before s | after s | speed-up | flops | fraction of peak "
          "before / after |\n|---|---|---|---|---|---|---|")
    for name, impl in (("exact", "filter-error-ml-exact"), ("steady", "filter-error-ml")):
        N = jobs[(name, "after")][3]
        tb, ta = (statistics.median(samples[(name, k)]) for k in ("before", "after"))
        f = perf.flops(impl, d, N)       # (a model of the cost + gradient only)
        frac = ("– | –" if want_info else
                f"{f:.3g} | {100 * f / tb / peak:.2f} % / {100 * f / ta / peak:.2f} %")
        print(f"| {name} | {N:,} | {tb:.3f} | {ta:.3f} | {tb / ta:.1f}× | {frac} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--commit", default="HEAD", help="the BEFORE commit")
    ap.add_argument("--check", action="store_true", help="compare J, ∇J, M instead of timing")
    ap.add_argument("--fits", action="store_true",
                    help="compare whole fits (θ̂, J, CRB) instead of timing")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--exact-n", type=int, default=10000)
    ap.add_argument("--steady-n", type=int, default=100000)
    ap.add_argument("--information", action="store_true",
                    help="time the evaluation with the eq. 14 information (a Gauss–Newton "
                         "iteration) instead of cost + gradient")
    a = ap.parse_args(argv)
    eng, sha = engines(a.commit)
    print(f"BEFORE: {sha[:10]} (idbench/filtering.py, idbench/filter_ml.py); AFTER: {ROOT}")
    if a.check or a.fits:
        return 0 if (check(eng) if a.check else fits(eng)) < 1e-10 else 1
    timing(eng, a.repeats, a.exact_n, a.steady_n, a.information)
    return 0


if __name__ == "__main__":
    sys.exit(main())
