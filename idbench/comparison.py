"""Methods side by side on the user's own data (``idbench compare``, docs/cli.md).

Every method identifies the same model from the same data files; then, for each:

* ``converged`` (optimal, as in every fit: docs/methods.md §2), iterations, the CRB method;
* ``cpu_s``: process CPU seconds of the whole identification, the median of ``repeats``
  fits interleaved across the methods with one BLAS thread, after the untimed first fit
  (numba kernels compiled or loaded: :mod:`idbench.timing`, the benchmark's protocol);
* ``nll``: one yardstick for all — the exact negative log-likelihood of the data at the
  method's θ̂, with the model's x̄_0, P_0 (diffuse allowed), Q and R (noise parameters at
  their estimates) and the prior on θ: smoothing-ml's cost (docs/methods.md §7), without
  the constant ½·(measurements)·ln 2π. Each method's own ``cost`` is on its own scale;
  ``nll`` is not. ``delta_nll`` = nll − the smallest nll of a converged method;
* ``shift_crb``: max over the parameters of |θ̂_i − θ̂_ref,i| / CRB_ref,i, θ̂_ref the
  converged method of smallest nll (the maximum-likelihood answer where one of the ML
  methods converged) — how far each answer is, in the reference's own uncertainty;
* with validation files: the mean over their outputs of the fit % of the one-step
  Kalman prediction and of the simulation (:func:`idbench.validate.validation`).

A method that refuses the model (e.g. smoothing-id with noise parameters) gets a row that
says why; the command fails (exit 2) only when every method refuses.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import timing
from .errors import InputError

DEFAULT_METHODS = ("smoothing-id", "smoothing-ml", "filter-error-ml")
YARDSTICK = "smoothing-ml"
OUTPUT_FILES = ("compare.json", "compare.csv", "compare_parameters.csv", "compare.md")
METHOD_COLUMNS = ["label", "method", "options", "converged", "iterations", "cpu_s", "nll",
                  "delta_nll", "shift_crb", "optimality", "crb_method", "fit_prediction",
                  "fit_simulation", "message"]


@dataclass(frozen=True)
class Entry:
    """One compared method: ``label`` as the user wrote it (``NAME``, ``NAME/VARIANT`` or a
    plug-in ``PATH.py``), the method it runs and its "KEY=VALUE" options."""
    label: str
    options: tuple = ()
    method: object = field(default=None, compare=False)     # the resolved Method
    parsed: dict = field(default=None, compare=False)       # its parsed options


def entries(methods_text, option_pairs):
    """The compared methods from ``--methods A,B/VARIANT,plugin.py`` and the repeatable
    ``--option LABEL:KEY=VALUE``; each method resolved and its options parsed here, so that
    a wrong name or option is an InputError before anything runs."""
    from .method import get_method
    labels = [s.strip() for s in (methods_text or ",".join(DEFAULT_METHODS)).split(",")]
    if any(not s for s in labels):
        raise InputError("option", "--methods", f"empty method name in {methods_text!r}")
    if len(set(labels)) != len(labels):
        raise InputError("option", "--methods", "a method is listed twice (give the second "
                         "one a variant label: NAME/LABEL)")
    options = {label: [] for label in labels}
    for pair in option_pairs:
        label, sep, kv = pair.partition(":")
        if not sep or "=" not in kv:
            raise InputError("option", "--option", f"{pair!r} is not LABEL:KEY=VALUE")
        if label not in options:
            raise InputError("option", "--option", f"{label!r} is not in --methods "
                             f"({', '.join(labels)})")
        options[label].append(kv)
    out = []
    for label in labels:
        meth = get_method(label)
        out.append(Entry(label, tuple(options[label]), meth,
                         meth.parse_options(options[label])))
    return out


def compare(model, dataset, compared, repeats=3, validation_data=None, sources=None):
    """The comparison document (see the module docstring) of the :class:`Entry` list
    ``compared`` on ``dataset``; ``validation_data`` a Dataset or None."""
    from .api import run_method
    from .method import get_method
    from .problem import Problem
    fits, refused = {}, {}
    for e in compared:
        try:
            fits[e.label] = run_method(model, dataset, e.label, list(e.options), sources)
        except InputError as exc:
            refused[e.label] = exc
    if not fits:
        raise next(iter(refused.values()))
    cpu = _timed(model, dataset, compared, fits, repeats)
    judge = get_method(YARDSTICK)
    judge_options = judge.parse_options({})
    nll = {k: _nll(judge, Problem(model, dataset), f.estimates, judge_options)
           for k, f in fits.items()}
    conv = [k for k in fits if fits[k].converged and math.isfinite(nll[k])]
    ref = min(conv, key=lambda k: nll[k]) if conv else None
    rows = []
    for e in compared:
        if e.label in refused:
            rows.append({"label": e.label, "method": e.label if e.label.endswith(".py")
                         else e.label.split("/", 1)[0],
                         "options": " ".join(e.options), "converged": False,
                         "message": "refused: " + refused[e.label].line()})
            continue
        f = fits[e.label]
        row = {"label": e.label, "method": f.method, "options": " ".join(e.options),
               "converged": bool(f.converged), "iterations": int(f.iterations),
               "cpu_s": cpu[e.label], "nll": nll[e.label],
               "delta_nll": nll[e.label] - nll[ref] if ref else math.nan,
               "shift_crb": _shift(f, fits[ref]) if ref else math.nan,
               "optimality": float(f.optimality), "crb_method": f.crb_method,
               "message": f.message}
        if validation_data is not None:
            row["fit_prediction"], row["fit_simulation"] = _validation_fit(
                model, f.estimates, validation_data)
        rows.append(row)
    params = {name: {k: {"estimate": float(f.estimates[i]), "crb": float(f.crb[i])}
                     for k, f in fits.items()} for i, name in enumerate(model.names)}
    return {"model": str(model.source), "data": list(sources or []),
            "validation": [m.name for m in validation_data.maneuvers]
            if validation_data is not None else [],
            "reference": ref, "repeats": int(repeats),
            "yardstick": "exact negative log-likelihood at each estimate (smoothing-ml's "
                         "cost: model's x̄0, P0, Q, R; prior included; ½·m·ln 2π left out)",
            "methods": rows, "parameters": params}


def _timed(model, dataset, compared, fits, repeats):
    """{label: median process CPU s of ``repeats`` interleaved fits} (one BLAS thread; the
    fits already made were the warm-up); the first fit's CPU where ``repeats`` is 0."""
    from .problem import Problem
    if repeats < 1:
        return {k: float(f.cpu_seconds) for k, f in fits.items()}
    jobs = {e.label: (e.method.fit, lambda e=e: (Problem(model, dataset), e.parsed))
            for e in compared if e.label in fits}
    with timing.one_thread():
        samples = timing.interleaved(jobs, repeats)
    return {k: timing.quartiles(v)[0] for k, v in samples.items()}


