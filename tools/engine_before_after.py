"""Engine speed before and after the session's refactoring, measured in one run.

BEFORE is a git worktree of the commit at the start of the session (default 7a54167, at
/tmp/engine_before: methods in a top-level ``methods/`` folder, a global refcount buffer
pool in idbench/smoother.py); AFTER is the working tree this file lives in (methods in
``idbench.methods``, a workspace per Problem). For each tree a child process of this same
script (``--child``) runs with PYTHONPATH = that tree only and OMP/OPENBLAS/MKL threads = 1
(and threadpoolctl's limit of 1 inside), and times with ``time.process_time`` the calls
on the 12-state BO-105 model (p = 58, ``idbench.perf.bo105_model(58)``) and the long
records ``idbench.perf.long_record(N)``:

* ``si-steady``: ``smoothing_id.cost_and_gradient(problem, θ0, steady=True)`` (one steady
  smoothing pass + all 58 gradients);
* ``si-exact``: the same with ``steady=False`` (exact time-varying pass);
* ``feml-steady``: ``get_method("filter-error-ml").evaluate(problem, θ0, options)`` with
  steady_state=true, sensitivity=analytic (and gradient=sensitivity where that option
  exists: AFTER's working tree has it, default adjoint; BEFORE has no such option);
* ``sml-exact`` / ``sml-steady`` (with ``--calls``; both trees need the method):
  ``get_method("smoothing-ml").evaluate(problem, θ0, options)`` with steady_state=false /
  true — the exact likelihood's cost + gradient. With ``si-exact`` (``si-steady``) in the
  same run, the report adds its ratio to the smoothing pass, per tree.

Each (call, N) has its own Problem, built once and reused for the warm-up call and every
repeat (the old code reused its global pool, the new one the Problem's workspace). Numba is
compiled first on a 200-sample record, then every (call, N) is called once untimed; the
repeats rotate the order of the calls. Children alternate BEFORE/AFTER for several
rounds (the order flips each round). The child removes the editable-install finder of the
venv from sys.meta_path, and in the BEFORE tree ignores the installed ``idbench.methods``
entry points (they name modules of the AFTER tree); it checks that idbench, the method
classes and every loaded module under either tree come from its own tree, and reports J
and |∇J| so that both trees are seen to compute the same thing.

    .venv/bin/python tools/engine_before_after.py            # ≈ 5 min on 2 cores
    .venv/bin/python tools/engine_before_after.py --rounds 3 --repeats 3 --sizes 10000
    .venv/bin/python tools/engine_before_after.py --commit HEAD --calls si-exact,sml-exact \
        --sizes 10000,100000 --out /tmp/sml_before_after

writes results/engine_before_after.csv and results/engine_before_after.md.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import time
from pathlib import Path

AFTER_ROOT = Path(__file__).resolve().parent.parent
BEFORE_ROOT = Path("/tmp/engine_before")
BEFORE_COMMIT = "7a54167"
CALLS = ("si-steady", "si-exact", "feml-steady")
CALL_TEXT = {"si-steady": "smoothing pass, steady, + all gradients",
             "si-exact": "smoothing pass, exact, + all gradients",
             "feml-steady": "filter-error-ml steady analytic gradient",
             "sml-exact": "smoothing-ml exact (time-varying) cost + gradient",
             "sml-steady": "smoothing-ml steady cost + gradient"}
RATIOS = (("sml-exact", "si-exact"), ("sml-steady", "si-steady"))
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
WARMUP_N = 200
CHEAP_S = 0.5        # calls below this many CPU seconds get cheap_factor × the repeats


# -- child ----------------------------------------------------------------------------------

def _file_hashes(root):
    """{relative path: sha256[:16]} of the engine's Python sources (idbench/, methods/)."""
    out = {}
    for sub in ("idbench", "methods"):
        for path in sorted((root / sub).rglob("*.py")) if (root / sub).is_dir() else []:
            out[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return out


def _tree_hash(hashes):
    return hashlib.sha256(json.dumps(hashes, sort_keys=True).encode()).hexdigest()[:16]


def _drop_editable_finder():
    """Remove the venv's editable-install finder (it maps ``idbench`` to the AFTER tree and
    would resolve submodules missing in the BEFORE tree there)."""
    sys.meta_path[:] = [f for f in sys.meta_path
                        if "__editable__" not in (getattr(f, "__module__", "") or "")]
    sys.path_hooks[:] = [h for h in sys.path_hooks
                         if "__editable__" not in (getattr(h, "__module__", "") or "")]
    sys.path[:] = [p for p in sys.path if "__editable__" not in p]
    sys.path_importer_cache.clear()


def _under(path, root):
    try:
        Path(path).resolve().relative_to(root)
        return True
    except ValueError:
        return False


def child(tree, root, other, sizes, repeats, cheap_factor):
    _drop_editable_finder()
    root, other = Path(root).resolve(), Path(other).resolve()
    file_hashes = _file_hashes(root)
    import gc
    import inspect
    import warnings

    import numpy as np
    from threadpoolctl import threadpool_info, threadpool_limits

    import idbench
    if not _under(idbench.__file__, root):
        raise SystemExit(f"{tree}: imported idbench from {idbench.__file__}, not {root}")
    import idbench.method as idm
    if tree == "before" and not (root / "idbench" / "methods").is_dir():
        class _NoEntryPoints:   # the installed entry points belong to the AFTER tree
            @staticmethod
            def entry_points(**kw):
                return []
        idm.metadata = _NoEntryPoints
    from idbench.data import Dataset
    from idbench.method import get_method
    from idbench.perf import bo105_model, long_record
    from idbench.problem import Problem

    si = get_method("smoothing-id")
    sid = inspect.getmodule(type(si))
    cost_and_gradient = sid.cost_and_gradient
    ml = get_method("filter-error-ml")
    ml_opts = {"steady_state": "true", "sensitivity": "analytic"}
    if "gradient" in ml.all_options():
        ml_opts["gradient"] = "sensitivity"
    ml_parsed = ml.parse_options(ml_opts)
    if any(k.startswith("sml-") for k in CALLS):
        sml = get_method("smoothing-ml")
        sml_parsed = {k: sml.parse_options({"steady_state": "true" if k == "sml-steady"
                                            else "false"}) for k in ("sml-exact", "sml-steady")}
    _, model = bo105_model(58)
    if (model.n, model.p) != (12, 58):
        raise SystemExit(f"{tree}: BO-105 model has n = {model.n}, p = {model.p}")
    theta = model.theta0

    def pooled_ids(probs):
        """ids of the record-length arrays kept between calls: the old layout's global pool
        (BEFORE = 7a54167), otherwise the workspaces of these Problems."""
        if hasattr(sys.modules["idbench.smoother"], "_BUFFERS"):
            return {id(v) for v in sys.modules["idbench.smoother"]._BUFFERS._held.values()}
        return {id(v) for p in probs.values() for v in p.workspace._held.values()}

    def make_calls(man):
        probs = {k: Problem(model, Dataset.of([man])) for k in CALLS}
        make = {
            "si-steady": lambda: cost_and_gradient(probs["si-steady"], theta, steady=True),
            "si-exact": lambda: cost_and_gradient(probs["si-exact"], theta, steady=False),
            "feml-steady": lambda: ml.evaluate(probs["feml-steady"], theta, ml_parsed),
            "sml-exact": lambda: sml.evaluate(probs["sml-exact"], theta,
                                              sml_parsed["sml-exact"]),
            "sml-steady": lambda: sml.evaluate(probs["sml-steady"], theta,
                                               sml_parsed["sml-steady"])}
        return probs, {k: make[k] for k in CALLS}

    samples = {k: {} for k in CALLS}
    checks = {k: {} for k in CALLS}
    pool = {}
    with threadpool_limits(limits=1), np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_start = time.perf_counter()
        for f in make_calls(long_record(WARMUP_N))[1].values():    # numba compile / cache load
            f()
        warm_s = time.perf_counter() - t_start
        blas = [{k: d.get(k) for k in ("internal_api", "num_threads", "version")}
                for d in threadpool_info()]
        for N in sizes:
            probs, calls = make_calls(long_record(N))
            reps = {}
            for k, f in calls.items():           # untimed: fills the pool / workspace
                t0 = time.process_time()
                J, g = f()
                t1 = time.process_time() - t0
                reps[k] = repeats * (cheap_factor if t1 < CHEAP_S else 1)
                checks[k][N] = {"J": float(J), "grad_norm": float(np.linalg.norm(g)),
                                "grad0": float(g[0])}
                del g
                samples[k][N] = []
            ids0 = pooled_ids(probs)
            for r in range(max(reps.values())):
                order = CALLS[r % len(CALLS):] + CALLS[:r % len(CALLS)]
                for k in order:
                    if len(samples[k][N]) >= reps[k]:
                        continue
                    f = calls[k]
                    gc.collect()
                    t0 = time.process_time()
                    f()
                    samples[k][N].append(time.process_time() - t0)
            ids1 = pooled_ids(probs)
            pool[N] = {"kept": len(ids0), "replaced": len(ids0 - ids1)}
            del calls, probs
    stray = sorted(name for name, m in list(sys.modules.items())
                   if getattr(m, "__file__", None)
                   and (any(_under(m.__file__, other / sub) for sub in ("idbench", "methods"))
                        or (name.split(".")[0] == "idbench"
                            and not _under(m.__file__, root / "idbench"))))
    if stray:
        raise SystemExit(f"{tree}: modules from the other tree: {stray}")
    loaded = sorted(str(Path(m.__file__).resolve().relative_to(root))
                    for m in list(sys.modules.values())
                    if getattr(m, "__file__", None)
                    and any(_under(m.__file__, root / sub) for sub in ("idbench", "methods")))
    files = {"idbench": idbench.__file__, "smoothing_id": sid.__file__,
             "filter_error_ml": inspect.getfile(type(ml)),
             "perf": sys.modules["idbench.perf"].__file__}
    for name, path in files.items():
        if not _under(path, root):
            raise SystemExit(f"{tree}: {name} from {path}, not {root}")
    import numba
    print(json.dumps({"tree": tree, "files": files, "smoothing_id_module": sid.__name__,
                      "ml_options": ml_opts, "source_hash": _tree_hash(file_hashes),
                      "file_hashes": file_hashes, "loaded": loaded, "pool": pool,
                      "warmup_wall_s": warm_s, "blas": blas, "numpy": np.__version__,
                      "numba": numba.__version__, "samples": samples, "checks": checks,
                      "env_threads": {v: os.environ.get(v) for v in THREAD_VARS}}))


# -- parent ---------------------------------------------------------------------------------

def _git(*args, cwd=AFTER_ROOT):
    return subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


def ensure_worktree(commit):
    want = _git("rev-parse", commit)
    if BEFORE_ROOT.exists():
        have = _git("rev-parse", "HEAD", cwd=BEFORE_ROOT)
        if have != want:
            raise SystemExit(f"{BEFORE_ROOT} is at {have}, not {want}; remove it first")
    else:
        _git("worktree", "add", "--detach", str(BEFORE_ROOT), commit)
    return want


def run_child(tree, root, other, sizes, repeats, cheap_factor):
    env = dict(os.environ, PYTHONPATH=str(root), **dict.fromkeys(THREAD_VARS, "1"))
    env.pop("PYTHONHOME", None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", tree, "--root", str(root),
           "--other", str(other), "--sizes", ",".join(map(str, sizes)),
           "--repeats", str(repeats), "--cheap-factor", str(cheap_factor),
           "--calls", ",".join(CALLS)]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=root)
    if out.returncode:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"child {tree} failed ({out.returncode})")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["wall_s"] = time.perf_counter() - t0
    return res


