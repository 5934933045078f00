"""Data files (docs/data-files.md): one CSV per maneuver, and the multi-maneuver Dataset."""
from __future__ import annotations

import csv
import math
import os
import stat
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from io import StringIO
from pathlib import Path

import numpy as np

from .errors import InputError, quote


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


# -- reading -----------------------------------------------------------------------------
# A cell is a number written with ASCII digits (`1`, `-0.5`, `2.5e-3`, `.5`; spaces around
# allowed), or missing: empty, or NaN in any spelling and sign (`nan`, `NaN`, `-nan`,
# `+NAN`) — a missing measurement in an output column, an error in an input or time column.
# Infinite values, `_` digit separators, non-ASCII digits or spaces, and magnitudes above
# MAX_MAGNITUDE (their squares would overflow the cost) are errors (docs/data-files.md §2).

MAX_MAGNITUDE = 1e100
STEP_TOLERANCE = 0.05    # |t_{k+1} − t_k − dt| ≤ 0.05·dt at every step …
DRIFT_TOLERANCE = 0.5    # … and |t_k − t_0 − k·dt| ≤ 0.5·dt at every sample
CHUNK = 65536            # rows converted at a time (bounded memory for long records)


def _plain(text):
    return text.isascii() and "_" not in text


def _bad_cell(path, row, col, text, allow_missing):
    """The InputError for one cell that failed the fast conversion."""
    shown = repr(text.strip()[:40])
    stripped = text.strip()
    if not _plain(text):
        raise InputError(path, col, f"row {row}: not a number: {shown} (ASCII digits only, "
                         "no '_' separators)")
    try:
        value = float(stripped) if stripped else math.nan
    except ValueError:
        raise InputError(path, col, f"row {row}: not a number: {shown}") from None
    if math.isnan(value):
        if allow_missing:
            return
        raise InputError(path, col, f"row {row}: empty or NaN (inputs must be finite)")
    if math.isinf(value):
        raise InputError(path, col, f"row {row}: not finite: {shown}")
    if abs(value) > MAX_MAGNITUDE:
        raise InputError(path, col, f"row {row}: {shown} is too large (|value| ≤ "
                         f"{MAX_MAGNITUDE:g}: its square would overflow the cost)")


def convert_cells(path, col, cells, allow_missing, first_row=2):
    """Float array of a column's cells (rows numbered from ``first_row``): NaN where a cell
    is missing (``allow_missing``), else an :class:`InputError` naming the file, the
    column and the row of the first bad cell."""
    if allow_missing:
        cells = [c if c and not c.isspace() else "nan" for c in cells]
    values = None
    if _plain("".join(cells)):
        try:
            values = np.array(cells, dtype=float)
        except ValueError:
            values = None
    if values is not None:
        bad = np.isinf(values) | (np.abs(values) > MAX_MAGNITUDE)
        if not allow_missing:
            bad |= np.isnan(values)
        if not bad.any():
            return values
    for k, text in enumerate(cells):     # the slow path names the first bad cell
        _bad_cell(path, first_row + k, col, text, allow_missing)
    return np.array([float(c.strip() or "nan") for c in cells])


def _blank(row):
    return len(row) <= 1 and not "".join(row).strip()


SEPARATORS = {";": "semicolons", "\t": "tabs", "|": "vertical bars"}


def _not_comma_separated(path, header):
    """InputError when a one-column header holds another separator (a CSV file written
    with semicolons or tabs: its columns would be 'missing')."""
    if len(header) == 1:
        for sep, what in SEPARATORS.items():
            if sep in header[0]:
                raise InputError(path, "header", f"not comma-separated: the header "
                                 f"{quote(header[0], 60)} is one column with {what} in it; "
                                 "idbench reads columns separated by commas")


