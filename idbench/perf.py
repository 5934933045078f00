"""Speed studies.

* ``scaling.csv``: CPU per cost-and-gradient evaluation vs the number of parameters p and
  the record length N on the 12-state BO-105 model (:func:`scaling`);
* ``perf.csv``, ``perf.png``, ``perf.md`` (``idbench bench perf``, :func:`run_perf`): time
  per cost + gradient vs N (1e3 … 1e6) of smoothing-id (exact and steady state),
  filter-error-ml, the augmented smoother and the peers statsmodels (one loglike; its score
  by finite differences, p + 1 loglikes) and filterpy (batch_filter + rts_smoother), on the
  scalar model (n = 1) and on BO-105 (n = 12, m = 11, nu = 5, p = 58); each row with its
  flop count (:func:`flops`), the floor that count implies at the machine's single-core
  peak (one large single-threaded DGEMM, :func:`peak_flops`) and the fraction of that peak
  reached; the steady smoother's peak memory measured in a child process
  (:func:`peak_memory`); with JAX installed (``idbench[jax]``) the peer rows jax-ml-exact,
  jax-ml-steady, jax-jstar-steady on BO-105 (:mod:`idbench.jax_peer`: value_and_grad of the
  same costs, checked against idbench's rows; compile seconds and XLA's buffer estimate in
  the columns compile_s, temp_mb, compilation excluded from ``seconds``).

Timing protocol of :mod:`idbench.timing` (as the campaigns): process CPU, BLAS pinned to
one thread, compiled first (a warm-up on a short record), then at each record length one
untimed call of every implementation timed more than once there (its record-length work
arrays touched: the first call at a new N pays their page faults, which a fit's later
evaluations do not; measured at N = 1e5 on BO-105: 1377 minor faults and 0.16 s of system
time in the exact smoothing pass's first call, 266 and < 0.03 s in the next ones), repeats
interleaved across implementations, medians.
Implementations too slow for a size (the single-call time predicted from the last measured
size, linear in N, above the budget: 20 s, 5 s for the peers statsmodels and filterpy, whose
per-sample loops are linear in N) are extrapolated linearly from that size and marked
``extrapolated`` in perf.csv (hollow markers, dashed lines in perf.png).
"""
from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from . import jax_peer, timing
from .data import Dataset, Maneuver, make_maneuver
from .io import atomic_write, save_figure, write_table
from .method import get_method
from .model import model_from_dict
from .problem import Problem
from .simulate import find_scenario, fix_parameters

BO105 = "bo105-3211"
SCALAR = "scalar-doublet"
PERF_COLUMNS = ["implementation", "n", "m", "nu", "p", "N", "seconds", "peak_mb", "flops",
                "fraction_of_peak", "extrapolated", "floor_s", "q25_s", "q75_s", "repeats",
                "baseline_mb", "model", "compile_s", "temp_mb"]
SCALING_COLUMNS = ["study", "method", "n", "p", "N", "seconds", "q25_s", "q75_s", "repeats"]
IMPLEMENTATIONS = ("smoothing-id", "smoothing-id-steady", "filter-error-ml",
                   "filter-error-ml-exact", "filter-error-ml-adjoint",
                   "filter-error-ml-adjoint-exact",
                   "smoothing-ml-steady", "smoothing-ml", "smoothing-ml-steady-p2",
                   "smoothing-ml-steady-noise", "augmented-smoother",
                   "statsmodels-loglike", "statsmodels-score", "filterpy-filter-smoother")
P_STUDY = ("smoothing-ml-steady-p2", "smoothing-ml-steady-noise")   # BO-105 only
PEERS = ("statsmodels-loglike", "statsmodels-score", "filterpy-filter-smoother")
PEER_BUDGET = 5.0          # s, longest single peer call measured (make bench's time)
JAX_IMPLEMENTATIONS = jax_peer.LABELS   # BO-105 only, when JAX is installed (jax_peer)
JAX_MEMORY_LIMIT = 4e9     # B: a JAX row whose XLA buffers would exceed this is extrapolated
JAX_MIN_N = 100000         # JAX rows from this N on: XLA compiles per record length (~25 s
                           # for the three rows), and its goals concern N ≥ 1e5
JAX_MIN_N_QUICK = 10000    # --quick (N = 1e4 only) still shows them
JAX_UNTIMED_MAX_N = 100000  # the first JAX size is compiled without a prediction up to this N
SIZES = (1000, 10000, 100000, 1000000)
QUICK_SIZES = (10000,)
MEMORY_SIZES = SIZES           # steady smoother, BO-105, each in its own child process
QUICK_MEMORY_SIZES = (10000,)
WARMUP_N = 200
PEAK_N, PEAK_N_QUICK = 2000, 1200   # DGEMM size of the peak measurement


def bo105_model(p=None, variant=None):
    """The BO-105 identification model (of ``variant``, e.g. "noise-estimated": 58 + 11
    noise variances); with ``p`` only the first p parameters stay free (the others fixed
    at their start values)."""
    sc = find_scenario(BO105)
    doc = sc.settings(variant) if variant else sc.doc
    if p is not None and p < len(doc["parameters"]):
        doc = fix_parameters(doc, list(doc["parameters"])[:p])
    return sc, model_from_dict({k: v for k, v in doc.items()
                                if k not in ("simulation", "variants", "bench")}, sc.path)


