"""How idbench times a call: the one protocol behind every CPU number it reports.

* **process CPU time** (``time.process_time``: user + system of this process), never wall
  time, so that other processes on the machine do not count;
* **one BLAS thread** (``threadpoolctl``) while timing, so that a method's time is its own
  work, not the number of cores;
* **warm-up** first: every call once before the clock starts (numba compilation, caches);
* **interleaved repeats**: round r measures every call once, in an order rotated by r, so
  that a slow stretch of the machine is shared by all, not charged to one;
* **batches** for calls shorter than the clock's resolution (the mean of a batch is one
  sample);
* **medians and quartiles** of the samples (``statistics.quantiles``, n = 4).

Used by the benchmark campaigns (:mod:`idbench.harness`) and the speed studies
(:mod:`idbench.perf`).
"""
from __future__ import annotations

import contextlib

import statistics
import time
import warnings
from contextlib import contextmanager

import numpy as np


@contextmanager
def one_thread():
    """BLAS pinned to one thread; floating-point warnings silenced (non-finite costs are
    handled by the methods)."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1), np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


class CompileClock:
    """What numba did inside a ``with compile_clock()`` block: ``seconds``, the process CPU
    seconds spent holding its compiler lock (compiling, or loading a kernel from the on-disk
    cache), and ``compiled``, the number of kernels compiled from scratch (cache misses)."""

    def __init__(self):
        self.seconds, self.compiled, self._depth, self._t0 = 0.0, 0, 0, 0.0


@contextlib.contextmanager
def compile_clock():
    """Measure compilation apart (numba's compiler-lock and compile events), so that the CPU
    seconds a user sees can leave it out."""
    from numba.core import event
    clock = CompileClock()

    class Lock(event.Listener):        # nested lock events count once (outermost)
        def on_start(self, ev):
            if clock._depth == 0:
                clock._t0 = time.process_time()
            clock._depth += 1

        def on_end(self, ev):
            clock._depth -= 1
            if clock._depth == 0:
                clock.seconds += time.process_time() - clock._t0

    class Count(event.Listener):
        def on_start(self, ev):
            clock.compiled += 1

        def on_end(self, ev):
            pass
    with event.install_listener("numba:compiler_lock", Lock()), \
            event.install_listener("numba:compile", Count()):
        yield clock


def _args(args):
    return args() if callable(args) else args


def cpu_seconds(func, args=(), batch=1):
    """Process CPU seconds of one ``func(*args)``, the mean over a batch of ``batch`` calls.
    ``args``: a tuple, or a zero-argument callable that builds fresh arguments (called
    before the clock starts)."""
    args = _args(args)
    t0 = time.process_time()
    for _ in range(batch):
        func(*args)
    return (time.process_time() - t0) / batch


def batch_size(func, args=(), target=2e-3, cap=200):
    """Calls per sample so that a sample lasts about ``target`` CPU seconds (at most
    ``cap``), from one timed call."""
    one = cpu_seconds(func, args)
    return max(1, min(cap, int(target / max(one, 1e-7))))


def quartiles(samples):
    """(median, first quartile, third quartile) of the samples; one sample: itself thrice."""
    xs = list(samples)
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return statistics.median(xs), q[0], q[2]


def interleaved(jobs, counts, batches=None, groups=None):
    """CPU samples of each job, interleaved: ``jobs`` {key: (func, args)} (``args`` as in
    :func:`cpu_seconds`), ``counts`` {key: samples wanted} (an int: the same for all),
    ``batches`` {key: calls per sample}, ``groups`` lists of keys timed one after the other
    (default: each key alone). Round r measures, group by group in the order rotated by r,
    every job that still needs samples once. Returns {key: [seconds, …]}. Call it inside
    :func:`one_thread`, after :func:`warm_up`."""
    keys = list(jobs)
    counts = dict.fromkeys(keys, counts) if isinstance(counts, int) else counts
    batches = batches or {}
    groups = groups or [[k] for k in keys]
    samples = {k: [] for k in keys if k in counts}
    rounds = max(counts.values(), default=0)
    for r in range(rounds):
        for group in groups[r % len(groups):] + groups[:r % len(groups)]:
            for k in group:
                if k in samples and len(samples[k]) < counts[k]:
                    func, args = jobs[k]
                    samples[k].append(cpu_seconds(func, args, batches.get(k, 1)))
    return samples


def warm_up(jobs):
    """Every job called once (compilation, caches); returns {key: its result}."""
    return {k: func(*_args(args)) for k, (func, args) in jobs.items()}


def time_evaluations(jobs, repeats):
    """``jobs`` {label: (method, problem, θ, options)} → {label: (median, q25, q75)} of one
    ``method.evaluate(problem, θ, options)`` each: warm-up, then ``repeats`` interleaved
    samples, one BLAS thread."""
    calls = {k: (method.evaluate, (problem, theta, opts))
             for k, (method, problem, theta, opts) in jobs.items()}
    with one_thread():
        warm_up(calls)
        samples = interleaved(calls, repeats)
    return {k: quartiles(v) for k, v in samples.items()}
