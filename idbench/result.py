"""Immutable results of an identification run (what every method returns)."""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field

import numpy as np

Z95 = 1.959963984540054   # the standard normal's 97.5 % quantile
# the optimality verdict's positive form (idbench.driver.verdict), not its "not optimal: …"
OPTIMAL_SAID = re.compile(r"(?<!not )\boptimal: remaining Newton step (\S+) CRB")


@dataclass(frozen=True)
class Iteration:
    """One entry of the trace: the iteration number, J, θ and ∇J after that iteration."""
    iteration: int
    cost: float
    theta: np.ndarray
    gradient: np.ndarray


@dataclass(frozen=True)
class FitResult:
    """Estimates θ̂ with Cramér–Rao bounds, the per-iteration trace and pass counts.

    ``passes`` counts passes through the data by kind (e.g. ``smoother``, ``filter``,
    ``sensitivity``); ``gradient_passes`` is the number of passes one gradient costs.
    """
    method: str
    names: tuple
    estimates: np.ndarray
    crb: np.ndarray
    cost: float
    converged: bool
    iterations: int
    trace: tuple
    passes: dict
    gradient_passes: int
    initial_states: tuple = ()
    message: str = ""
    options: dict = field(default_factory=dict)
    crb_method: str = ""        # how the CRBs were obtained (e.g. "BFGS matrix (paper eq. 36)")
    optimality: float = math.nan   # remaining Newton step at θ̂ in CRB units (max over θ)
    bounds: tuple = ()             # (lower, upper) of θ, when the method had bounds
    # the CRB covariance of θ̂ (p × p; its diagonal is crb²), when the method provides it;
    # the JSON's correlation matrix comes from it (null without).
    covariance: np.ndarray | None = None
    # what idbench.identify attaches (never set by a method): the model and the data it was
    # fitted to, and the process CPU seconds of the fit
    model: object = field(default=None, compare=False, repr=False)
    dataset: object = field(default=None, compare=False, repr=False)
    cpu_seconds: float = math.nan
    compile_seconds: float = math.nan   # apart from cpu_seconds: numba compiling / loading
    compiled_kernels: int = 0           # kernels compiled from scratch (not from the cache)

    def __post_init__(self):
        if self.converged and not np.all(np.isfinite(self.estimates)):
            self._not_converged("non-finite estimates", "the estimates are not finite")
        away, to_bound = runaway(self.trace, self.names, self.bounds)
        if away:
            self._not_converged("no minimum: parameters run away (" + ", ".join(away) + ")",
                                "small because the cost flattens out along them, not an "
                                "optimum")
        if to_bound:
            self._not_converged("no minimum inside the bounds: " + ", ".join(to_bound)
                                + " (the optimum lies on the bound, which the method cannot "
                                "reach: fix the parameter there, or bound it away)",
                                "the optimum is on the bound, not here")

    def _not_converged(self, verdict, why):
        """converged = False, and the message led by ``verdict``; an "optimal: remaining
        Newton step …" the method's own test said becomes what it measured at the last
        iterate, with ``why`` it is no optimum (the message never says both)."""
        said = OPTIMAL_SAID.sub(lambda m: f"remaining Newton step {m.group(1)} CRB at the "
                                f"last iterate: {why}", self.message)
        object.__setattr__(self, "converged", False)
        object.__setattr__(self, "message", verdict + ("; " + said if said else ""))

    def attach(self, model=None, dataset=None, cpu_seconds=math.nan, compile_seconds=math.nan,
               compiled=0):
        """A copy with the model, the data and the CPU seconds of the fit attached (what
        :func:`idbench.identify` returns); the estimates and messages are not re-checked."""
        out = copy.copy(self)
        object.__setattr__(out, "model", model)
        object.__setattr__(out, "dataset", dataset)
        object.__setattr__(out, "cpu_seconds", float(cpu_seconds))
        object.__setattr__(out, "compile_seconds", float(compile_seconds))
        object.__setattr__(out, "compiled_kernels", int(compiled))
        return out

    def to_json(self):
        """The JSON object of docs/cli.md (non-finite numbers become null). With a model
        attached (:meth:`attach`) it adds the discrete matrices at θ̂ (``system``), the
        ``poles`` and how loading changed the data (``data``); ``correlation`` is the
        correlation matrix of the estimates when the method gave their covariance."""
        def num(v):
            v = float(v)
            return v if math.isfinite(v) else None
        out = {
            "method": self.method,
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "cost": num(self.cost),
            "parameters": {n: {"estimate": num(e), "crb": num(c)}
                           for n, e, c in zip(self.names, self.estimates, self.crb)},
            "initial_states": [[num(v) for v in x] for x in self.initial_states],
            "crb_method": self.crb_method,
            "optimality": num(self.optimality),
            "passes": {k: int(v) for k, v in self.passes.items()},
            "message": self.message,
        }
        corr = self.correlation()
        out["correlation"] = None if corr is None else [[num(v) for v in r] for r in corr]
        if self.model is not None:
            from .export import data_json, poles, system_json
            ok = np.all(np.isfinite(self.estimates))
            out["system"] = system_json(self.model, self.estimates) if ok else None
            out["poles"] = poles(self.model, self.estimates) if ok else None
            if self.dataset is not None:
                out["data"] = data_json(self.model, self.dataset)
        if math.isfinite(self.cpu_seconds):
            out["cpu_seconds"] = self.cpu_seconds
        if math.isfinite(self.compile_seconds):   # numba compiling or loading its cache
            out["compile_seconds"] = self.compile_seconds
            out["compiled_kernels"] = self.compiled_kernels
        return out

    # -- statistics of the estimates ---------------------------------------------------
    def correlation(self):
        """The correlation matrix of θ̂ from :attr:`covariance` (None without one)."""
        from .export import correlation
        return correlation(self.covariance)

    def z_values(self):
        """θ̂_i / CRB_i (the Wald statistic against θ_i = 0)."""
        with np.errstate(all="ignore"):
            return np.asarray(self.estimates, float) / np.asarray(self.crb, float)

    def conf_int(self, alpha=0.05):
        """(1 − alpha) confidence intervals θ̂ ± z_{1−alpha/2}·CRB, a pandas DataFrame with
        columns ``lower``, ``upper`` indexed by parameter name."""
        import pandas as pd
        from scipy.stats import norm
        if not 0 < alpha < 1:
            raise ValueError("alpha must be in (0, 1)")
        z = float(norm.ppf(1 - alpha / 2))
        est, crb = np.asarray(self.estimates, float), np.asarray(self.crb, float)
        return pd.DataFrame({"lower": est - z * crb, "upper": est + z * crb},
                            index=pd.Index(self.names, name="parameter"))

    def to_frame(self):
        """One row per parameter: estimate, crb, z, p_value (two-sided, normal), and the 95 %
        interval (lower, upper) — a pandas DataFrame indexed by parameter name."""
        import pandas as pd
        from scipy.stats import norm
        z = self.z_values()
        ci = self.conf_int()
        return pd.DataFrame({"estimate": np.asarray(self.estimates, float),
                             "crb": np.asarray(self.crb, float), "z": z,
                             "p_value": 2 * norm.sf(np.abs(z)),
                             "lower": ci["lower"].to_numpy(), "upper": ci["upper"].to_numpy()},
                            index=pd.Index(self.names, name="parameter"))

    def summary(self):
        """A text table like statsmodels' summary: the fit's header, then per parameter the
        estimate, CRB, z, P>|z| and the 95 % interval."""
        frame = self.to_frame()
        width = max(78, 12 + max((len(n) for n in self.names), default=0) + 66)
        rule, thin = "=" * width, "-" * width
        name_w = width - 66
        model = getattr(self.model, "name", "")
        if self.dataset is not None:
            mans = self.dataset.maneuvers
            data = f"{len(mans)} ({sum(m.N for m in mans)} samples)"
        else:
            data = "—"

        def pair(k1, v1, k2, v2):
            half = width // 2
            return f"{k1 + ':':<14}{str(v1):<{half - 14}}{k2 + ':':<14}{v2}"

        cost = f"{self.cost:.6g}" if math.isfinite(self.cost) else "not finite"
        lines = [f"idbench fit: {self.method}".center(width), rule,
                 pair("Model", model or "—", "Method", self.method),
                 pair("Maneuvers", data, "Converged",
                      f"{bool(self.converged)} ({self.iterations} iterations)"),
                 pair("Cost", cost, "CPU seconds", f"{self.cpu_seconds:.3g}"
                      if math.isfinite(self.cpu_seconds) else "—"),
                 f"{'CRB:':<14}{self.crb_method or '—'}", rule,
                 f"{'':<{name_w}}{'estimate':>11}{'CRB':>11}{'z':>9}{'P>|z|':>9}"
                 f"{'[0.025':>13}{'0.975]':>13}", thin]

        def g(v, w):
            return f"{v:>{w}.4g}" if math.isfinite(v) else f"{'—':>{w}}"

        for name, row in frame.iterrows():
            p = row["p_value"]
            lines.append(f"{name:<{name_w}}{g(row['estimate'], 11)}{g(row['crb'], 11)}"
                         f"{g(row['z'], 9)}"
                         + (f"{p:>9.3f}" if math.isfinite(p) else f"{'—':>9}")
                         + f"{g(row['lower'], 13)}{g(row['upper'], 13)}")
        lines.append(rule)
        if self.message:
            lines.append(self.message)
        return "\n".join(lines)

    # -- the fitted model on data ------------------------------------------------------
    def _data(self, data):
        if self.model is None:
            raise ValueError("no model attached to this result: fit with idbench.identify")
        if data is None:
            if self.dataset is None:
                raise ValueError("no data given and none attached")
            return self.dataset
        from .api import load_data
        return load_data(self.model, data)

    def simulate(self, data=None):
        """The fitted model's deterministic response on each maneuver (default: the
        identification data), from the least-squares x_0 (docs/cli.md, validate): a list of
        pandas DataFrames, one per maneuver, indexed by time, one column per output."""
        import pandas as pd

        from .validate import simulate_record
        out = []
        for man in self._data(data).maneuvers:
            y, _ = simulate_record(self.model, self.estimates, man)
            t = man.t0 + np.arange(man.N) * self.model.dt
            out.append(pd.DataFrame(y, columns=list(self.model.outputs),
                                    index=pd.Index(t, name="time")))
        return out

    def validate(self, data=None, lags=None):
        """Validation of the fitted model on each maneuver (default: the identification
        data): the dict ``idbench validate`` writes as JSON (fit %, whiteness, …). ``lags``
        at most N − 2 of every record (an InputError otherwise); default 20, cut to N − 2 on
        a shorter record."""
        from .validate import validation
        return validation(self.model, self.estimates, self._data(data), lags=lags)[0]

    def save_model(self, path):
        """Write the fitted model file (``identify --save-model``)."""
        if self.model is None:
            raise ValueError("no model attached to this result: fit with idbench.identify")
        from .export import save_model
        save_model(self, path)