def long_record(N, seed=7):
    """N samples of the BO-105 truth flown by a pilot model: random steps (4 % amplitude,
    0.5 s holds) on the four controls around a stabilizing state feedback u = steps − K x
    (discrete LQR on the controls, state weight 0.1·I, control weight I: the open-loop
    model has an unstable mode, |λ| = 1.0024 per sample, which would make long records
    diverge), the constant bias input and the scenario's noise; seeded. The recorded
    inputs are the pilot's u (identification treats them as known, as for flight data)."""
    from scipy.linalg import solve_discrete_are
    sc = find_scenario(BO105)
    truth = sc.truth
    s = truth.system(truth.theta_true)
    B = s.Gamma_u[:, :4]
    P = solve_discrete_are(s.Phi, B, 0.1 * np.eye(truth.n), np.eye(4))
    K = np.linalg.solve(np.eye(4) + B.T @ P @ B, B.T @ P @ s.Phi)
    rng = np.random.default_rng(seed)
    steps = _steps(rng, N, 4, 4.0)
    return _simulate(s, K, steps, rng, f"random{N}")


def scalar_record(N, seed=7):
    """N samples of the scalar truth (docs/methods.md: a = 0.9, h = 0.5, q = 0.01, r = 0.1) driven
    by random ±1 steps held 10 samples, from x_0 = 0; seeded."""
    sc = find_scenario(SCALAR)
    truth = sc.truth
    s = truth.system(truth.theta_true)
    rng = np.random.default_rng(seed)
    return _simulate(s, np.zeros((1, truth.n)), _steps(rng, N, 1, 1.0), rng, f"scalar{N}")


