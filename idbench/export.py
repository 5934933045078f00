"""What a fit adds to its JSON and writes beside it (docs/cli.md): the discrete matrices at
θ̂, the poles with their natural frequencies and damping, the correlation of the estimates,
the offsets loading removed, and the fitted model file of ``identify --save-model``."""
from __future__ import annotations

import cmath
import copy
import math
from pathlib import Path

import numpy as np

from .data import atomic_write


def num(v):
    """A finite float, or None (JSON null)."""
    v = float(v)
    return v if math.isfinite(v) else None


def matrix(M):
    return [[num(v) for v in row] for row in np.atleast_2d(np.asarray(M, dtype=float))]


def system_json(model, theta):
    """The discrete system at θ: Φ, Γu, Γw, H, D, Q, R (lists of rows), with the signal
    names that index their rows and columns."""
    s = model.system(np.asarray(theta, dtype=float))
    out = {"states": list(model.states), "inputs": list(model.inputs),
           "outputs": list(model.outputs), "noises": list(model.noises)}
    for key in ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R"):
        M = getattr(s, key)
        out[key] = [[num(v) for v in row] for row in M] if M.size else \
            [[] for _ in range(M.shape[0])]
    return out


def poles(model, theta):
    """The modes at θ, ordered by natural frequency: the discrete eigenvalue λ (of Φ) and
    its continuous counterpart s with λ = exp(s·dt) — for a continuous model the eigenvalue
    of A, for a discrete one ln(λ)/dt (principal branch: a negative real λ gives
    Im s = π/dt) — with ω_n = |s| (rad/s), ζ = −Re s / |s|, and the time constant −1/Re s
    (s) of a real pole."""
    theta = np.asarray(theta, dtype=float)
    ev = model.evaluate(theta)
    if model.time == "continuous":
        cont = [complex(c) for c in np.linalg.eigvals(ev.values["A"])]
        disc = [cmath.exp(c * model.dt) for c in cont]
    else:
        disc = [complex(c) for c in np.linalg.eigvals(ev.system.Phi)]
        cont = [cmath.log(d) / model.dt if d != 0 else complex(-math.inf, 0.0) for d in disc]
    rows = []
    for d, c in zip(disc, cont):
        w = abs(c)
        finite = math.isfinite(w)
        rows.append({
            "discrete": [num(d.real), num(d.imag)],
            "magnitude": num(abs(d)),
            "continuous": [num(c.real), num(c.imag)] if finite else [None, None],
            "natural_frequency": num(w) if finite else None,
            "damping": num(-c.real / w) if finite and w > 0 else None,
            "time_constant": num(-1.0 / c.real) if finite and abs(c.imag) < 1e-12
            and c.real != 0 else None,
        })
    rows.sort(key=lambda r: (math.inf if r["natural_frequency"] is None
                             else r["natural_frequency"], r["continuous"][1] or 0.0))
    return rows


def correlation(covariance):
    """C_ij / sqrt(C_ii C_jj) of a covariance matrix (None when there is none)."""
    if covariance is None:
        return None
    C = np.asarray(covariance, dtype=float)
    d = np.sqrt(np.abs(np.diag(C)))
    with np.errstate(all="ignore"):
        R = C / np.outer(d, d)
    return R


def data_json(model, dataset):
    """How loading changed the records: the model file's delays, the detrending and, per
    maneuver, the offsets (value at the first sample) and slopes (per second) removed."""
    spec = getattr(model, "data", {}) or {}
    return {
        "maneuvers": [m.name for m in dataset.maneuvers],
        "samples": [int(m.N) for m in dataset.maneuvers],
        "weights": [float(w) for w in dataset.weights],
        "delay": dict(getattr(model, "delay", {}) or {}),
        "detrend": spec.get("detrend", "none"),
        "removed": [{k: {"offset": num(v["offset"]), "slope": num(v["slope"])}
                     for k, v in m.removed.items()} for m in dataset.maneuvers],
    }


# -- the fitted model file -------------------------------------------------------------

def fitted_document(result):
    """The model's document with every parameter's ``initial`` set to its estimate (held
    inside [lower, upper]; a non-finite estimate keeps the old start) and a ``[fit]`` table
    (method, converged, cost, CRBs, data): a model file ``identify``, ``simulate`` and
    ``validate`` read (the loader ignores ``[fit]``). ``[variants]`` and ``[bench]`` are
    dropped; ``[simulation]`` and the ``true`` values stay."""
    model = result.model
    if not model.document:
        raise ValueError("the model was not read from a model file: nothing to save")
    doc = copy.deepcopy(model.document)
    for key in ("variants", "bench", "fit"):
        doc.pop(key, None)
    doc.pop("delay", None)
    if model.delay:   # the delays the fit used (a model may be replace()d with others)
        doc["delay"] = dict(model.delay)
    pars = doc.get("parameters", {})
    for par, est in zip(model.parameters, result.estimates):
        spec = pars[par.name]
        if math.isfinite(float(est)):
            spec["initial"] = float(min(max(float(est), par.lower), par.upper))
    crb = {n: float(c) for n, c in zip(result.names, result.crb)}
    fit = {"method": result.method, "converged": bool(result.converged),
           "iterations": int(result.iterations), "cost": float(result.cost),
           "crb": crb, "message": result.message}
    if result.dataset is not None:
        fit["data"] = [m.name for m in result.dataset.maneuvers]
    doc["fit"] = fit
    return doc


def save_model(result, path):
    """Write :func:`fitted_document` as TOML to ``path`` (atomically)."""
    from .simulate import toml_dumps
    doc = fitted_document(result)
    head = (f"# fitted by idbench ({result.method}): parameters' initial values are the "
            "estimates; [fit] holds the CRBs\n# (standard deviations) and is ignored when "
            "the file is read.\n")
    atomic_write(Path(path), head + toml_dumps(doc))
