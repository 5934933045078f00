"""Compile the numba kernels before first use, on every core: ``python -m idbench.warmup``.

The engine's loops are numba kernels cached on disk (``cache=True``, in the package's
``__pycache__``). On a fresh installation the first fit compiles the kernels it runs — about
a minute of one core for a two-parameter example — and a later process loads them in a
fraction of a second. This module fits every shipped method once on each shipped scenario
(its first simulated seed, the options its benchmark runs), split over ``--jobs`` processes,
so that the kernels and the signatures real fits use are compiled in parallel and cached;
``make venv`` runs it once after installing. What it does not reach still compiles on first
use, as before. Nothing is written but numba's cache.
"""
from __future__ import annotations

import argparse
import time
import warnings
from concurrent.futures import ProcessPoolExecutor

SCENARIOS = ("scalar-doublet", "scalar-noise", "scalar-multi", "bo105-3211")
MAX_ITER = 3          # a few iterations reach every kernel a fit runs; the answer is unused


# filter-error-ml on the exact (time-varying) filter: its sensitivity kernels are the
# longest single compilation (~20 s) and smoothing-ml's CRB needs them too; fitted first in
# the filter-based process, they are in the cache when smoothing-ml reaches them
EXACT_FILTER = ("scalar-doublet", "correct-q", "filter-error-ml", (("steady_state", False),))


def workloads():
    """(scenario, variant, bench label, extra options) of every fit to run: each scenario's
    benchmark methods and options per variant, every other shipped method with its defaults
    on the first variant of the scalar scenarios (on BO-105, statsmodels-ml alone takes a
    minute and a half and compiles nothing), and EXACT_FILTER."""
    from .method import registry
    from .scenario import bench_settings
    from .simulate import find_scenario
    out = [EXACT_FILTER]
    for name in SCENARIOS:
        sc = find_scenario(name)
        for i, variant in enumerate(sc.variants):
            labels = list(bench_settings(sc, variant).get("methods", []))
            if i == 0 and name.startswith("scalar"):
                labels += [m for m, entry in registry().items()
                           if entry.cls is not None and m not in labels]
            out += [(name, variant, label, ()) for label in labels]
    return out


def run(jobs_):
    """Fit each (scenario, variant, label, extra options) of ``jobs_`` once; the seconds it
    took."""
    import numpy as np

    from .method import get_method
    from .problem import Problem
    from .scenario import method_options
    from .simulate import find_scenario
    t0 = time.perf_counter()
    data = {}
    for name, variant, label, extra in jobs_:
        sc = find_scenario(name)
        if name not in data:
            data[name] = sc.simulate(int(sc.doc.get("simulation", {}).get("seed", 0)))
        method = get_method(label.split("/", 1)[0])
        try:
            opts = method_options(sc, method, variant, label=label)
            opts.update(extra, max_iter=MAX_ITER)
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                method.fit(Problem(sc.model(variant), data[name]), opts)
        except Exception:   # noqa: BLE001 - a method that refuses a model compiles nothing more
            pass
    return time.perf_counter() - t0


SMOOTHING = ("smoothing-id", "smoothing-ml", "augmented-smoother")   # the smoother's kernels


def split(items, parts):
    """``items`` in ``parts`` lists that compile different kernels as far as possible: the
    smoother-based methods (smoothing kernels, tangent and likelihood passes) apart from the
    filter-based ones (sensitivity filters, adjoint, Kalman), so that two processes do not
    compile the same kernel side by side; more parts deal each family round-robin. The
    order is kept: EXACT_FILTER starts the filter-based part."""
    smooth = [w for w in items if w[2].split("/", 1)[0] in SMOOTHING]
    other = [w for w in items if w not in smooth]
    if parts == 1:
        return [items]
    half = parts // 2
    return [smooth[i::half] for i in range(half)] + \
        [other[i::parts - half] for i in range(parts - half)]


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m idbench.warmup", description=__doc__.split(
        "\n")[0])
    ap.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args(argv)
    todo = workloads()
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        list(pool.map(run, split(todo, max(1, args.jobs))))
    print(f"idbench: numba kernels compiled and cached ({len(todo)} fits, "
          f"{time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
