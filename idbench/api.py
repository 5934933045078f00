"""The Python API (README, docs/api.md): the functions ``idbench identify`` runs.

    model = idbench.load_model("model.toml")
    data = idbench.load_data(model, ["m1.csv", "m2.csv"], weights=[1, 0.5])
    fit = idbench.identify(model, data, method="smoothing-ml", steady_state=True)
    print(fit.summary()); fit.to_frame(); fit.conf_int(0.05)
    fit.validate(["m3.csv"]); fit.simulate(["m3.csv"]); fit.save_model("fitted.toml")

``identify`` returns the :class:`~idbench.result.FitResult` of the method with the model,
the data and the CPU seconds attached; ``fit.to_json()`` is the JSON object the command
line prints.
"""
from __future__ import annotations

import os
import time
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any, Union

from .errors import InputError

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas as pd

    from .data import Dataset, Maneuver
    from .model import Model
    from .result import FitResult

PathLike = Union[str, "os.PathLike[str]"]
Record = Union[PathLike, "pd.DataFrame", "Maneuver"]

__all__ = ["load_model", "load_data", "identify", "run_method"]


def load_model(path: PathLike) -> Model:
    """Read and validate a model (or scenario) TOML file (docs/model-files.md); an
    :class:`~idbench.errors.InputError` names the file and the field of a bad one."""
    from .model import load_model as _load
    return _load(path)


def _record(model: Model, item: Record, index: int, name: str | None) -> Maneuver:
    from .data import Maneuver, load_csv, prepare, read_frame
    if isinstance(item, Maneuver):
        return item
    if isinstance(item, (str, os.PathLike)):
        return load_csv(item, model)
    if hasattr(item, "columns") and hasattr(item, "to_numpy"):
        label = name or f"frame{index + 1}"
        return prepare(model, read_frame(item, model, label), source=label)
    raise TypeError(f"data item {index}: expected a path, a pandas DataFrame or a Maneuver, "
                    f"got {type(item).__name__}")


def load_data(model: Model, paths_or_frames: Record | Iterable[Record],
              weights: Sequence[float] | None = None,
              names: Sequence[str] | None = None) -> Dataset:
    """One maneuver per CSV file path or pandas DataFrame (columns named as the model's
    inputs and outputs, an optional ``time``; docs/data-files.md), with the model file's
    delays and detrending applied, as a :class:`~idbench.data.Dataset` with the weights α_j
    (default 1 each). ``names`` names the frames (default ``frame1``, …; a file is named by
    its stem). A Dataset is returned unchanged."""
    from .data import Dataset
    if isinstance(paths_or_frames, Dataset):
        return paths_or_frames
    if isinstance(paths_or_frames, (str, os.PathLike)) or hasattr(paths_or_frames, "columns"):
        paths_or_frames = [paths_or_frames]
    items = list(paths_or_frames)
    if not items:
        raise InputError("option", "data", "at least one data file or frame is needed")
    names = list(names) if names is not None else [None] * len(items)
    mans = [_record(model, it, i, names[i] if i < len(names) else None)
            for i, it in enumerate(items)]
    return Dataset.of(mans, list(weights) if weights else None)


