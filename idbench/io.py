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
import os
import stat
import tempfile
from io import StringIO
from pathlib import Path

import numpy as np

from .data import atomic_write
from .errors import InputError

__all__ = ["atomic_write", "cell", "write_table", "write_json", "read_json",
           "check_output_file", "check_output_dir"]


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


# -- where a command may write ---------------------------------------------------------
# Checked before anything is computed (docs/cli.md "Output files"): an output is a regular
# file or a new name in a writable directory; never a symbolic link, a device, a FIFO, a
# directory where a file is expected, nor one of the command's own input files.

VIRTUAL = ("/proc", "/sys")     # kernel file systems: never a place for results


def _kind(mode):
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a file" if stat.S_ISREG(mode) else "not a regular file"


def _resolved(path):
    try:
        return Path(path).resolve()
    except (OSError, RuntimeError):
        return Path(os.path.abspath(path))


def _virtual(path):
    text = str(_resolved(path))
    return any(text == v or text.startswith(v + "/") for v in VIRTUAL)


def _same_file(a, b):
    if _resolved(a) == _resolved(b):
        return True
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def _probe(folder, option, shown):
    """Create and remove a temporary file in ``folder``: writable, or an InputError."""
    if _virtual(folder):
        raise InputError("option", option, f"{shown}: {folder} is a kernel file system "
                         "(/proc, /sys), not a place for results")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".idbench-probe-", suffix=".tmp")
    except OSError as exc:
        raise InputError("option", option, f"{shown}: cannot write in {folder}: "
                         f"{exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(tmp)


def _target(path, option, inputs, shown):
    """The checks on one file the command will (re)place: not a symbolic link, not a
    directory, device, FIFO or socket, not one of the inputs."""
    path = Path(path)
    if path.is_symlink():
        raise InputError("option", option, f"{shown} is a symbolic link (give the file it "
                         "points to, or another name)")
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise InputError("option", option, f"{shown}: {exc.strerror or exc}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InputError("option", option, f"{shown} is {_kind(st.st_mode)}, not a regular "
                         "file")
    for item in inputs:
        if item is not None and Path(item).exists() and _same_file(path, item):
            also = "" if str(item) == shown else f" ({item})"
            raise InputError("option", option, f"{shown} is an input of this command{also}")


def check_output_file(path, option, inputs=()):
    """Refuse, before any work, a FILE output that cannot or must not be written: its
    folder missing, not a directory, not writable or under /proc; the path a symbolic
    link, a directory, a device, a FIFO, or one of ``inputs``. Returns the Path."""
    text = str(path)
    if not text or text.endswith(("/", os.sep)):
        raise InputError("option", option, f"{text!r} is not a file name")
    path = Path(path)
    parent = Path(os.path.abspath(path)).parent
    if not parent.exists():
        raise InputError("option", option, f"{text}: no such directory {parent}")
    if not parent.is_dir():
        raise InputError("option", option, f"{text}: {parent} is not a directory")
    _target(path, option, inputs, text)
    _probe(parent, option, text)
    return path


def check_output_dir(path, option, files=(), inputs=(), patterns=()):
    """Refuse, before any work, a DIR output (created when missing) that cannot be
    written: an existing path that is not a directory or is a symbolic link, a missing one
    whose nearest existing ancestor is not a writable directory, a folder under /proc; and
    every file ``files`` (names inside DIR) the command will write, as
    :func:`check_output_file`, and the existing entries matching ``patterns`` (globs: files
    the command may replace). Returns the Path."""
    text = str(path)
    if not text:
        raise InputError("option", option, "'' is not a directory name")
    path = Path(path)
    if path.is_symlink():
        raise InputError("option", option, f"{text} is a symbolic link (give the directory "
                         "it points to)")
    if path.exists():
        if not path.is_dir():
            try:
                kind = _kind(path.stat().st_mode)
            except OSError:
                kind = "not a directory"
            raise InputError("option", option, f"{text} exists and is {kind}, not a "
                             "directory")
        _probe(path, option, text)
        for name in files:
            _target(path / name, option, inputs, str(path / name))
        for pattern in patterns:
            for entry in sorted(path.glob(pattern)):
                _target(entry, option, inputs, str(entry))
        return path
    ancestor = Path(os.path.abspath(path)).parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError("option", option, f"{text}: {ancestor} is not a directory")
    _probe(ancestor, option, text)
    return path


def save_figure(fig, path, dpi=110):
    """fig as PNG at path, through a temporary file and a rename; the figure is closed."""
    import os
    import tempfile

    import matplotlib.pyplot as plt
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
