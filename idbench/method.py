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
import math
import os
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from .errors import InputError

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
    "tol": Option(float, None, "relative change of J that ends the iterations (stop=paper: "
                                 "default J unchanged in four significant digits; "
                                 "stop=optimal: default 1e-12, then the optimality test)"),
    "stop": Option(str, "optimal", "when to stop: 'optimal' — the remaining Newton step is "
                   "below 1e-3 CRB in every parameter (converged means optimal); 'paper' — J "
                   "unchanged in four significant digits (the paper's rule, or tol)",
                   ("optimal", "paper")),
}


class Method:
    """Base class: subclasses set ``name``, ``summary``, ``options`` and either declare an
    objective and a driver (``objective(problem, options)`` → :class:`idbench.driver.Objective`,
    ``driver = "quasi-newton" | "gauss-newton"``) or implement ``fit`` themselves."""
    name = ""
    summary = ""
    options: dict = {}
    requires: tuple = ()   # importable modules the method needs
    driver: str | None = None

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
                from .model import did_you_mean
                raise InputError("option", key, f"unknown option for {self.name} "
                                 f"(known: {', '.join(sorted(spec))}){did_you_mean(key, spec)}")
            out[key] = value if not isinstance(value, str) else spec[key].parse(key, value)
        if out["max_iter"] is not None and out["max_iter"] < 0:
            raise InputError("option", "max_iter", "must be ≥ 0")
        if out["tol"] is not None and not out["tol"] > 0:
            raise InputError("option", "tol", "must be positive")
        return out

    def objective(self, problem, options):
        raise NotImplementedError(f"{self.name} declares no objective")

    def fit(self, problem, options):
        """The whole identification: the declared driver on the declared objective."""
        from .driver import drive
        return drive(self, self.objective(problem, options), options)

    def evaluate(self, problem, theta, options):
        """One cost-and-gradient evaluation at θ (what the benchmark times as a gradient):
        (J, ∇J), or (inf, None) where the objective cannot be computed."""
        from .driver import safely
        obj = self.objective(problem, options)
        theta = np.asarray(theta, dtype=float)
        pt = safely(obj.evaluate, obj.full(theta), False)
        if pt is None or not np.isfinite(pt.cost):
            return math.inf, None
        return pt.cost, pt.gradient[:theta.size]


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


def load_file(path):
    """Import a plug-in file by path under a private module name (nothing is installed)."""
    path = Path(path)
    mod_name = f"_idbench_plugin_{path.stem}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[mod_name]
        raise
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


def _entry(cls, origin):
    reason = _check_requires(cls)
    return Entry(cls.name, origin, None if reason else cls, reason)


def _file_entries(path):
    """The methods a plug-in file defines; a file that fails to load is one unavailable
    entry named after the file, and a warning on stderr (never an error of the caller)."""
    try:
        return [_entry(cls, str(path)) for cls in _classes(load_file(path))]
    except Exception as exc:  # a broken plug-in file must not break idbench
        print(f"idbench: warning: plug-in {path} not loaded: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return [Entry(path.stem, str(path), None, f"import failed: {exc}")]


_REGISTRY = None


def registry():
    """All methods by name: entry points of the group ``idbench.methods`` (the shipped
    methods are registered there by idbench's own pyproject), then the ``*.py`` files of the
    folders on ``IDBENCH_METHODS`` (not ``_*`` or ``template_*``); a later one replaces an
    earlier one of the same name."""
    global _REGISTRY
    if _REGISTRY is not None:
        return _REGISTRY
    found = {}
    for ep in metadata.entry_points(group="idbench.methods"):
        try:
            cls = ep.load()
        except Exception as exc:  # a broken third-party plug-in must not break idbench
            found[ep.name] = Entry(ep.name, f"entry point {ep.value}", None, f"load failed: {exc}")
            continue
        found[cls.name] = _entry(cls, f"entry point {ep.value}")
    for folder in [Path(p) for p in os.environ.get("IDBENCH_METHODS", "").split(os.pathsep) if p]:
        for path in sorted(folder.glob("*.py")):
            if not path.name.startswith(("_", "template_")):
                for e in _file_entries(path):
                    old = found.get(e.name)
                    if old is not None and old.origin.startswith("entry point idbench.methods."):
                        print(f"idbench: warning: plug-in {path} replaces idbench's own method "
                              f"{e.name!r} (rename it to compare the two)", file=sys.stderr)
                    found[e.name] = e
    _REGISTRY = found
    return found


def get_method(name):
    """An instance of the method ``name``; InputError if unknown or unavailable."""
    if name.endswith(".py"):
        if not Path(name).is_file():
            raise InputError("option", "--method", f"no such plug-in file {name!r}")
        entries = [e for e in _file_entries(Path(name))]
        if len(entries) != 1:
            raise InputError("option", "--method", f"{name} must define exactly one method "
                             f"(found {len(entries)})")
        entry = entries[0]
    else:       # "BASE/LABEL": method BASE under a label of the benchmark's (own options)
        entry = registry().get(name.split("/", 1)[0])
    if entry is None:
        from .model import did_you_mean
        names = sorted(k for k, e in registry().items() if e.cls)
        raise InputError("option", "--method", f"unknown method {name!r} (known: "
                         f"{', '.join(names)}){did_you_mean(name.split('/', 1)[0], names)}")
    if entry.cls is None:
        raise InputError("option", "--method", f"{name} is unavailable: {entry.reason}")
    return entry.cls()


def _values(opt):
    """An option's values for the docs, the default first."""
    def show(v):
        if v is None:
            return "unset"
        return '`""`' if v == "" else f"`{str(v).lower() if isinstance(v, bool) else v}`"
    if opt.kind is bool:
        others = [not opt.default]
    elif opt.choices:
        others = [c for c in opt.choices if c != opt.default]
    else:
        others = []
        kind = {int: "an integer", float: "a number", str: "text"}[opt.kind]
        return " \\| ".join([show(opt.default), kind]) if opt.default is not None else \
            f"unset \\| {kind}"
    return " \\| ".join(show(v) for v in [opt.default, *others])


def shipped_methods():
    """{name: class} of the methods idbench itself registers (its entry points whose
    module is in idbench.methods), loaded whether or not their optional requirements are
    installed: their declarations, not their availability."""
    found = {}
    for ep in metadata.entry_points(group="idbench.methods"):
        if ep.value.startswith("idbench.methods."):
            cls = ep.load()
            found[cls.name] = cls
    return found


def options_table(names):
    """The markdown table of docs/cli.md "Method options": the common options, then each
    shipped method's own, from their declarations (type, default first, choices, doc)."""
    classes = shipped_methods()
    rows = ["| method | option | values (default first) | meaning |", "|---|---|---|---|"]

    def add(label, options):
        for i, (key, opt) in enumerate(options.items()):
            doc = opt.doc.replace("|", "\\|").replace("*", "\\*")
            rows.append(f"| {label if i == 0 else ''} | `{key}` | {_values(opt)} | {doc} |")
    add("every method", COMMON_OPTIONS)
    for name in names:
        options = classes[name].options
        if options:
            add(f"`{name}`", options)
        else:
            rows.append(f"| `{name}` | — | — | the common options only |")
    return "\n".join(rows) + "\n"
