"""Data files (CONTRACT §2): one CSV per maneuver, and the multi-maneuver Dataset."""
from __future__ import annotations

import csv
import math
import os
import tempfile
from dataclasses import dataclass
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


def load_csv(path, model):
    """Read one maneuver for ``model`` (columns named as its inputs and outputs)."""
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
    for name in list(model.inputs) + list(model.outputs):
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

    u = np.column_stack([column(n, False) for n in model.inputs]) if model.inputs else \
        np.zeros((len(body), 0))
    z = np.column_stack([column(n, True) for n in model.outputs])
    if "time" in col:
        t = column("time", False)
        if len(t) > 1:
            steps = np.diff(t)
            if np.any(np.abs(steps - model.dt) > 1e-6 * model.dt):
                k = int(np.argmax(np.abs(steps - model.dt)))
                raise InputError(path, "time", f"step {steps[k]:g} s at row {k + 3} differs "
                                 f"from dt = {model.dt:g} s")
    return make_maneuver(u, z, name=path.stem)


def write_csv(path, model, maneuver, dt=None):
    """Write a maneuver as CONTRACT §2 (time column, inputs, outputs; missing cells empty)."""
    dt = model.dt if dt is None else dt
    header = ["time"] + list(model.inputs) + list(model.outputs)
    lines = [",".join(header)]
    for k in range(maneuver.N):
        cells = [f"{k * dt:.6g}"] + [repr(float(v)) for v in maneuver.u[k]]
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
