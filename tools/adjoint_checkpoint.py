"""Exact adjoint gradient before and after checkpointing: time and peak memory vs N.

BEFORE is a git worktree of the commit that stored every sample's forward quantities
(``git worktree add /tmp/adj_before <commit>``), AFTER the tree this file lives in. The
BO-105 system at θ0 (idbench.perf.bo105_model) and the records idbench.perf.long_record(N)
are written once to ``--out`` by a child running the BEFORE tree (committed code), so that
both trees get the very same arrays. Each measurement is a fresh child process of this
script (``--child``) with PYTHONPATH = one tree only, OMP/OPENBLAS/MKL threads = 1: it
compiles on 200 samples, then times ``idbench.adjoint.tv_cost_gradient(system, maneuver,
x0, P0, workspace)`` (the call of filter-error-ml with gradient=adjoint, steady_state=false;
a Workspace reused as Problem.workspace is) ``--repeats`` times with time.process_time
(one untimed call first), reports getrusage's ru_maxrss before the first call on the
record and at the end, J, and saves G for the comparison of the two trees. Children
alternate BEFORE/AFTER for ``--rounds`` rounds (the order flips each round); sizes listed
in ``--once`` time the first call only (no untimed one), and BEFORE in one child only
(it needs ≈ 4 GB and 15 s at N = 1e6).

    .venv/bin/python tools/adjoint_checkpoint.py                 # ≈ 3 min
    .venv/bin/python tools/adjoint_checkpoint.py --sizes 10000 --rounds 2

prints a markdown table (median seconds, µs per sample, ratio, peak MB, max |ΔG|/max|G|).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

AFTER_ROOT = Path(__file__).resolve().parent.parent
KEYS = ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")
WARMUP_N = 200


def _use_tree(root):
    """Import idbench from ``root`` only (not through the venv's editable-install finder)."""
    sys.meta_path[:] = [f for f in sys.meta_path
                        if "__editable__" not in (getattr(f, "__module__", "") or "")]
    sys.path[:] = [p for p in sys.path if "__editable__" not in p]
    sys.path.insert(0, str(root))
    sys.path_importer_cache.clear()
    import idbench
    if not Path(idbench.__file__).resolve().is_relative_to(Path(root).resolve()):
        raise SystemExit(f"imported idbench from {idbench.__file__}, not {root}")


def prepare(root, out, sizes):
    _use_tree(root)
    import numpy as np
    from idbench.perf import bo105_model, long_record
    _, model = bo105_model()
    s = model.system(model.theta0)
    for N in sorted(set(sizes) | {WARMUP_N}):
        man = long_record(N)
        np.savez(out / f"record_{N}.npz", u=man.u, z=man.z, x0=model.x0, P0=model.P0,
                 **{k: getattr(s, k) for k in KEYS})


def child(root, out, tag, N, repeats, untimed):
    _use_tree(root)
    import resource

    import numpy as np
    from idbench.adjoint import tv_cost_gradient
    from idbench.data import make_maneuver
    from idbench.model import System
    from idbench.smoother import Workspace

    def load(n):
        d = np.load(out / f"record_{n}.npz")
        return (System(*(d[k] for k in KEYS)), make_maneuver(d["u"], d["z"]), d["x0"],
                d["P0"])
    tv_cost_gradient(*load(WARMUP_N))
    system, man, x0, P0 = load(N)
    ws = Workspace()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if untimed:
        tv_cost_gradient(system, man, x0, P0, ws)
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        J, G = tv_cost_gradient(system, man, x0, P0, ws)
        times.append(time.process_time() - t0)
    np.savez(out / f"G_{tag}_{N}.npz", J=J, **G)
    print(json.dumps({"times": times, "J": J, "rss0_mb": rss0,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def run_child(root, out, tag, N, repeats, untimed):
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, __file__, "--child", tag, "--root", str(root), "--out", str(out),
           "--sizes", str(N), "--repeats", str(repeats)] + ([] if untimed else ["--no-untimed"])
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="/tmp/adj_before")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--once", default="1000000", help="sizes run once per tree")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="/tmp/adjoint_checkpoint")
    ap.add_argument("--child")
    ap.add_argument("--root")
    ap.add_argument("--no-untimed", action="store_true")
    a = ap.parse_args()
    out = Path(a.out)
    sizes = [int(s) for s in a.sizes.split(",")]
    if a.child:
        return child(Path(a.root), out, a.child, sizes[0], a.repeats, not a.no_untimed)
    out.mkdir(parents=True, exist_ok=True)
    before = Path(a.before)
    subprocess.run([sys.executable, __file__, "--child", "prepare", "--root", str(before),
                    "--out", str(out), "--sizes", a.sizes],
                   env=dict(os.environ, PYTHONPATH=str(before)), check=True)
    once = {int(s) for s in a.once.split(",") if s}
    trees = {"before": before, "after": AFTER_ROOT}
    import numpy as np
    rows = []
    for N in sizes:
        res = {t: [] for t in trees}
        for r in range(a.rounds):
            for t in (("before", "after") if r % 2 == 0 else ("after", "before")):
                if N in once and t == "before" and res[t]:
                    continue
                res[t].append(run_child(trees[t], out, t, N, 1 if N in once else a.repeats,
                                        N not in once))
        med = {t: statistics.median(x for c in res[t] for x in c["times"]) for t in trees}
        peak = {t: max(c["peak_mb"] for c in res[t]) for t in trees}
        base = {t: max(c["rss0_mb"] for c in res[t]) for t in trees}
        Gb, Ga = np.load(out / f"G_before_{N}.npz"), np.load(out / f"G_after_{N}.npz")
        dG = max(float(np.max(np.abs(Ga[k] - Gb[k])) / np.max(np.abs(Gb[k])))
                 for k in Gb.files if k != "J")
        dJ = abs(float(Ga["J"]) - float(Gb["J"])) / abs(float(Gb["J"]))
        rows.append((N, med, peak, base, dJ, dG, sum(len(c["times"]) for c in res["after"])))
    print("| N | before s | after s | before µs/sample | after µs/sample | after/before | "
          "peak MB before | peak MB after | MB before the call (b/a) | ΔJ rel | max ΔG rel "
          "| timed calls per tree |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for N, med, peak, base, dJ, dG, nt in rows:
        b, f = med["before"], med["after"]
        print(f"| {N:,} | {b:.4g} | {f:.4g} | {1e6 * b / N:.2f} | {1e6 * f / N:.2f} | "
              f"{f / b:.2f} | {peak['before']:.0f} | {peak['after']:.0f} | "
              f"{base['before']:.0f}/{base['after']:.0f} | {dJ:.1e} | {dG:.1e} | {nt} |")


if __name__ == "__main__":
    if "--child" in sys.argv and sys.argv[sys.argv.index("--child") + 1] == "prepare":
        i = sys.argv.index
        prepare(Path(sys.argv[i("--root") + 1]), Path(sys.argv[i("--out") + 1]),
                [int(s) for s in sys.argv[i("--sizes") + 1].split(",")])
    else:
        main()