def quartiles(xs):
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return statistics.median(xs), q[0], q[2]


def bootstrap_ratio(a, b, n=4000, seed=1):
    """95 % percentile-bootstrap interval of median(b) / median(a), samples resampled
    within each tree."""
    rng = random.Random(seed)
    rs = sorted(statistics.median(rng.choices(b, k=len(b)))
                / statistics.median(rng.choices(a, k=len(a))) for _ in range(n))
    return rs[int(0.025 * n)], rs[int(0.975 * n) - 1]


def main(argv=None):
    global CALLS
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", choices=("before", "after"))
    ap.add_argument("--root")
    ap.add_argument("--other")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5, help="repeats per child and call")
    ap.add_argument("--cheap-factor", type=int, default=3,
                    help=f"repeats multiplier for calls under {CHEAP_S} s")
    ap.add_argument("--sizes", default="10000,100000")
    ap.add_argument("--commit", default=BEFORE_COMMIT)
    ap.add_argument("--keep-worktree", action="store_true")
    ap.add_argument("--out", default=str(AFTER_ROOT / "results"))
    ap.add_argument("--calls", default=",".join(CALLS),
                    help=f"comma-separated, of {', '.join(CALL_TEXT)}")
    a = ap.parse_args(argv)
    CALLS = tuple(a.calls.split(","))
    if not CALLS or any(k not in CALL_TEXT for k in CALLS):
        ap.error(f"--calls: each of {', '.join(CALL_TEXT)}")
    sizes = [int(float(s)) for s in a.sizes.split(",")]
    if a.child:
        return child(a.child, a.root, a.other, sizes, a.repeats, a.cheap_factor)

    t_all = time.perf_counter()
    before_sha = ensure_worktree(a.commit)
    after_head = _git("rev-parse", "HEAD")
    dirty = _git("status", "--porcelain", "--", "idbench", "methods", "pyproject.toml")
    roots = {"before": BEFORE_ROOT.resolve(), "after": AFTER_ROOT}
    runs = []
    try:
        for r in range(a.rounds):
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            for tree in order:
                other = roots["after" if tree == "before" else "before"]
                res = run_child(tree, roots[tree], other, sizes, a.repeats, a.cheap_factor)
                res["round"] = r
                runs.append(res)
                print(f"round {r + 1}/{a.rounds} {tree:6s} {res['wall_s']:5.1f} s: " + ", ".join(
                    f"{k} N={N} {1e3 * statistics.median(res['samples'][k][str(N)]):.2f} ms"
                    for k in CALLS for N in sizes), flush=True)
    finally:
        if not a.keep_worktree:
            _git("worktree", "remove", "--force", str(BEFORE_ROOT))
    total_s = time.perf_counter() - t_all
    end_head = _git("rev-parse", "HEAD")

    pooled = {(t, k, N): [] for t in roots for k in CALLS for N in sizes}
    per_round = {(k, N): [] for k in CALLS for N in sizes}
    for res in runs:
        for k in CALLS:
            for N in sizes:
                pooled[(res["tree"], k, N)] += res["samples"][k][str(N)]
    for r in range(a.rounds):
        pair = {res["tree"]: res for res in runs if res["round"] == r}
        for k in CALLS:
            for N in sizes:
                m = {t: statistics.median(pair[t]["samples"][k][str(N)]) for t in pair}
                per_round[(k, N)].append(m["after"] / m["before"])

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["tree,call,N,median_ms,q25_ms,q75_ms,runs"]
    for (t, k, N), xs in pooled.items():
        med, q25, q75 = quartiles(xs)
        lines.append(f"{t},{k},{N},{1e3 * med:.4f},{1e3 * q25:.4f},{1e3 * q75:.4f},{len(xs)}")
    (out / "engine_before_after.csv").write_text("\n".join(lines) + "\n")

    first = {t: next(res for res in runs if res["tree"] == t) for t in roots}
    table = ["| call | N | before ms (q25–q75) | after ms (q25–q75) | after/before | "
             "95 % CI | per-round ratios | samples | within 5 % |",
             "|---|---|---|---|---|---|---|---|---|"]
    verdicts = []
    for k in CALLS:
        for N in sizes:
            b, af = pooled[("before", k, N)], pooled[("after", k, N)]
            (mb, b25, b75), (ma, a25, a75) = quartiles(b), quartiles(af)
            ratio = ma / mb
            lo, hi = bootstrap_ratio(b, af)
            pr = per_round[(k, N)]
            if ratio <= 1.05:
                ok = "yes" if hi <= 1.05 else "yes (CI reaches above 1.05)"
                if ratio < 0.95:
                    ok = f"yes, {100 * (1 - ratio):.0f} % faster"
            else:
                ok = "**no**" if lo > 1.05 else "**no** (CI reaches below 1.05)"
            verdicts.append(ratio <= 1.05)
            table.append(f"| {CALL_TEXT[k]} | {N:,} | {1e3 * mb:.2f} ({1e3 * b25:.2f}–"
                         f"{1e3 * b75:.2f}) | {1e3 * ma:.2f} ({1e3 * a25:.2f}–{1e3 * a75:.2f}) "
                         f"| **{ratio:.3f}** | {lo:.3f}–{hi:.3f} | {min(pr):.3f}–{max(pr):.3f} "
                         f"| {len(b)} / {len(af)} | {ok} |")
    ratio_lines = []
    for num, den in RATIOS:
        if num not in CALLS or den not in CALLS:
            continue
        ratio_lines += ["", f"**{CALL_TEXT[num]} / {CALL_TEXT[den]}**, same tree, same run "
                        "(median over all its children; range of the per-child ratios of "
                        "medians):", "", "| tree | N | ratio | per-child |", "|---|---|---|---|"]
        for t in roots:
            for N in sizes:
                r = (statistics.median(pooled[(t, num, N)])
                     / statistics.median(pooled[(t, den, N)]))
                pc = [statistics.median(res["samples"][num][str(N)])
                      / statistics.median(res["samples"][den][str(N)])
                      for res in runs if res["tree"] == t]
                ratio_lines.append(f"| {t.upper()} | {N:,} | **{r:.2f}×** | "
                                   f"{min(pc):.2f}–{max(pc):.2f} |")
    same = []
    for k in CALLS:
        for N in sizes:
            cb, ca = first["before"]["checks"][k][str(N)], first["after"]["checks"][k][str(N)]
            same.append(f"{k}, N = {N:,}: J {cb['J']:.10g} / {ca['J']:.10g}, |∇J| "
                        f"{cb['grad_norm']:.10g} / {ca['grad_norm']:.10g}")
    # sources: did a tree change between its children (AFTER is edited concurrently)?
    src_notes = []
    for t in roots:
        hs = [res["file_hashes"] for res in runs if res["tree"] == t]
        loaded = set().union(*(res["loaded"] for res in runs if res["tree"] == t))
        changed = sorted(f for f in set().union(*hs) if len({h.get(f) for h in hs}) > 1)
        tag = sorted({res["source_hash"] for res in runs if res["tree"] == t})
        if not changed:
            src_notes.append(f"{t.upper()} sources unchanged during the run (hash {tag[0]})")
        else:
            used = [f for f in changed if f in loaded]
            src_notes.append(
                f"{t.upper()} sources **changed during the run** ({len(tag)} versions): "
                + ", ".join(f"`{f}`" + (" (loaded by the timed code)" if f in loaded else
                                        " (not loaded)") for f in changed)
                + ("" if used else " — none of them is imported by the timed code"))
    pool_notes = []
    for t in roots:
        kept = sum(v["kept"] for res in runs if res["tree"] == t for v in res["pool"].values())
        repl = sum(v["replaced"] for res in runs if res["tree"] == t
                   for v in res["pool"].values())
        pool_notes.append(f"{t.upper()}: {repl} of {kept} kept arrays replaced")
    blas = first["after"]["blas"]
    blas_text = ", ".join(f"{d['internal_api']} {d['version']} ({d['num_threads']} thread)"
                          for d in blas)
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    ml_note = (" (AFTER's filter-error-ml has a `gradient` option, default `adjoint`; "
               "`sensitivity` is the paper's p + 1 filter passes, what BEFORE runs)"
               if "gradient" in first["after"]["ml_options"] else "")
    md = ["# Engine speed before and after the refactoring", "",
          "Process CPU time per call, BO-105 (n = 12, m = 11, nu = 5, p = 58) at θ0: "
          "medians (first–third quartile) over all children of a tree; "
          f"{a.rounds} rounds × {a.repeats} repeats per child ({a.cheap_factor}× the repeats "
          f"for calls under {CHEAP_S} s).", ""] + table + ratio_lines + ["",
          "**Requirement (engine speed within 5 %)**: "
          + ("met for every call and size" if all(verdicts) else "**not met** for every call")
          + " (median after/before ≤ 1.05; “CI reaches above 1.05” means this run cannot "
          "exclude a slowdown beyond 5 % for that row).", "",
          "## How it was measured", "",
          f"BEFORE = commit {before_sha[:7]} ({before_sha}, the session's start), a git "
          f"worktree at {BEFORE_ROOT}; AFTER = the working tree {AFTER_ROOT} at HEAD "
          f"{after_head[:7]} ({after_head})"
          + (" plus its uncommitted changes (`git status` at the start: "
             + "; ".join(" ".join(x.split()) for x in dirty.splitlines()) + ")"
             if dirty else "")
          + (f"; HEAD moved to {end_head[:7]} during the run" if end_head != after_head
             else "") + ". "
          f"`.venv/bin/python tools/engine_before_after.py` ran {2 * a.rounds} child "
          "processes of itself, BEFORE and AFTER alternating (the order flipped every round), "
          "each with PYTHONPATH set to its tree only, the venv's editable-install finder "
          "removed and, in BEFORE, the installed `idbench.methods` entry points ignored (they "
          "name AFTER's modules); each child checked that idbench, perf, smoothing_id and "
          "filter_error_ml came from its tree, every idbench.* module from its idbench/, and "
          "nothing from the other tree's idbench/ or methods/ (BEFORE: "
          f"`{first['before']['files']['smoothing_id']}`, AFTER: "
          f"`{first['after']['smoothing_id_module']}` = "
          f"`{first['after']['files']['smoothing_id']}`). "
          f"OMP_NUM_THREADS = OPENBLAS_NUM_THREADS = MKL_NUM_THREADS = 1 and a threadpoolctl "
          "limit of 1. Each child built `perf.bo105_model(58)` and `perf.long_record(N)` "
          f"(seed 7), compiled on a {WARMUP_N}-sample record, then per N made one Problem per "
          "call, reused for all its calls (BEFORE: the global refcount buffer pool; AFTER: "
          "the Problem's workspace), one untimed call each, then the timed repeats with the "
          "calls in rotating order, `gc.collect()` before each, `time.process_time` "
          "around each. Calls: `smoothing_id.cost_and_gradient(problem, θ0, steady=True)` "
          "and `steady=False`; `get_method('filter-error-ml').evaluate(problem, θ0, options)` "
          f"with {first['before']['ml_options']} in BEFORE and "
          f"{first['after']['ml_options']} in AFTER{ml_note}. "
          f"Machine: `nproc` = {nproc} (shared; other jobs were running), "
          f"{platform.machine()}, Python {platform.python_version()}, numpy "
          f"{first['after']['numpy']}, numba {first['after']['numba']}, BLAS {blas_text}. "
          "95 % CI: percentile bootstrap of the ratio of medians (samples resampled within "
          "each tree); per-round ratios: after/before of the two children of one round. "
          f"Whole run {total_s / 60:.1f} min.", "",
          "Checks:", "",
          "- " + "; ".join(src_notes) + ".",
          "- Arrays kept between calls replaced during the timed repeats (the pool / "
          "workspaces were reused, not reallocated): " + "; ".join(pool_notes) + ".",
          "- Same values in both trees (J and |∇J|, before / after):", ""]
    md += [f"  - {x}" for x in same]
    md += ["", "Re-run (from the repository root; creates /tmp/engine_before and removes it "
           "at the end): `.venv/bin/python tools/engine_before_after.py`", ""]
    (out / "engine_before_after.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
