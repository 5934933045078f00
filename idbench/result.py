"""Immutable results of an identification run (what every method returns)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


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

    def __post_init__(self):
        if self.converged and not np.all(np.isfinite(self.estimates)):
            object.__setattr__(self, "converged", False)
            object.__setattr__(self, "message", "non-finite estimates; " + self.message)
        away = runaway(self.trace, self.names, self.bounds)
        if away:
            object.__setattr__(self, "converged", False)
            object.__setattr__(self, "message", "no minimum: parameters run away ("
                               + ", ".join(away) + "); " + self.message)

    def to_json(self):
        """The JSON object of CONTRACT §3 (non-finite numbers become null)."""
        def num(v):
            v = float(v)
            return v if math.isfinite(v) else None
        return {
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


RUNAWAY = 1e3


def runaway(trace, names, bounds=()):
    """Parameters that grew by more than RUNAWAY times their start scale (max(|θ₀|, 1)) or
    shrank below 1/RUNAWAY of a nonzero start: the mark of a cost with no minimum (e.g. an
    input gain and an output gain free together). A parameter that ends on one of its
    ``bounds`` (lower, upper) is held there, not running away."""
    if len(trace) < 2:
        return []
    t0, t1 = np.abs(trace[0].theta), np.abs(trace[-1].theta)
    grew = t1 > RUNAWAY * np.maximum(t0, 1.0)
    shrank = (t0 > 0) & (t1 < t0 / RUNAWAY)
    if len(bounds) == 2:
        end = trace[-1].theta
        shrank &= ~((end == bounds[0]) | (end == bounds[1]))
    return [n for n, bad in zip(names, grew | shrank) if bad]