def _option_text(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def _start_cost(meth, model, dataset, options):
    """"" where the method's cost at the start values is finite on ``dataset``, else why not
    (the method's own message, or "cost = nan")."""
    import numpy as np

    from .problem import Problem
    problem = Problem(model, dataset)
    try:
        with np.errstate(all="ignore"):
            try:        # a method on the shared drivers: its objective's own reason
                obj = meth.objective(problem, options)
            except NotImplementedError:
                J, _ = meth.evaluate(problem, model.theta0, options)
            else:
                J = obj.evaluate(obj.full(np.asarray(model.theta0, dtype=float)), False).cost
        return "" if np.isfinite(J) else f"cost = {J}"
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        return str(exc) or type(exc).__name__


def _finite_cost(meth, model, dataset, options):
    """Whether the method's cost at the start values is finite on ``dataset``."""
    return not _start_cost(meth, model, dataset, options)


def start_failure(meth, model, dataset, options, sources=None):
    """The InputError for a cost that is not finite at the start values, blamed where it
    belongs: on a data file whose values overflow the cost (the same record scaled to
    |values| ≤ 1 gives a finite cost) — naming its largest value —, else on the model's
    parameters. None when the cost at the start is finite."""
    import numpy as np

    from .data import Dataset, Maneuver
    reason = _start_cost(meth, model, dataset, options)
    if not reason:
        return None
    names = list(sources) if sources else [m.name for m in dataset.maneuvers]
    for j, man in enumerate(dataset.maneuvers):
        if _finite_cost(meth, model, Dataset.of([man]), options):
            continue
        zs = np.abs(np.where(man.mask, man.z, 0.0))
        us = np.abs(man.u)
        scale = max(float(np.max(us, initial=0.0)), float(np.max(zs, initial=0.0)))
        if not np.isfinite(scale) or scale <= 1.0:
            continue
        small = Maneuver(man.u / scale, man.z / scale, man.mask, man.name, t0=man.t0)
        if not _finite_cost(meth, model, Dataset.of([small]), options):
            continue
        if us.size and us.max() >= zs.max():
            k, i = np.unravel_index(int(np.argmax(us)), us.shape)
            column, value = model.inputs[i], man.u[k, i]
        else:
            k, i = np.unravel_index(int(np.argmax(zs)), zs.shape)
            column, value = model.outputs[i], man.z[k, i]
        return InputError(names[j] if j < len(names) else man.name, column,
                          f"the cost overflows at the start values on this record's values "
                          f"(largest {value:.6g}, row {int(k) + 2}): rescale the data (units)")
    return InputError(model.source, "parameters", "the cost is not finite at the start "
                      f"values (unstable or unobservable model?): {meth.name} says: {reason}")


def run_method(model: Model, dataset: Dataset, method: str,
               pairs: Sequence[str] | dict, sources: Sequence[str] | None = None
               ) -> FitResult:
    """The fit ``identify`` (both the command and the function) makes: the method's options
    parsed from "KEY=VALUE" strings (or a dict of strings), the method run and timed
    (process CPU seconds), model and data attached to the result. A cost that is not
    finite at the start values is an input error (:func:`start_failure`; ``sources``
    name the data files in its message)."""
    import numpy as np

    from .method import get_method
    from .problem import Problem
    meth = get_method(method)
    options = meth.parse_options(pairs)
    from .timing import compile_clock
    problem = Problem(model, dataset)
    with compile_clock() as clock:     # compilation is reported apart, not as the fit's CPU
        start = time.process_time()
        try:
            result = meth.fit(problem, options)
        except (ArithmeticError, ValueError, TypeError, np.linalg.LinAlgError):
            # a method that fails outright where the cost at the start is not finite (a
            # driver meeting a cost without gradient: TypeError) is given the input error
            # that cost deserves; any other failure stays what it is (exit 1)
            failure = start_failure(meth, model, dataset, options, sources)
            if failure is not None:
                raise failure from None
            raise
        cpu = time.process_time() - start
    if not np.isfinite(result.cost) and result.iterations == 0:
        raise start_failure(meth, model, dataset, options, sources) or InputError(
            model.source, "parameters", "the cost is not finite at the start values "
            "(unstable or unobservable model?)")
    return result.attach(model, dataset, max(cpu - clock.seconds, 0.0), clock.seconds,
                         clock.compiled)


def identify(model: Model | PathLike, data: Dataset | Record | Iterable[Record],
             method: str = "smoothing-ml", *, weights: Sequence[float] | None = None,
             **options: Any) -> FitResult:
    """Identify the model's parameters from the data (paths, DataFrames or a Dataset) with
    ``method`` (``idbench list``; default smoothing-ml, the exact likelihood) and its options
    as keywords (``crb="hessian"``, ``steady_state=True``, ``max_iter=30``; checked like
    ``--option KEY=VALUE``). Returns the :class:`~idbench.result.FitResult` — ``summary()``,
    ``to_frame()``, ``conf_int()``, ``simulate()``, ``validate()``, ``save_model()``,
    ``to_json()`` (the command's JSON)."""
    from .model import Model as _Model
    if not isinstance(model, _Model):
        model = load_model(model)
    dataset = load_data(model, data, weights)
    pairs = {k: _option_text(v) for k, v in options.items() if v is not None}
    items = [data] if isinstance(data, (str, os.PathLike)) else \
        list(data) if isinstance(data, (list, tuple)) else []
    sources = [str(it) if isinstance(it, (str, os.PathLike)) else m.name
               for it, m in zip(items, dataset.maneuvers)] if items else None
    return run_method(model, dataset, method, pairs, sources)



def compare(model: Model | PathLike, data: Dataset | Record | Iterable[Record],
            methods: Sequence[str] | None = None, *, options: dict | None = None,
            repeats: int = 3, validate: Dataset | Record | Iterable[Record] | None = None,
            weights: Sequence[float] | None = None) -> dict:
    """``idbench compare`` from Python: every method of ``methods`` (names, NAME/LABEL or
    plug-in paths; default :data:`idbench.comparison.DEFAULT_METHODS`) identifies the model
    from ``data``, with ``options`` {label: {key: value}}; returns the document the command
    writes as compare.json (:mod:`idbench.comparison`; :func:`idbench.comparison.markdown` renders
    it)."""
    from . import comparison as cmp
    from .model import Model as _Model
    if not isinstance(model, _Model):
        model = load_model(model)
    dataset = load_data(model, data, weights)
    pairs = [f"{label}:{k}={_option_text(v)}" for label, kv in (options or {}).items()
             for k, v in kv.items() if v is not None]
    compared = cmp.entries(",".join(methods) if methods else None, pairs)
    val = load_data(model, validate) if validate is not None else None
    names = [m.name for m in dataset.maneuvers]
    return cmp.compare(model, dataset, compared, repeats, val, sources=names)
