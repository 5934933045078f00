"""Data files (CONTRACT §2): one CSV per maneuver, and the multi-maneuver Dataset."""
from __future__ import annotations

import csv
import math
import os
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Maneuver:
    """One record: inputs u (N, nu), measurements z (N, m), ``mask`` True where z is present.

    Missing cells of z hold 0.0 (never NaN) so kernels can run on them unmasked.
    """
    u: np.ndarray
    z: np.ndarray
    mask: np.ndarray
    name: str = "maneuver"
    # what loading removed ([data] detrend): {signal: {"offset": value at t0, "slope": per s}}
    removed: dict = field(default_factory=dict, compare=False)
    t0: float = field(default=0.0, compare=False)   # time of sample 0 (the CSV's time column)

    @property
    def N(self):
        return self.z.shape[0]

    @cached_property
    def patterns(self):
        """:func:`measurement_patterns` of the mask, computed once per maneuver."""
        return measurement_patterns(self.mask)


def measurement_patterns(mask):
    """(pattern index per sample, −1 where nothing is measured; the distinct masks)."""
    if mask.all():
        return np.zeros(mask.shape[0], dtype=np.int64), np.ones((1, mask.shape[1]), bool)
    uniq, inv = np.unique(mask, axis=0, return_inverse=True)
    inv = inv.reshape(-1).astype(np.int64)
    inv[~uniq.any(axis=1)[inv]] = -1
    return inv, uniq


@dataclass(frozen=True)
class Dataset:
    """Several maneuvers sharing θ, with weights α_j (paper eq. 37)."""
    maneuvers: tuple
    weights: tuple

    @classmethod
    def of(cls, maneuvers, weights=None):
        maneuvers = tuple(maneuvers)
        weights = tuple(float(w) for w in weights) if weights else (1.0,) * len(maneuvers)
        if len(weights) != len(maneuvers):
            raise InputError("option", "--weight", f"{len(weights)} weights for "
                             f"{len(maneuvers)} data files")
        if not all(w > 0 and w < float("inf") for w in weights):
            raise InputError("option", "--weight", "weights must be positive and finite")
        return cls(maneuvers, weights)


def make_maneuver(u, z, name="maneuver"):
    """Maneuver from arrays; NaN entries of z are missing measurements."""
    z = np.array(z, dtype=float, ndmin=2)
    mask = np.isfinite(z)
    return Maneuver(np.ascontiguousarray(np.array(u, dtype=float).reshape(z.shape[0], -1)),
                    np.ascontiguousarray(np.where(mask, z, 0.0)), mask, name)


def _cell(path, row, col, text, allow_missing):
    text = text.strip()
    if text == "" or text.lower() == "nan":
        if allow_missing:
            return math.nan
        raise InputError(path, col, f"row {row}: empty or NaN (inputs must be finite)")
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, col, f"row {row}: not a number: {text[:40]!r}") from None
    if not math.isfinite(value):
        raise InputError(path, col, f"row {row}: not finite: {text[:40]!r}")
    return value


def _read_rows(path):
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(path, "", f"not a CSV text file: {exc}") from None
    # blank lines go; a row of empty cells stays (missing measurements keep their place)
    rows = [r for r in rows if not (len(r) <= 1 and not "".join(r).strip())]
    if not rows:
        raise InputError(path, "", "empty file (no header)")
    header = [h.strip() for h in rows[0]]
    body = rows[1:]
    if not body:
        raise InputError(path, "", "no data rows after the header")
    return header, body


def measured_inputs(model):
    """The inputs the data files hold: the model's inputs without the constant ones the
    loader adds (``[data] offsets``)."""
    synthetic = getattr(model, "data", {}).get("synthetic", ())
    return tuple(n for n in model.inputs if n not in synthetic)


def _check_time(path, t, dt):
    if len(t) > 1:
        steps = np.diff(t)
        if np.any(np.abs(steps - dt) > 1e-6 * dt):
            k = int(np.argmax(np.abs(steps - dt)))
            raise InputError(path, "time", f"step {steps[k]:g} s at row {k + 3} differs "
                             f"from dt = {dt:g} s")


def read_csv(path, model):
    """One maneuver as recorded (its u holds the :func:`measured_inputs`), before the model
    file's delays and detrending (:func:`prepare`)."""
    path = Path(path)
    header, body = _read_rows(path)
    for name in list(measured_inputs(model)) + list(model.outputs):
        if name not in header:
            raise InputError(path, name, "column missing")
    if len(set(header)) != len(header):
        raise InputError(path, "header", "column names repeat")
    for i, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise InputError(path, "", f"row {i}: {len(r)} cells, header has {len(header)}")
    col = {h: j for j, h in enumerate(header)}

    def column(name, allow_missing):
        return np.array([_cell(path, i, name, r[col[name]], allow_missing)
                         for i, r in enumerate(body, start=2)])

    inputs = measured_inputs(model)
    u = np.column_stack([column(n, False) for n in inputs]) if inputs else \
        np.zeros((len(body), 0))
    z = np.column_stack([column(n, True) for n in model.outputs])
    t0 = 0.0
    if "time" in col:
        t = column("time", False)
        _check_time(path, t, model.dt)
        t0 = float(t[0])
    man = make_maneuver(u, z, name=path.stem)
    return Maneuver(man.u, man.z, man.mask, man.name, t0=t0)


def load_csv(path, model):
    """Read one maneuver for ``model`` (columns named as its inputs and outputs), with the
    model file's input delays and detrending applied (:func:`prepare`)."""
    return prepare(model, read_csv(path, model), source=path)