def _steps(rng, N, channels, amplitude):
    holds = -(-N // 10)
    return np.repeat(rng.choice([-amplitude, amplitude], size=(holds, channels)), 10,
                     axis=0)[:N]


def _simulate(s, K, steps, rng, name):
    N = steps.shape[0]
    w = rng.standard_normal((N, s.Q.shape[0])) @ np.linalg.cholesky(s.Q).T
    v = rng.standard_normal((N, s.R.shape[0])) @ np.linalg.cholesky(s.R).T
    u = np.empty((N, s.Gamma_u.shape[1]))
    z = np.empty((N, s.H.shape[0]))
    _closed_loop(s.Phi, s.Gamma_u, s.Gamma_w, s.H, s.D, K, steps, w, v, u, z)
    return make_maneuver(u, z, name=name)


@njit(cache=True)
def _closed_loop(Phi, Gu, Gw, H, D, K, steps, w, v, u, z):
    """x_{k+1} = Φx_k + Γu u_k + Γw w_k, z_k = Hx_k + Du_k + v_k from x_0 = 0, with
    u_k = [steps_k − K x_k, 1, …, 1] (feedback on the first inputs, constants after)."""
    N, n = steps.shape[0], Phi.shape[0]
    nc = steps.shape[1]
    x = np.zeros(n)
    xn = np.zeros(n)
    for k in range(N):
        for c in range(u.shape[1]):
            u[k, c] = 1.0
        for c in range(nc):
            s = steps[k, c]
            for j in range(n):
                s -= K[c, j] * x[j]
            u[k, c] = s
        for i in range(H.shape[0]):
            s = v[k, i]
            for j in range(n):
                s += H[i, j] * x[j]
            for c in range(u.shape[1]):
                s += D[i, c] * u[k, c]
            z[k, i] = s
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * x[j]
            for c in range(u.shape[1]):
                s += Gu[i, c] * u[k, c]
            for a in range(Gw.shape[1]):
                s += Gw[i, a] * w[k, a]
            xn[i] = s
        x[:] = xn


time_evaluations = timing.time_evaluations   # {label: (method, problem, θ, opts)} → quartiles


# -- the machine's limit ---------------------------------------------------------------

def peak_flops(n=2000, repeats=5):
    """Single-core peak estimate: the best of ``repeats`` single-threaded DGEMMs of two
    n × n matrices (2n³ flops each; BLAS pinned to one thread), in flop/s. Wall clock:
    the one measurement here that is not process CPU (a DGEMM is all CPU)."""
    rng = np.random.default_rng(0)
    A, B = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    C = np.empty((n, n))
    best = math.inf
    with timing.one_thread():
        np.matmul(A, B, out=C)
        for _ in range(repeats):
            t0 = time.perf_counter()
            np.matmul(A, B, out=C)
            best = min(best, time.perf_counter() - t0)
    return 2.0 * n ** 3 / best


# -- flop counts (leading terms of what each implementation computes) --------------------

def _smoother_exact_backward(n, m, nu, q):
    """One exact backward step (kernels._exact_downdate plus the measurement increment)."""
    return (4 * n ** 3 + 4 * n * n * q + 4 * n * q * q + q ** 3 / 3 + 5 * n * n + 4 * n * q
            + 2 * n * nu + 2 * m * nu + 2 * n * m)


def flops(impl, d, N, exact_steps=None):
    """Flops of one call of ``impl`` on N samples, dimensions d = {n, m, nu, q, p}
    (a multiply-add counts 2; leading terms; the per-sample formulas, kernels' notation):

    smoothing-id-steady (E exact steps, the rest frozen; kernels module doc):
        (N−E)(2n² + 2nm + 2n·nu) + E·B_exact                       backward_filter
      + N(2nu(n+m) + 2n(m+n) + c_r + 2m) + (N−E)·4n² + E(2n² + 2n·nu + 4nq)  forward_states
      + N(2nq + 2(n+m)(n+nu+q)) + E(2n² + 2nm)                     multipliers_gradient
        with B_exact = 4n³ + 4n²q + 4nq² + q³/3 + 5n² + 4nq + 2n·nu + 2m·nu + 2nm and
        c_r = m (diagonal R) or 2m²;
    smoothing-id: the same with E = N;
    filter-error-ml (steady, analytic, p + 1 passes):
        N(2mn + 2m·nu + 2nm + 2n² + 2n·nu + 2m²) + pN(8nm + 2m·nu + 4n² + 2n·nu + 2m)
      + 30n³(p + 2)                                                (DARE, p Lyapunov solves)
    filter-error-ml-exact (time varying, analytic: all p sensitivities in one recursion,
      filtering.tv_sensitivities; the nominal filter twice, the cost's pass and beside them):
        2·KF + pN(6n³ + 12n² + 4nm + 2nu(n + m) + 2m)               (∂P: A_f∂PA_fᵀ + C + Cᵀ)
      with KF = statsmodels-loglike's count; the products with ∂H are left out (the kernel
      skips its structural zeros), so this is a lower bound of what it computes
    augmented-smoother (one linearize-and-smooth pass, a = n + p states, n inputs):
        N(B_exact(a, m, n, q) + 2a² + 2an + 4aq + 2ma + 2m² + 2a² + 2am + 2am² + 2a²m
          + 2pn(n + nu + q) + 2pm(n + nu))
    statsmodels-loglike (conventional Kalman filter, Cholesky of F_t):
        N(4n³ + 6n²m + 4nm² + m³/3 + 2n² + 4nm + 2n·nu + 2m·nu)
    statsmodels-score: (p + 1) × statsmodels-loglike
    filterpy-filter-smoother (batch_filter, Joseph form, explicit inverses; rts_smoother):
        N(8n³ + 8n²m + 6nm² + 2m³ + 2n² + 2n·nu + 4nm) + N(12n³ + 4n²)
    """
    n, m, nu, q, p = d["n"], d["m"], d["nu"], d["q"], d["p"]
    cr = m if d.get("diagonal_R", True) else 2 * m * m
    B = _smoother_exact_backward(n, m, nu, q)
    if impl in ("smoothing-id", "smoothing-id-steady"):
        E = N if impl == "smoothing-id" or exact_steps is None else min(exact_steps, N)
        fwd_exact = 2 * n * n + 2 * n * nu + 4 * n * q
        return float((N - E) * (2 * n * n + 2 * n * m + 2 * n * nu) + E * B
                     + N * (2 * nu * (n + m) + 2 * n * (m + n) + cr + 2 * m)
                     + (N - E) * 4 * n * n + E * fwd_exact
                     + N * (2 * n * q + 2 * (n + m) * (n + nu + q)) + E * (2 * n * n + 2 * n * m))
    if impl == "filter-error-ml":
        return float(N * (2 * m * n + 2 * m * nu + 2 * n * m + 2 * n * n + 2 * n * nu + 2 * m * m)
                     + p * N * (8 * n * m + 2 * m * nu + 4 * n * n + 2 * n * nu + 2 * m)
                     + 30 * n ** 3 * (p + 2))
    kf = N * (4 * n ** 3 + 6 * n * n * m + 4 * n * m * m + m ** 3 / 3 + 2 * n * n + 4 * n * m
              + 2 * n * nu + 2 * m * nu)
    if impl == "filter-error-ml-exact":
        return float(2 * kf + p * N * (6 * n ** 3 + 12 * n * n + 4 * n * m
                                       + 2 * nu * (n + m) + 2 * m))
    if impl == "augmented-smoother":
        a = n + p
        return float(N * (_smoother_exact_backward(a, m, n, q) + 4 * a * a + 2 * a * n
                          + 4 * a * q + 4 * m * a + 2 * m * m + 2 * a * m * m + 2 * a * a * m
                          + 2 * p * n * (n + nu + q) + 2 * p * m * (n + nu)))
    if impl == "statsmodels-loglike":
        return float(kf)
    if impl == "statsmodels-score":
        return float((p + 1) * kf)
    if impl == "filterpy-filter-smoother":
        return float(N * (8 * n ** 3 + 8 * n * n * m + 6 * n * m * m + 2 * m ** 3 + 2 * n * n
                          + 2 * n * nu + 4 * n * m) + N * (12 * n ** 3 + 4 * n * n))
    return math.nan     # no flop model (the adjoint and likelihood rows): no fraction of peak


# -- workloads -------------------------------------------------------------------------

def _workloads():
    """(label, model, record(N)) for the two models of the study."""
    _, bo = bo105_model(58)
    scalar = find_scenario(SCALAR).model("correct-q")
    # smoothing-ml's cost does not grow with p: the same record with 2 and with 58 + 11
    # parameters (the noise-estimated variant's measurement-noise variances)
    p_study = dict(zip(P_STUDY, (bo105_model(2)[1],
                                 bo105_model(variant="noise-estimated")[1])))
    return [("bo105", bo, long_record, p_study), ("scalar", scalar, scalar_record, {})]


def _dims(model):
    s = model.system(model.theta0)
    return {"n": model.n, "m": s.H.shape[0], "nu": s.Gamma_u.shape[1],
            "q": s.Gamma_w.shape[1], "p": model.p,
            "diagonal_R": not np.any(s.R - np.diag(np.diag(s.R)))}


def filterpy_filter_smoother(system, man, x0, P0, jitter=0.0):
    """filterpy's KalmanFilter.batch_filter (measurement update first, as idbench's filters;
    B·u as its input, z − Du as its data) and rts_smoother; returns (filtered means,
    smoothed means). ``jitter``·I is added to ΓwQΓwᵀ (rts_smoother inverts P_pred, singular
    when Γw does not reach every state). filterpy's rts_smoother ignores B·u."""
    from filterpy.kalman import KalmanFilter
    s = system
    n, m, nu = s.Phi.shape[0], s.H.shape[0], s.Gamma_u.shape[1]
    kf = KalmanFilter(dim_x=n, dim_z=m, dim_u=nu)
    kf.x, kf.P = np.array(x0, dtype=float), np.array(P0, dtype=float)
    kf.F, kf.H, kf.R = s.Phi, s.H, s.R
    kf.B = s.Gamma_u if nu else None
    kf.Q = s.Gamma_w @ s.Q @ s.Gamma_w.T + jitter * np.eye(n)
    mu, cov, _, _ = kf.batch_filter(man.z - man.u @ s.D.T, us=man.u if nu else None,
                                    update_first=True)
    xs, _, _, _ = kf.rts_smoother(mu, cov)
    return mu, xs


def _filterpy_call(model, man):
    """The filterpy peer at θ_0 (1e-9·I added to ΓwQΓwᵀ when it is singular)."""
    import filterpy.kalman  # noqa: F401  (ImportError: no filterpy rows)
    s = model.system(model.theta0)
    GQG = s.Gamma_w @ s.Q @ s.Gamma_w.T
    jitter = 1e-9 if np.linalg.matrix_rank(GQG) < model.n else 0.0
    P0 = model.P0 if model.P0 is not None else np.eye(model.n) * 1e6
    return lambda: filterpy_filter_smoother(s, man, model.x0, P0, jitter)


def _calls(model, man, others=None):
    """{implementation: zero-argument callable} for one record; ``others``
    {implementation: model}: smoothing-ml steady on other models of the same record."""
    data = Dataset.of([man])
    si, ml, aug = (get_method(k) for k in ("smoothing-id", "filter-error-ml",
                                           "augmented-smoother"))
    theta = model.theta0

    def method_call(method, opts, mdl=model):
        problem, opts = Problem(mdl, data), method.parse_options(opts)
        return lambda: method.evaluate(problem, mdl.theta0, opts)
    calls = {"smoothing-id": method_call(si, {"steady_state": "false"}),
             "smoothing-id-steady": method_call(si, {"steady_state": "true"}),
             "filter-error-ml": method_call(ml, {"steady_state": "true",
                                                 "sensitivity": "analytic",
                                                 "gradient": "sensitivity"}),
             "filter-error-ml-exact": method_call(ml, {"steady_state": "false",
                                                       "sensitivity": "analytic",
                                                       "gradient": "sensitivity"}),
             "filter-error-ml-adjoint": method_call(ml, {"steady_state": "true",
                                                         "gradient": "adjoint"}),
             "filter-error-ml-adjoint-exact": method_call(ml, {"steady_state": "false",
                                                               "gradient": "adjoint"}),
             "smoothing-ml-steady": method_call(get_method("smoothing-ml"),
                                                {"steady_state": "true"}),
             "smoothing-ml": method_call(get_method("smoothing-ml"),
                                         {"steady_state": "false"}),
             "augmented-smoother": method_call(aug, {})}
    for impl, mdl in (others or {}).items():
        calls[impl] = method_call(get_method("smoothing-ml"), {"steady_state": "true"}, mdl)
    try:
        sm = get_method("statsmodels-ml")
        mod = sm.models(Problem(model, data))[0]
        calls["statsmodels-loglike"] = lambda: mod.loglike(theta)
        calls["statsmodels-score"] = lambda: mod.score(theta, approx_complex_step=False)
    except Exception:  # statsmodels missing: leave its rows out
        pass
    try:
        calls["filterpy-filter-smoother"] = _filterpy_call(model, man)
    except ImportError:
        pass
    return calls


def time_calls(calls, counts):
    """CPU seconds of ``counts[k]`` calls of each zero-argument ``calls[k]``, interleaved
    (the order rotates each round), BLAS pinned to one thread (:mod:`idbench.timing`),
    after one untimed call of each ``k`` with ``counts[k] > 1`` (first touch of its work
    arrays; a call timed once is long enough for that to be a small part)."""
    jobs = {k: (calls[k], ()) for k in counts}
    with timing.one_thread():
        timing.warm_up({k: job for k, job in jobs.items() if counts[k] > 1})
        return timing.interleaved(jobs, counts)


def _jax_calls(model, man, calls, budget):
    """The JAX peer on one record (jax_peer): {label: call, or None where not run},
    {label: (compile CPU s, XLA temporary MB)} and {label: CPU s of its first compiled call
    here} (the prediction of its repeats; the sample of a label timed once). ``budget``
    {label: True where its predicted time is within the budget}: only those are compiled;
    a compiled one whose buffers exceed JAX_MEMORY_LIMIT is not run. The matrices are
    checked equal to idbench's (1e-10), and each run label's cost and gradient to those of
    its idbench row (jax_peer.REFERENCE, 1e-8 relative): AssertionError otherwise."""
    peer = jax_peer.Peer(model, man)
    peer.check_system()
    out, info, first = {}, {}, {}
    with timing.one_thread():
        for k in peer.labels:
            out[k] = None
            if not budget.get(k):
                continue
            seconds = peer.compile(k)
            info[k] = (seconds, peer.memory[k] / 2 ** 20)
            if not peer.memory[k] <= JAX_MEMORY_LIMIT:
                continue
            J, g = calls[jax_peer.REFERENCE[k]]()
            peer.check(k, J, g)
            out[k] = lambda k=k: peer.call(k)
            first[k] = timing.cpu_seconds(out[k])
    return out, info, first


def _exact_steps(model, man):
    from .smoother import backward_pass, pattern_matrices
    s = model.system(model.theta0)
    pat, masks = man.patterns
    W, L, _ = pattern_matrices(s.H, s.R, masks)
    full = np.flatnonzero(masks.all(axis=1))
    bp = backward_pass(s.Phi[None], s.Gamma_u, s.Gamma_w, s.Q, W, L, pat,
                       int(full[0]) if full.size else -2, s.D, man.u, man.z, steady=True)
    return bp.exact_steps


# -- peak memory in a child process --------------------------------------------------------

def _status_mb(key):
    """VmRSS (current) or VmHWM (peak) of this process in MB from /proc/self/status; None
    where /proc is not available."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _peak_rss_mb():
    """Peak RSS of this process. Linux merges the high-water mark of the image a process
    exec'd from (here the parent, through vfork/exec) into ru_maxrss, so ru_maxrss of a child
    started from a large parent reports at least the parent's size; VmHWM is the peak of the
    child's own address space. ru_maxrss where /proc is missing (then an upper bound)."""
    hwm = _status_mb("VmHWM")
    return hwm if hwm is not None else (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


def _memory_child(path):
    """Run in a fresh interpreter: one smoothing-id-steady evaluate (cost + gradient, BO-105,
    p = 58) on the record saved at ``path``; prints the RSS before it and ru_maxrss."""
    d = np.load(path)
    man = Maneuver(d["u"], d["z"], d["mask"], "memory")
    _, model = bo105_model(58)
    si = get_method("smoothing-id")
    opts = si.parse_options({"steady_state": "true"})
    small = Maneuver(d["u"][:WARMUP_N].copy(), d["z"][:WARMUP_N].copy(),
                     d["mask"][:WARMUP_N].copy(), "warm-up")
    si.evaluate(Problem(model, Dataset.of([small])), model.theta0, opts)
    base = _status_mb("VmRSS") or _peak_rss_mb()
    J, _ = si.evaluate(Problem(model, Dataset.of([man])), model.theta0, opts)
    print(json.dumps({"peak_mb": _peak_rss_mb(), "baseline_mb": base, "cost": J}))


def peak_memory(N, seed=7):
    """(peak RSS MB, RSS before the call MB) of a child process that loads the BO-105 record
    of N samples and runs one smoothing-id-steady cost + gradient: the child's own peak
    (:func:`_peak_rss_mb`: VmHWM, the ru_maxrss of its address space), which holds the
    interpreter, the libraries, the data and the smoother."""
    man = long_record(N, seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "record.npz")
        np.savez(path, u=man.u, z=man.z, mask=man.mask)
        del man
        code = "import sys; from idbench.perf import _memory_child; _memory_child(sys.argv[1])"
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        out = subprocess.run([sys.executable, "-c", code, path], capture_output=True,
                             text=True, check=True, env=env)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return res["peak_mb"], res["baseline_mb"]


# -- the study -------------------------------------------------------------------------------

def perf_rows(sizes=SIZES, memory_sizes=MEMORY_SIZES, quick=False, peak=None,
              budget=None, progress=True):
    """perf.csv rows (PERF_COLUMNS order) and the peak flop/s used for them."""
    peak = peak or peak_flops(PEAK_N_QUICK if quick else PEAK_N)
    single = budget or (10.0 if quick else 20.0)    # s, longest single call measured
    total = 1.5 if quick else 3.0                    # s, per implementation and size
    R = 3 if quick else 9            # repeats at most: medians of 40-ms calls need 9
    rows = []
    for label, model, record, others in _workloads():
        d = _dims(model)
        warm = _calls(model, record(WARMUP_N), others)
        pred = {}
        with timing.one_thread():
            timing.warm_up({k: (f, ()) for k, f in warm.items()})
            for k, f in warm.items():
                pred[k] = timing.cpu_seconds(f) / WARMUP_N   # s per sample
        use_jax = label == "bo105" and jax_peer.available()
        last = {}
        for N in sizes:
            man = record(N)
            calls = _calls(model, man, others)
            jax_info, first = {}, {}
            jax_from = JAX_MIN_N_QUICK if quick else JAX_MIN_N
            if use_jax and N >= jax_from:        # a label not yet timed: compiled up to
                peer_calls, jax_info, first = _jax_calls(model, man, calls, {   # 1e5
                    k: pred[k] * N <= single if k in pred else N <= JAX_UNTIMED_MAX_N
                    for k in JAX_IMPLEMENTATIONS})
                calls.update(peer_calls)
                pred.update({k: t / N for k, t in first.items()})
            E = _exact_steps(model, man)
            counts = {}
            for k in calls:
                t = pred.get(k, math.inf) * N
                limit = min(single, PEER_BUDGET) if k in PEERS else single
                if t <= limit and calls[k] is not None:
                    counts[k] = max(1, min(R, int(total / max(t, 1e-9))))
            if progress:
                print(f"perf: {label} N = {N}: " + ", ".join(
                    f"{k} ×{c}" for k, c in counts.items()) + "".join(
                    f"; {k} compiled in {c:.1f} s ({mb:.0f} MB)"
                    for k, (c, mb) in jax_info.items()), flush=True)
            reuse = {k: [first[k]] for k in first if counts.get(k) == 1}  # JAX: its first
            samples = time_calls(calls, {k: c for k, c in counts.items() if k not in reuse})
            samples.update(reuse)        # compiled call is the sample of a label timed once
            for k in calls:
                if k not in pred:                # a JAX label never compiled: no row
                    continue
                f = flops(k, d, N, E)
                if samples.get(k):
                    med, q25, q75 = timing.quartiles(samples[k])
                    last[k] = (N, med)
                    pred[k] = med / N
                    extrap, reps = False, len(samples[k])
                else:
                    N0, t0 = last.get(k, (WARMUP_N, pred[k] * WARMUP_N))
                    med, q25, q75 = t0 * N / N0, math.nan, math.nan
                    extrap, reps = True, 0
                rows.append([k, d["n"], d["m"], d["nu"],
                             others[k].p if k in others else d["p"], N, med, math.nan, f,
                             f / (med * peak), extrap, f / peak, q25, q75, reps, math.nan,
                             label, *jax_info.get(k, (math.nan, math.nan))])
            del man, calls
    mem = {}
    for N in memory_sizes:
        if progress:
            print(f"perf: peak memory, smoothing-id-steady, bo105 N = {N}", flush=True)
        mem[N] = peak_memory(N)
    for r in rows:
        if r[0] == "smoothing-id-steady" and r[16] == "bo105" and r[5] in mem:
            r[7], r[15] = mem[r[5]]
    return rows, peak


def run_perf(out, quick=False, sizes=None, memory_sizes=None, budget=None):
    """``idbench bench perf [--quick]``: perf.csv, perf.png and perf.md into ``out``.
    ``--quick``: N = 1e4 only (about a minute at most)."""
    out = Path(out)
    sizes = sizes or (QUICK_SIZES if quick else SIZES)
    memory_sizes = memory_sizes or (QUICK_MEMORY_SIZES if quick else MEMORY_SIZES)
    rows, peak = perf_rows(sizes, memory_sizes, quick=quick, budget=budget)
    write_table(out / "perf.csv", PERF_COLUMNS, rows)
    _figure(out / "perf.png", rows, peak)
    atomic_write(out / "perf.md", summary(rows, peak, PEAK_N_QUICK if quick else PEAK_N))
    return rows


def _figure(path, rows, peak):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = [("bo105", "BO-105: n = 12, m = 11, nu = 5, p = 58"),
              ("scalar", "scalar: n = 1, m = 1, nu = 1, p = 2")]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    colors = dict(zip(IMPLEMENTATIONS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, (label, title) in zip(axes, panels):
        sel = [r for r in rows if r[16] == label]
        for impl in IMPLEMENTATIONS + JAX_IMPLEMENTATIONS:
            pts = sorted((r[5], r[6], r[10]) for r in sel if r[0] == impl)
            if not pts:
                continue
            meas = [(N, t) for N, t, e in pts if not e]
            ext = [(N, t) for N, t, e in pts if e]
            c = colors.get(impl)
            if meas:
                ax.plot(*zip(*meas), "s-." if impl in JAX_IMPLEMENTATIONS else "o-", color=c,
                        label=impl)
            if ext:
                link = ([meas[-1]] if meas else []) + ext
                ax.plot(*zip(*link), "--", color=c, alpha=0.7)
                ax.plot(*zip(*ext), "o", mfc="none", color=c,
                        label=None if meas else f"{impl} (extrapolated)")
        floor = sorted((r[5], r[11]) for r in sel if r[0] == "smoothing-id-steady")
        if floor:
            ax.plot(*zip(*floor), ":", color="k",
                    label=f"smoothing-id-steady flop floor ({peak / 1e9:.0f} GFLOP/s)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("N (samples)")
        ax.set_ylabel("CPU s per cost + gradient (statsmodels-loglike: one loglike)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Time per cost + gradient vs record length (one core; hollow = extrapolated)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, Path(path), dpi=110)


def _pick(rows, impl, label, N):
    for r in rows:
        if r[0] == impl and r[16] == label and r[5] == N:
            return r
    return None


def summary(rows, peak, peak_n=PEAK_N):
    """perf.md: the speed goals against the measured rows (BO-105 at N = 1e5 when
    measured, else the largest N of the run)."""
    Ns = sorted({r[5] for r in rows if r[16] == "bo105"})
    N = 100000 if 100000 in Ns else Ns[-1]
    get = lambda impl, n_=N, label="bo105": _pick(rows, impl, label, n_)
    si, ex = get("smoothing-id-steady"), get("smoothing-id")
    lines = ["# Performance against peers and the machine's limit", "",
             f"Single-core peak (one single-threaded {peak_n}×{peak_n} DGEMM, best of 5): "
             f"**{peak / 1e9:.1f} GFLOP/s**. Times are process CPU seconds per cost + "
             "gradient, BLAS pinned to one thread, medians of interleaved repeats "
             "(perf.csv; `extrapolated` = linear in N from the largest measured N).", "",
             f"## BO-105 (n = 12, m = 11, nu = 5, p = 58) at N = {N:,}", "",
             "| implementation | seconds | extrapolated | flops | floor s | fraction of peak |",
             "|---|---|---|---|---|---|"]
    for impl in IMPLEMENTATIONS + JAX_IMPLEMENTATIONS:
        r = get(impl)
        if r:
            flop = (f"{r[8]:.3g} | {r[11]:.3g} | {100 * r[9]:.2f} %" if math.isfinite(r[8])
                    else "– | – | –")
            lines.append(f"| {impl} | {r[6]:.4g} | {'yes' if r[10] else 'no'} | {flop} |")
    lines += ["", "## Goals", "", "| goal | measured | target | met |", "|---|---|---|---|"]

    def ratio(a, b):
        return b[6] / a[6] if a and b else math.nan

    def fmt(ok):
        return "yes" if ok else "**no**"
    notes = []
    if N != 100000:
        notes.append(f"- N = 1e5 was not measured in this run (quick): the goals are checked "
                     f"at N = {N:,}, where fixed costs weigh more; run `idbench bench perf` "
                     "for the full study.")
    if si:
        t_ms = 1e3 * si[6]
        goal = 40.0 * N / 100000          # the 40 ms at 1e5, scaled to this N
        lines.append(f"| smoothing-id-steady cost + gradient | {t_ms:.2f} ms at N = "
                     f"{N:,} | ≤ 40 ms at N = 1e5 ({goal:.3g} ms here) | {fmt(t_ms <= goal)} |")
        if t_ms > goal:
            notes.append(f"- steady smoothing pass: {t_ms:.2f} ms is {t_ms / goal:.2f}× the goal.")
    sc = get("statsmodels-score")
    r1 = ratio(si, sc)
    tag = "(score extrapolated)" if sc and sc[10] else ""
    lines.append(f"| × faster than statsmodels' score (p + 1 = 59 loglikes) | {r1:.0f}× {tag} "
                 f"| ≥ 300× | {fmt(r1 >= 300)} |")
    if r1 < 300:
        notes.append(f"- statsmodels score: {r1:.0f}× is {300 / r1:.2f}× short of 300×.")
    ll = get("statsmodels-loglike")
    r2 = si[6] / ll[6] if si and ll else math.nan
    lines.append(f"| time / one statsmodels loglike | {r2:.3f} | ≤ 0.15 | {fmt(r2 <= 0.15)} |")
    if r2 > 0.15:
        notes.append(f"- loglike: {r2:.3f} is {r2 / 0.15:.2f}× the 0.15 goal.")
    fp = get("filterpy-filter-smoother")
    r3 = ratio(si, fp)
    tag = "(filterpy extrapolated)" if fp and fp[10] else ""
    lines.append(f"| × faster than filterpy filter + smoother | {r3:.0f}× {tag} | ≥ 100× | "
                 f"{fmt(r3 >= 100)} |")
    if r3 < 100:
        notes.append(f"- filterpy: {r3:.0f}× is {100 / r3:.2f}× short of 100×.")
    frac = si[9] if si else math.nan
    lines.append(f"| fraction of single-core peak (smoothing-id-steady) | {100 * frac:.1f} % | "
                 f"≥ 10 % (aim 20 %) | {fmt(frac >= 0.10)} |")
    if frac < 0.10:
        notes.append(f"- peak fraction: {100 * frac:.1f} % is {0.10 / frac:.2f}× short of 10 %.")
    mem = [r for r in rows if r[0] == "smoothing-id-steady" and r[16] == "bo105"
           and r[7] == r[7]]
    if mem:
        big = max(mem, key=lambda r: r[5])
        lines.append(f"| peak memory, steady smoother, N = {big[5]:,} | {big[7]:.0f} MB "
                     f"(before the call {big[15]:.0f} MB) | ≤ 1024 MB at N = 1e6 | "
                     f"{fmt(big[7] <= 1024)} |")
        if len(mem) > 1:
            a, b = sorted(mem, key=lambda r: r[5])[-2:]
            per = (b[7] - a[7]) * 2 ** 20 / (b[5] - a[5])
            lines.append(f"| memory growth per sample | {per:.0f} B = {per / 8:.0f} doubles "
                         f"= {per / 8 / 12:.1f}·n | O(N·n) | {fmt(per / 8 / 12 < 40)} |")
        if big[7] > 1024:
            notes.append(f"- memory: {big[7]:.0f} MB exceeds 1 GB by {big[7] - 1024:.0f} MB.")
    if ex:
        lines.append(f"| smoothing-id exact (time-varying) for reference | {ex[6]:.3f} s, "
                     f"{100 * ex[9]:.1f} % of peak | — | — |")
    p2 = get("smoothing-ml-steady-p2")        # the same record with 2 free parameters
    pn = {k: (get(k)[4] if get(k) else "?") for k in ("smoothing-ml-steady",
                                                      "smoothing-ml-steady-noise")}
    p_2 = p2[4] if p2 else 2
    for impl, base, limit, what in (   # maximum likelihood at its best beside the smoother
            ("filter-error-ml-adjoint", si, 2.5, "adjoint ML, steady / steady smoothing pass"),
            ("filter-error-ml-adjoint-exact", ex, 2.0,
             "adjoint ML, exact / exact smoothing pass"),
            ("smoothing-ml-steady", si, 1.5, "smoothing-ml, steady / steady smoothing pass"),
            ("smoothing-ml", ex, 2.0, "smoothing-ml, exact / exact smoothing pass"),
            ("smoothing-ml-steady-noise", si, 1.5,
             f"smoothing-ml, steady, p = {pn['smoothing-ml-steady-noise']} (58 + 11 noise "
             "variances) / steady smoothing pass"),
            ("smoothing-ml-steady", p2, 1.2,     # independent of p
             f"smoothing-ml, steady, p = {pn['smoothing-ml-steady']} / p = {p_2}"),
            ("smoothing-ml-steady-noise", p2, 1.2,
             f"smoothing-ml, steady, p = {pn['smoothing-ml-steady-noise']} / p = {p_2}")):
        r = get(impl)
        if r and base:
            x = r[6] / base[6]
            lines.append(f"| {what} | {x:.2f}× | ≤ {limit}× | {fmt(x <= limit)} |")
            if x > limit:
                notes.append(f"- {what}: {x:.2f}× is over the {limit}× goal.")
    ml, adj = get("filter-error-ml"), get("filter-error-ml-adjoint")
    if ml and adj:
        lines.append(f"| sensitivity ML / adjoint ML (the paper's baseline vs ML at its best) | "
                     f"{ml[6] / adj[6]:.0f}× | — | — |")
    for impl, base, what in (("filter-error-ml", si, "steady"),     # the paper's baseline
                             ("filter-error-ml-exact", ex, "exact")):
        r = get(impl)
        if r and base and math.isfinite(r[9]) and math.isfinite(base[9]):
            x = r[9] / base[9]
            lines.append(f"| sensitivity ML fraction of peak, {what}, / the {what} smoothing "
                         f"pass's | {100 * r[9]:.1f} % / {100 * base[9]:.1f} % = {x:.2f} | "
                         f"≥ 0.5 | {fmt(x >= 0.5)} |")
            if x < 0.5:
                notes.append(f"- sensitivity ML, {what}: {x:.2f} of the smoothing pass's "
                             "fraction of peak, under ½.")
    jax_lines = _jax_goals(rows, Ns, N, lines, notes, fmt)
    lines += jax_lines
    lines += ["", "## Why the numbers are what they are", "",
              "- The steady-state smoother runs two true recursions (backward y ← F y + d, "
              "forward x̂ ← A_s x̂ + g): one 12×12 product per sample each, latency-bound "
              "(each step needs the previous one), about a third of its time. Everything "
              "else — information increments, g, residuals, R̃ν, λ = S∞x̂ − y, ŵ = −QΓwᵀλ, "
              "the cost and all gradient matrices (one (n+m)×(n+nu+q) product) — is BLAS "
              "on 1024-sample chunks while they are in cache. Thin products (K = 5…23) run "
              "at a quarter to a third of DGEMM peak, which bounds the fraction of peak.",
              "- The exact (time-varying) smoother does an O(n³) Riccati step per sample "
              "(≈ 4n³ + 4n²q flops) in small-matrix loops, ~10× the steady smoother.",
              "- statsmodels' loglike is a full Kalman filter with covariance propagation "
              "(O(n³) per sample); its score is p + 1 of them. filterpy adds Python "
              "overhead per sample and explicit inverses.",
              "- Flop counts are leading-order models of what each code computes "
              "(idbench.perf.flops); the floor is flops / peak."]
    if notes:
        lines += ["", "## Misses", ""] + notes
    return "\n".join(lines) + "\n"

def _jax_goals(rows, Ns, N, lines, notes, fmt):
    """The JAX peer's goals (appended to ``lines``, misses to ``notes``) and its section of
    perf.md (returned): every measured N side by side with the idbench row of the same cost
    and gradient; one line when JAX is not installed."""
    get = lambda impl, n_: _pick(rows, impl, "bo105", n_)
    if not any(r[0] in JAX_IMPLEMENTATIONS for r in rows):
        return ["", "## JAX peer", "", jax_peer.MISSING if not jax_peer.available() else
                "JAX rows not measured in this run."]

    def tag(*rs):
        return " (extrapolated)" if any(r[10] for r in rs) else ""
    for n_ in [n_ for n_ in Ns if n_ >= 100000] or [N]:
        si, jx = get("smoothing-id-steady", n_), get("jax-jstar-steady", n_)
        if si and jx:
            x = jx[6] / si[6]
            lines.append(f"| JAX J* steady / steady smoothing pass, N = {n_:,} | {x:.2f}×"
                         f"{tag(si, jx)} | ≥ 3× at N ≥ 1e5 | {fmt(x >= 3)} |")
            if x < 3:
                notes.append(f"- JAX J* steady at N = {n_:,}: the smoothing pass is {x:.2f}× "
                             "ahead, short of 3×.")
    for impl, what in (("filter-error-ml-adjoint", "steady"),
                       ("filter-error-ml-adjoint-exact", "exact")):
        mine, jx = get(impl, N), get(jax_peer.LABELS[0 if what == "exact" else 1], N)
        if mine and jx:
            x = mine[6] / jx[6]
            lines.append(f"| adjoint ML / JAX ML, {what} (same cost and gradient) | {x:.2f}×"
                         f"{tag(mine, jx)} | ≤ 1× | {fmt(x <= 1)} |")
            if x > 1:
                notes.append(f"- adjoint ML, {what}: {x:.2f}× JAX's time on the same cost.")
    out = ["", "## JAX peer", "",
           "`jax.value_and_grad` of the same costs on the same parameterization (idbench."
           "jax_peer: float64, XLA on one thread, compiled ahead of time; compilation is "
           "not in `seconds`). The matrices are checked equal to idbench's (1e-10) and each "
           "cost and gradient to its idbench row's (1e-8 relative) at every measured N.", "",
           "| JAX row | N | seconds | compile s | XLA buffers MB | idbench row (same cost) "
           "| idbench s | JAX / idbench |", "|---|---|---|---|---|---|---|---|"]
    for impl in JAX_IMPLEMENTATIONS:
        for n_ in Ns:
            jx, ref = get(impl, n_), get(jax_peer.REFERENCE[impl], n_)
            if jx and ref:
                comp = f"{jx[17]:.1f}" if jx[17] == jx[17] else "–"
                mb = f"{jx[18]:.0f}" if jx[18] == jx[18] else "–"
                out.append(f"| {impl} | {n_:,} | {jx[6]:.4g}{tag(jx)} | {comp} | {mb} | "
                           f"{ref[0]} | {ref[6]:.4g}{tag(ref)} | {jx[6] / ref[6]:.2f} |")
    return out


def scaling(ps=(2, 5, 10, 20, 40, 58), N=1000, Ns=(250, 1000, 4000), p_for_N=20,
            methods=("smoothing-id", "filter-error-ml", "filter-error-ml/adjoint",
                     "smoothing-ml", "augmented-smoother"), repeats=3):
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
    filter and analytic sensitivities (the paper's §III set-up), SI with the steady-state
    smoother (gains frozen once converged: the exact result to 1e-13)."""
    return {"filter-error-ml": {"steady_state": "true", "gradient": "sensitivity"},
            "filter-error-ml/adjoint": {"steady_state": "true", "gradient": "adjoint"},
            "smoothing-ml": {"steady_state": "true"},
            "smoothing-id": {"steady_state": "true"}}.get(method, {})