RUNAWAY = 1e3


def runaway(trace, names, bounds=()):
    """(run away, heading for a bound): parameters that grew by more than RUNAWAY times
    their start scale (max(|θ₀|, 1)) or shrank below 1/RUNAWAY of a nonzero start — the mark
    of a cost with no minimum (e.g. an input gain and an output gain free together) — and,
    as "NAME → lower bound B" items, those of them that shrank towards a bound they cannot
    reach (a noise variance whose likelihood maximum is 0: Q, R must stay positive definite
    at every trial point). A parameter that ends on one of its ``bounds`` (lower, upper) is
    held there, not running away."""
    if len(trace) < 2:
        return [], []
    start, end = trace[0].theta, trace[-1].theta
    t0, t1 = np.abs(start), np.abs(end)
    grew = t1 > RUNAWAY * np.maximum(t0, 1.0)
    shrank = (t0 > 0) & (t1 < t0 / RUNAWAY)
    heading = []
    if len(bounds) == 2:
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), end.shape) for b in bounds)
        shrank &= ~((end == lo) | (end == hi))
        for i in np.flatnonzero(shrank):
            for side, b in (("lower", lo[i]), ("upper", hi[i])):
                if np.isfinite(b) and abs(end[i] - b) < abs(start[i] - b) / RUNAWAY:
                    heading.append(f"{names[i]} → {side} bound {b:g}")
                    shrank[i] = False
                    break
    away = [n for n, bad in zip(names, grew | shrank) if bad]
    return away, heading