def read_columns(path, required, missing_ok=(), optional=()):
    """{name: float array} of the columns ``required`` (and ``optional`` ones present) of
    a CSV file, read in chunks of :data:`CHUNK` rows; columns in ``missing_ok`` may have
    missing cells (NaN). Blank lines are dropped (a row of empty cells stays: rows are
    numbered after dropping them, the header being row 1)."""
    path = Path(path)
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror or exc}") from None
    try:
        with fh:
            reader = csv.reader(fh)
            header = None
            for row in reader:
                if not _blank(row):
                    header = [h.strip() for h in row]
                    break
            if header is None:
                raise InputError(path, "", "empty file (no header)")
            for name in required:
                if name not in header:
                    _not_comma_separated(path, header)
                    raise InputError(path, name, "column missing")
            if len(set(header)) != len(header):
                raise InputError(path, "header", "column names repeat")
            wanted = list(required) + [n for n in optional if n in header]
            index = {n: header.index(n) for n in wanted}
            width, chunk, parts, count = len(header), [], {n: [] for n in wanted}, 0

            def flush():
                first = count - len(chunk) + 2
                for n, j in index.items():
                    parts[n].append(convert_cells(path, n, [r[j] for r in chunk],
                                                  n in missing_ok, first))
                chunk.clear()

            for row in reader:
                if len(row) != width:
                    if _blank(row):
                        continue
                    raise InputError(path, "", f"row {count + 2}: {len(row)} cells, header "
                                     f"has {width}")
                chunk.append(row)
                count += 1
                if len(chunk) >= CHUNK:
                    flush()
            if chunk:
                flush()
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(path, "", f"not a CSV text file: {str(exc)[:80]}") from None
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror or exc}") from None
    if count == 0:
        raise InputError(path, "", "no data rows after the header")
    return {n: np.concatenate(p) if len(p) > 1 else p[0] for n, p in parts.items()}


def measured_inputs(model):
    """The inputs the data files hold: the model's inputs without the constant ones the
    loader adds (``[data] offsets``)."""
    synthetic = getattr(model, "data", {}).get("synthetic", ())
    return tuple(n for n in model.inputs if n not in synthetic)


def check_time(path, t, dt):
    """The ``time`` column against the model's dt: every step within
    :data:`STEP_TOLERANCE`·dt of dt, and every t_k within :data:`DRIFT_TOLERANCE`·dt of
    t_0 + k·dt (millisecond-rounded 30 Hz or 50 Hz stamps pass; a missing sample or a
    wrong rate does not)."""
    if len(t) < 2:
        return
    steps = np.diff(t)
    off = np.abs(steps - dt) > STEP_TOLERANCE * dt
    if off.any():
        k = int(np.argmax(off))
        raise InputError(path, "time", f"step {steps[k]:.6g} s at row {k + 3} differs from "
                         f"dt = {dt:.6g} s (by more than {STEP_TOLERANCE:g}·dt)")
    drift = t - t[0] - np.arange(t.size) * dt
    far = np.abs(drift) > DRIFT_TOLERANCE * dt
    if far.any():
        k = int(np.argmax(far))
        raise InputError(path, "time", f"row {k + 2}: t = {t[k]:.10g} s is {drift[k]:+.3g} s "
                         f"from t0 + k·dt (more than dt/2; dt = {dt:.6g} s): the steps drift")