def _nll(judge, problem, theta, options):
    """The yardstick at θ: smoothing-ml's cost, NaN where it cannot be computed there."""
    try:
        with np.errstate(all="ignore"):
            J, _ = judge.evaluate(problem, np.asarray(theta, dtype=float), options)
        return float(J) if np.isfinite(J) else math.nan
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, InputError):
        return math.nan


def _shift(fit, ref):
    """max_i |θ̂_i − θ̂_ref,i| / CRB_ref,i over the parameters with a finite, positive CRB."""
    crb = np.asarray(ref.crb, dtype=float)
    ok = np.isfinite(crb) & (crb > 0)
    if not ok.any():
        return math.nan
    d = np.abs(np.asarray(fit.estimates, dtype=float) - ref.estimates)[ok] / crb[ok]
    return float(np.max(d))


def _validation_fit(model, theta, data):
    """(mean fit % of the prediction, of the simulation) over every output of every
    validation maneuver; NaN where the model cannot be simulated at θ."""
    from .validate import validation
    try:
        doc, _ = validation(model, theta, data)
    except (InputError, ArithmeticError, ValueError, np.linalg.LinAlgError):
        return math.nan, math.nan
    outs = [o for man in doc["maneuvers"] for o in man["outputs"].values()]
    pred = [o["fit_prediction"] for o in outs if o.get("fit_prediction") is not None]
    sim = [o["fit_simulation"] for o in outs if o.get("fit_simulation") is not None]
    return (float(np.mean(pred)) if pred else math.nan,
            float(np.mean(sim)) if sim else math.nan)


