"""The method contract, option parsing and the plug-in registry.

A method is a class with a ``name``, a one-line ``summary``, declared ``options`` and

    fit(problem, options) -> FitResult           the whole identification
    evaluate(problem, theta, options) -> (J, ∇J) one cost-and-gradient evaluation

Methods never time themselves and never write files. They are found (like benchopt's
solvers) as ``methods/*.py`` loaded by path under private module names, and as entry
points of the group ``idbench.methods`` in other installed packages.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from .errors import InputError

ROOT = Path(__file__).resolve().parent.parent
METHOD_DIRS = [ROOT / "methods"]


@dataclass(frozen=True)
class Option:
    """A declared option: its type (int, float, bool, str), default, allowed values, doc."""
    kind: type
    default: object
    doc: str = ""
    choices: tuple = ()

    def parse(self, key, text):
        if self.kind is bool:
            low = str(text).lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise InputError("option", key, f"must be true or false, got {text!r}")
            return low in ("true", "1", "yes")
        if self.kind is str:
            value = str(text)
        else:
            try:
                value = self.kind(text)
            except (TypeError, ValueError):
                raise InputError("option", key, f"must be {self.kind.__name__}, "
                                 f"got {text!r}") from None
            if self.kind is float and value != value:
                raise InputError("option", key, "must not be NaN")
        if self.choices and value not in self.choices:
            raise InputError("option", key, f"must be one of {', '.join(map(str, self.choices))}"
                             f", got {text!r}")
        return value


COMMON_OPTIONS = {
    "max_iter": Option(int, 50, "iteration limit"),
    "tol": Option(float, None, "relative change of J that stops; default: the paper's rule "
                                 "(J unchanged in four significant digits)"),
}


class Method:
    """Base class: subclasses set ``name``, ``summary``, ``options`` and implement fit."""
    name = ""
    summary = ""
    options: dict = {}
    requires: tuple = ()   # importable modules the method needs

    def all_options(self):
        return {**COMMON_OPTIONS, **self.options}

    def parse_options(self, pairs):
        """Options from "KEY=VALUE" strings or a dict; unknown keys are an InputError."""
        spec = self.all_options()
        items = pairs.items() if isinstance(pairs, dict) else [_split(p) for p in pairs]
        out = {k: o.default for k, o in spec.items()}
        seen = set()
        for key, value in items:
            if key in seen:
                raise InputError("option", key, "given twice")
            seen.add(key)
            if key not in spec:
                raise InputError("option", key, f"unknown option for {self.name} "
                                 f"(known: {', '.join(sorted(spec))})")
            out[key] = value if not isinstance(value, str) else spec[key].parse(key, value)
        if out["max_iter"] is not None and out["max_iter"] < 0:
            raise InputError("option", "max_iter", "must be ≥ 0")
        if out["tol"] is not None and not out["tol"] > 0:
            raise InputError("option", "tol", "must be positive")
        return out

    def fit(self, problem, options):
        raise NotImplementedError

    def evaluate(self, problem, theta, options):
        raise NotImplementedError


def _split(pair):
    if "=" not in pair:
        raise InputError("option", pair, "must be KEY=VALUE")
    key, value = pair.split("=", 1)
    return key.strip(), value.strip()


@dataclass(frozen=True)
class Entry:
    """A discovered method: its class, or why it is unavailable."""
    name: str
    origin: str
    cls: type | None
    reason: str = ""


def _load_file(path):
    mod_name = f"_idbench_plugin_{path.stem}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    spec.loader.exec_module(module)
    return module


def _classes(module):
    return [obj for obj in vars(module).values()
            if isinstance(obj, type) and issubclass(obj, Method) and obj is not Method
            and obj.__module__ == module.__name__ and obj.name]


def _check_requires(cls):
    for mod in cls.requires:
        if importlib.util.find_spec(mod) is None:
            return f"needs the Python module {mod!r}"
    return ""


_REGISTRY = None


def registry():
    """All methods by name: methods/*.py (not template_*), then entry points."""
    global _REGISTRY
    if _REGISTRY is not None:
        return _REGISTRY
    found = {}
    dirs = list(METHOD_DIRS) + [Path(p) for p in os.environ.get("IDBENCH_METHODS", "").split(
        os.pathsep) if p]
    for folder in dirs:
        for path in sorted(folder.glob("*.py")):
            if path.name.startswith(("_", "template_")):
                continue
            try:
                classes = _classes(_load_file(path))
            except ImportError as exc:
                found[path.stem] = Entry(path.stem, str(path), None, f"import failed: {exc}")
                continue
            for cls in classes:
                reason = _check_requires(cls)
                found[cls.name] = Entry(cls.name, str(path), None if reason else cls, reason)
    for ep in metadata.entry_points(group="idbench.methods"):
        try:
            cls = ep.load()
        except Exception as exc:  # a broken third-party plug-in must not break idbench
            found[ep.name] = Entry(ep.name, f"entry point {ep.value}", None, f"load failed: {exc}")
            continue
        reason = _check_requires(cls)
        found[cls.name] = Entry(cls.name, f"entry point {ep.value}", None if reason else cls,
                                reason)
    _REGISTRY = found
    return found


def get_method(name):
    """An instance of the method ``name``; InputError if unknown or unavailable."""
    entry = registry().get(name)
    if entry is None:
        known = ", ".join(sorted(k for k, e in registry().items() if e.cls))
        raise InputError("option", "--method", f"unknown method {name!r} (known: {known})")
    if entry.cls is None:
        raise InputError("option", "--method", f"{name} is unavailable: {entry.reason}")
    return entry.cls()