def read_csv(path, model):
    """One maneuver as recorded (its u holds the :func:`measured_inputs`), before the model
    file's delays and detrending (:func:`prepare`)."""
    path = Path(path)
    inputs = measured_inputs(model)
    cols = read_columns(path, list(inputs) + list(model.outputs),
                        missing_ok=set(model.outputs), optional=["time"])
    N = cols[model.outputs[0]].size
    u = np.column_stack([cols[n] for n in inputs]) if inputs else np.zeros((N, 0))
    z = np.column_stack([cols[n] for n in model.outputs])
    t0 = 0.0
    if "time" in cols:
        check_time(path, cols["time"], model.dt)
        t0 = float(cols["time"][0])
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
        raw = data[col].to_numpy()
        if raw.dtype == object and any(isinstance(x, str) for x in raw):
            # text cells follow the CSV rules (ASCII digits, NaN missing, …); rows from 0
            return convert_cells(name, col, ["" if x is None else str(x) for x in raw],
                                 allow_missing, first_row=0)
        try:
            v = np.asarray(raw, dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise InputError(name, col, "not a number (a non-numeric cell)") from None
        bad = np.isinf(v) | (np.abs(v) > MAX_MAGNITUDE)
        if not allow_missing:
            bad |= np.isnan(v)
        if bad.any():
            k = int(np.argmax(bad))
            what = ("empty, NaN or infinite (inputs must be finite)" if not np.isfinite(v[k])
                    and not allow_missing else "not finite" if not np.isfinite(v[k]) else
                    f"too large (|value| ≤ {MAX_MAGNITUDE:g})")
            raise InputError(name, col, f"row {k}: {what}: {v[k]!r}")
        return v

    inputs = measured_inputs(model)
    u = np.column_stack([column(n, False) for n in inputs]) if inputs else \
        np.zeros((len(frame), 0))
    z = np.column_stack([column(n, True) for n in model.outputs])
    t0 = 0.0
    if "time" in data:
        t = column("time", False)
        check_time(name, t, model.dt)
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


def exact_times(t0, dt, N):
    """The time stamps t_k = t0 + k·dt, k = 0 … N−1, as decimal strings computed exactly
    from the shortest decimals of t0 and dt (``repr``: what the model file states), in
    integer arithmetic — no accumulated rounding, no digits lost (0.05 s gives 0, 0.05,
    0.1, 0.15, …; 1/30 s gives 0.03333333333333333·k to the last digit)."""
    from decimal import Decimal
    d, o = Decimal(repr(float(dt))), Decimal(repr(float(t0)))
    places = max(-min(d.as_tuple().exponent, o.as_tuple().exponent, 0), 0)
    step, start = int(d.scaleb(places)), int(o.scaleb(places))
    if places == 0:
        return [str(start + k * step) for k in range(N)]
    out = []
    for k in range(N):
        v = start + k * step
        digits = str(abs(v)).rjust(places + 1, "0")
        frac = digits[-places:].rstrip("0")
        out.append(("-" if v < 0 else "") + digits[:-places] + ("." + frac if frac else ""))
    return out


def write_csv(path, model, maneuver, dt=None):
    """Write a maneuver as docs/data-files.md: a ``time`` column t_k = t_0 + k·dt (exact,
    :func:`exact_times`), the inputs, the outputs in round-trip precision (``repr``),
    missing cells empty, names quoted where they need it (the csv module) — what
    :func:`read_csv` reads back exactly."""
    dt = model.dt if dt is None else dt
    inputs = measured_inputs(model)
    u = maneuver.u
    if u.shape[1] != len(inputs):   # a maneuver as the model sees it: drop constant inputs
        u = u[:, [model.inputs.index(n) for n in inputs]]
    z = np.where(maneuver.mask, maneuver.z, np.nan)
    columns = [u[:, j] for j in range(u.shape[1])] + [z[:, i] for i in range(z.shape[1])]
    text = [exact_times(maneuver.t0, dt, maneuver.N)]
    text += [["" if v != v else repr(v) for v in c.astype(float).tolist()] for c in columns]
    buf = StringIO()
    csv.writer(buf, lineterminator="\n").writerow(["time"] + list(inputs) + list(model.outputs))
    buf.write("\n".join(map(",".join, zip(*text))) + "\n")   # numbers need no quoting
    atomic_write(path, buf.getvalue())


def atomic_write(path, text):
    """Write ``text`` to ``path`` through a temporary file and a rename (never half-written)."""
    path = Path(path)
    try:    # the last guard: never replace a link, a device, a FIFO or a directory
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise InputError(path, "", f"cannot write: {exc.strerror or exc}") from None
    if mode is not None and not stat.S_ISREG(mode):
        raise InputError(path, "", "not a regular file (a link, directory, device or FIFO):"
                         " not replaced")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a results file is for reading
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