# -- output ---------------------------------------------------------------------------------

def _fmt(v, spec):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return format(v, spec)


def markdown(doc):
    """The comparison as two Markdown tables (methods; estimates ± CRB) with their notes."""
    val = bool(doc["validation"])
    head = ["method", "converged", "iterations", "CPU s", "NLL", "ΔNLL", "shift (CRB)"]
    head += ["fit % pred.", "fit % sim."] if val else []
    lines = [f"# Methods compared on {', '.join(doc['data']) or 'the data'}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in doc["methods"]:
        state = ("yes" if r["converged"] else "**no**") if "iterations" in r else "refused"
        cells = [r["label"], state,
                 _fmt(r.get("iterations"), "d"), _fmt(r.get("cpu_s"), ".3g"),
                 _fmt(r.get("nll"), ".4f"), _fmt(r.get("delta_nll"), ".3g"),
                 _fmt(r.get("shift_crb"), ".3g")]
        if val:
            cells += [_fmt(r.get("fit_prediction"), ".1f"), _fmt(r.get("fit_simulation"), ".1f")]
        lines.append("| " + " | ".join(cells) + " |")
    ref = doc["reference"]
    lines += ["", f"NLL: {doc['yardstick']}; ΔNLL against {ref or 'no converged method'}; "
              f"shift: max |θ̂ − θ̂_ref| / CRB_ref over the parameters (ref = {ref}). CPU: "
              + (f"median of {doc['repeats']} interleaved fits, process CPU, one BLAS thread. "
                 if doc["repeats"] else "the first fit's process CPU (compilation apart). ")
              + "ΔNLL is 0 by construction only for a method that maximizes this likelihood "
              "(smoothing-ml; filter-error-ml with the exact filter and this P0); the others "
              "minimize their own cost (smoothing-id: J*, the joint MAP of states and "
              "parameters, biased on long records; steady-state filters: a likelihood "
              "without the initial transient)."]
    notes = [f"- {r['label']}: {r['message']}" for r in doc["methods"] if r["message"]]
    lines += ["", *notes] if notes else []
    labels = [r["label"] for r in doc["methods"] if "iterations" in r]
    lines += ["", "| parameter | " + " | ".join(labels) + " |", "|" + "---|" * (len(labels) + 1)]
    for name, per in doc["parameters"].items():
        lines.append(f"| {name} | " + " | ".join(
            f"{per[k]['estimate']:.6g} ± {_fmt(per[k]['crb'], '.2g') or '?'}"
            for k in labels) + " |")
    lines += ["", "± CRB as each method reports it (its row's crb_method in compare.csv)."]
    return "\n".join(lines) + "\n"


def write(folder, doc):
    """compare.json, compare.csv (a row per method), compare_parameters.csv (a row per
    parameter and method) and compare.md in ``folder``."""
    from .io import atomic_write, write_table
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(folder / "compare.json", json_text(doc))
    write_table(folder / "compare.csv", METHOD_COLUMNS,
                [[r.get(c, "") for c in METHOD_COLUMNS] for r in doc["methods"]])
    write_table(folder / "compare_parameters.csv", ["parameter", "label", "estimate", "crb"],
                [[name, k, v["estimate"], v["crb"]] for name, per in doc["parameters"].items()
                 for k, v in per.items()])
    atomic_write(folder / "compare.md", markdown(doc))


def json_text(doc):
    """The document as indented JSON, non-finite numbers as null."""
    from .export import num

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return num(v) if isinstance(v, (float, np.floating)) else v
    return json.dumps(clean(doc), indent=1, allow_nan=False) + "\n"