def read_frame(frame, model, name="maneuver"):
    """One maneuver from a pandas DataFrame (columns as a CSV file's; ``name`` names it in
    error messages and results), as recorded — the checks of :func:`read_csv`."""
    columns = [str(c).strip() for c in frame.columns]
    if len(set(columns)) != len(columns):
        raise InputError(name, "header", "column names repeat")
    if len(frame) == 0:
        raise InputError(name, "", "no data rows")
    data = dict(zip(columns, (frame[c] for c in frame.columns)))

    def column(col, allow_missing):
        if col not in data:
            raise InputError(name, col, "column missing")
        try:
            v = np.asarray(data[col].to_numpy(), dtype=float)
        except (TypeError, ValueError):
            raise InputError(name, col, "not a number (a non-numeric cell)") from None
        bad = np.isinf(v) if allow_missing else ~np.isfinite(v)
        if bad.any():
            k = int(np.argmax(bad))
            what = "not finite" if allow_missing else "empty, NaN or infinite (inputs must " \
                                                       "be finite)"
            raise InputError(name, col, f"row {k}: {what}: {v[k]!r}")
        return v

    inputs = measured_inputs(model)
    u = np.column_stack([column(n, False) for n in inputs]) if inputs else \
        np.zeros((len(frame), 0))
    z = np.column_stack([column(n, True) for n in model.outputs])
    t0 = 0.0
    if "time" in data:
        t = column("time", False)
        _check_time(name, t, model.dt)
        t0 = float(t[0])
    man = make_maneuver(u, z, name=name)
    return Maneuver(man.u, man.z, man.mask, man.name, t0=t0)


def model_inputs(model, u, source="<data>"):
    """The inputs as the model sees them, from the recorded ones (columns
    :func:`measured_inputs`): input i delayed by its ``delay`` d_i (u_{k−d}; the first d
    samples repeat the first recorded value), the constant inputs appended (ones)."""
    u = np.asarray(u, dtype=float)
    N = u.shape[0]
    delay = getattr(model, "delay", {})
    cols = {}
    for j, name in enumerate(measured_inputs(model)):
        c = u[:, j]
        d = delay.get(name, 0)
        if d:
            if d >= N:
                raise InputError(source, f"delay.{name}", f"{d} samples: not shorter than "
                                 f"the record ({N} samples)")
            c = np.concatenate([np.full(d, c[0]), c[:N - d]])
        cols[name] = c
    if not model.inputs:
        return np.zeros((N, 0))
    return np.ascontiguousarray(np.column_stack([cols[n] if n in cols else np.ones(N)
                                                 for n in model.inputs]))


def _trend(values, present, t, how):
    """(offset at t = 0, slope per second) fitted to the present values."""
    v, tt = values[present], t[present]
    if not v.size:
        return 0.0, 0.0
    if how == "linear" and v.size > 1 and np.ptp(tt) > 0:
        slope, offset = np.polyfit(tt, v, 1)
        return float(offset), float(slope)
    return float(np.mean(v)), 0.0


def detrend(model, u, z, mask, dt):
    """``[data] detrend`` on one record (u as the model sees it, z with its mask): each
    input and output not in ``keep`` (and not a constant input) minus its mean ("mean") or
    its least-squares line in time ("linear"; t from the first sample), over the present
    samples. Returns (u, z, removed {signal: {"offset", "slope"}})."""
    spec = getattr(model, "data", {})
    how = spec.get("detrend", "none")
    if how == "none":
        return u, z, {}
    keep = set(spec.get("keep", ())) | set(spec.get("synthetic", ()))
    t = np.arange(z.shape[0]) * dt
    u, z = u.copy(), z.copy()
    removed = {}
    for j, name in enumerate(model.inputs):
        if name not in keep:
            off, slope = _trend(u[:, j], np.ones(u.shape[0], bool), t, how)
            u[:, j] -= off + slope * t
            removed[name] = {"offset": off, "slope": slope}
    for i, name in enumerate(model.outputs):
        if name not in keep:
            off, slope = _trend(z[:, i], mask[:, i], t, how)
            z[:, i] = np.where(mask[:, i], z[:, i] - (off + slope * t), 0.0)
            removed[name] = {"offset": off, "slope": slope}
    return u, z, removed


def prepare(model, maneuver, source="<data>"):
    """A recorded maneuver (u over the :func:`measured_inputs`) as every method sees it:
    inputs delayed and completed (:func:`model_inputs`), then detrended (:func:`detrend`)."""
    u = model_inputs(model, maneuver.u, source)
    u, z, removed = detrend(model, u, maneuver.z, maneuver.mask, model.dt)
    return Maneuver(np.ascontiguousarray(u), np.ascontiguousarray(z), maneuver.mask,
                    maneuver.name, removed=removed, t0=maneuver.t0)


def write_csv(path, model, maneuver, dt=None):
    """Write a maneuver as CONTRACT §2 (time column, inputs, outputs; missing cells empty)."""
    dt = model.dt if dt is None else dt
    inputs = measured_inputs(model)
    u = maneuver.u
    if u.shape[1] != len(inputs):   # a maneuver as the model sees it: drop constant inputs
        u = u[:, [model.inputs.index(n) for n in inputs]]
    header = ["time"] + list(inputs) + list(model.outputs)
    lines = [",".join(header)]
    for k in range(maneuver.N):
        cells = [f"{maneuver.t0 + k * dt:.6g}"] + [repr(float(v)) for v in u[k]]
        cells += [repr(float(v)) if ok else "" for v, ok in zip(maneuver.z[k], maneuver.mask[k])]
        lines.append(",".join(cells))
    atomic_write(path, "\n".join(lines) + "\n")


def atomic_write(path, text):
    """Write ``text`` to ``path`` through a temporary file and a rename (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a results file is for reading
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
