"""Writing results: every CSV table and JSON file idbench produces goes through here.

One primitive underneath, :func:`idbench.data.atomic_write` (a temporary file in the same
folder and a rename: a file is never seen half-written, an interrupted run leaves none).
CSV cells: floats as ``repr`` (exact round trip), NaN as an empty cell, booleans as
``True``/``False``; the files and their columns are described in docs/results.md.
"""
from __future__ import annotations

import csv
import json
import math
from io import StringIO

import numpy as np

from .data import atomic_write

__all__ = ["atomic_write", "cell", "write_table", "write_json", "read_json"]


def cell(v):
    """One CSV cell: floats exact (``repr``), NaN empty, numpy scalars as Python ones."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else repr(float(v))
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_table(path, columns, rows):
    """A CSV file: the header ``columns``, then one line per row (a sequence of cells)."""
    buf = StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([cell(v) for v in row])
    atomic_write(path, buf.getvalue())


def _json_default(v):
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"cannot write {type(v).__name__} to JSON")


def write_json(path, value, indent=None):
    """A JSON file (numpy scalars and arrays as numbers and lists)."""
    atomic_write(path, json.dumps(value, default=_json_default, indent=indent)
                 + ("\n" if indent is not None else ""))


def read_json(path):
    with open(path) as fh:
        return json.load(fh)
