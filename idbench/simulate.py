"""Scenarios: a model file plus what it takes to simulate it (truth, inputs, noise, seeds),
and variants that change only what the identification assumes (e.g. a wrong Q)."""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import Dataset, make_maneuver, measured_inputs, model_inputs, prepare
from .errors import InputError, quote

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"   # shipped scenario files


# -- input designs ------------------------------------------------------------------------

def input_design(spec, N, where):
    """One input channel: doublet, 3211, step, pulse, sweep, random-steps (±amplitude held
    ``width`` samples, signs drawn with the design's own ``seed``), zero or explicit values."""
    if not isinstance(spec, dict) or "design" not in spec:
        raise InputError(where, "design", "an input needs a 'design'")
    kind = spec["design"]
    amp = float(spec.get("amplitude", 1.0))
    start = min(int(spec.get("start", 0)), N)   # a pattern past the record is cut
    u = np.zeros(N)
    if kind == "zero":
        return u
    if kind == "values":
        vals = np.asarray(spec["values"], dtype=float)
        u[start:start + vals.size] = vals[:max(N - start, 0)]
        return u
    if kind == "doublet":
        w = int(spec.get("width", 10))
        pattern = [(w, 1.0), (w, -1.0)]
    elif kind == "3211":
        w = int(spec.get("width", 1))
        pattern = [(3 * w, 1.0), (2 * w, -1.0), (w, 1.0), (w, -1.0)]
    elif kind == "step":
        pattern = [(N - start, 1.0)]
    elif kind == "pulse":
        pattern = [(int(spec.get("width", 1)), 1.0)]
    elif kind == "random-steps":
        w = max(int(spec.get("width", 10)), 1)
        rng = np.random.default_rng(int(spec.get("seed", 0)))
        signs = rng.choice([-1.0, 1.0], size=(N - start) // w + 1)
        u[start:] = amp * np.repeat(signs, w)[:N - start]
        return u
    elif kind == "sweep":
        t = np.arange(N - start)
        f0, f1 = float(spec.get("f0", 0.01)), float(spec.get("f1", 0.2))
        phase = 2 * math.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / max(N - start, 1))
        u[start:] = amp * np.sin(phase)
        return u
    else:
        raise InputError(where, "design", f"unknown input design {quote(kind)}")
    k = start
    for length, sign in pattern:
        u[k:k + length] = sign * amp
        k += length
    return u


# -- scenarios ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Scenario:
    """A scenario document; ``model(variant)`` is what identification assumes."""
    name: str
    path: str
    doc: dict

    @property
    def variants(self):
        return tuple(self.doc.get("variants", {}) or {"default": {}})

    @property
    def truth(self):
        from .model import model_from_dict
        return model_from_dict(self.doc, self.path)

    def model(self, variant=None):
        from .model import model_from_dict
        return model_from_dict(self.settings(variant), self.path)

    def settings(self, variant=None):
        """The scenario document with the variant's overrides merged in."""
        doc = copy.deepcopy(self.doc)
        if variant:
            _merge(doc, self.doc.get("variants", {}).get(variant, {}))
        return doc

    def simulate(self, seed=None, which="maneuvers", raw=False):
        """Dataset simulated from the truth (θ_true, the file's Q and R), seeded.
        ``which``: "maneuvers" (identification) or "validation" (held-out records, seeded
        apart from the identification ones). The model sees each input through its
        ``delay`` (and the constant inputs of ``[data] offsets``); the records come back
        as every method sees them — delayed and detrended as loading a CSV file would —
        or, with ``raw``, as recorded (what ``idbench simulate`` writes). A file in which
        no parameter has a ``true`` value (a fitted model file) simulates at the
        ``initial`` values."""
        from .scenario import check_simulation
        truth = check_simulation(self)      # every field checked before anything runs
        sim = self.doc.get("simulation", {})
        seed = int(sim.get("seed", 0) if seed is None else seed)
        theta = truth.theta_true
        if theta is None:
            if any(par.true is not None for par in truth.parameters):
                raise InputError(self.path, "parameters", "every parameter needs a 'true' "
                                 "value (or none: then the initial values are simulated)")
            theta = truth.theta0
        system = truth.system(theta)
        mans = sim.get(which) or ([{"name": "maneuver"}] if which == "maneuvers" else [])
        stream = 0 if which == "maneuvers" else 1000
        recorded = measured_inputs(truth)
        out = []
        for j, spec in enumerate(mans):
            N = int(spec.get("samples", sim.get("samples", 100)))
            u = np.column_stack([input_design(spec.get("inputs", {}).get(name, {"design": "zero"}),
                                              N, self.path) for name in recorded]) \
                if recorded else np.zeros((N, 0))
            x0 = np.asarray(spec.get("initial_state", sim.get("initial_state", truth.x0)), float)
            rng = np.random.default_rng(np.random.SeedSequence([seed, stream + j]))
            z = simulate_outputs(system, model_inputs(truth, u, self.path), x0, rng)
            for k in spec.get("unmeasured", sim.get("unmeasured", [])):
                z[k, :] = np.nan
            man = make_maneuver(u, z, name=spec.get("name", f"maneuver{j + 1}"))
            out.append(man if raw else prepare(truth, man, self.path))
        weights = [float(s.get("weight", 1.0)) for s in mans]
        return Dataset.of(out, weights) if out else None


def simulate_outputs(system, u, x0, rng):
    """z_k = H x_k + D u_k + v_k with x_{k+1} = Φx_k + Γu u_k + Γw w_k (docs/methods.md);
    ``rng`` None: the deterministic response (w = v = 0)."""
    N = u.shape[0]
    n, q, m = system.Phi.shape[0], system.Gamma_w.shape[1], system.H.shape[0]
    if rng is None:
        w, v = np.zeros((N, q)), np.zeros((N, m))
    else:
        Lq = np.linalg.cholesky(system.Q) if q else np.zeros((0, 0))
        Lr = np.linalg.cholesky(system.R)
        w = rng.standard_normal((N, q)) @ Lq.T
        v = rng.standard_normal((N, m)) @ Lr.T
    from .kernels import simulate_states      # numba: imported on first use (cli startup)
    f = lambda a: np.ascontiguousarray(a, dtype=float)
    u = f(u).reshape(N, system.Gamma_u.shape[1])
    x = np.empty((N, n))
    if N:
        simulate_states(f(system.Phi), f(system.Gamma_u), f(system.Gamma_w), u, f(w),
                        f(x0).reshape(n), x)
    return x @ system.H.T + u @ system.D.T + v


def _merge(doc, overrides):
    for key, val in overrides.items():
        if isinstance(val, dict) and isinstance(doc.get(key), dict):
            _merge(doc[key], val)
        else:
            doc[key] = val


def find_scenario(name):
    """A scenario by name (scenarios/NAME.toml) or path; its ``path`` is absolute, so that
    whoever loads it again (a worker process, a dask worker) reads the same file."""
    from .model import parse_toml
    path = Path(name)
    if not path.suffix and (SCENARIO_DIR / f"{name}.toml").exists():
        path = SCENARIO_DIR / f"{name}.toml"
    if not path.is_file():
        raise InputError(name, "", f"no such scenario (known: {', '.join(list_scenarios())})")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, "", "not UTF-8 text") from None
    doc = parse_toml(path, text)
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name.strip() or not name.isprintable():
        raise InputError(path, "name", f"must be a non-empty one-line string, got "
                         f"{quote(name)}")
    return Scenario(name, str(path.resolve()), doc)


def list_scenarios():
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


# -- writing model files ------------------------------------------------------------------

def toml_dumps(doc):
    """A small TOML writer for model documents (scalars, arrays, nested tables)."""
    lines, tables = [], []
    for key, val in doc.items():
        if isinstance(val, dict):
            tables.append((key, val))
        else:
            lines.append(f"{_key(key)} = {_value(val)}")
    for key, val in tables:
        lines.append("")
        lines.append(f"[{_key(key)}]")
        for k, v in val.items():
            lines.append(f"{_key(k)} = {_value(v)}")
    return "\n".join(lines) + "\n"


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+", re.ASCII)


def _string(v):
    """A TOML basic string: backslash, quote and every control character escaped."""
    out = []
    for c in v:
        if c == "\\" or c == '"':
            out.append("\\" + c)
        elif c in "\n\t\r":
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}[c])
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _key(k):
    k = str(k)
    return k if _BARE_KEY.fullmatch(k) else _string(k)


def _value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def model_document(scenario, variant=None):
    """The model file a user would write for this scenario (its simulation keys dropped)."""
    doc = copy.deepcopy(scenario.doc)
    if variant:
        _merge(doc, doc.get("variants", {}).get(variant, {}))
    for key in ("simulation", "variants", "bench", "fit"):
        doc.pop(key, None)
    return doc


def fix_parameters(doc, keep):
    """A copy of a model document in which only the parameters ``keep`` stay free; every
    other parameter is replaced by its start value in the matrix entries (exactly)."""
    from .expr import Expr
    doc = copy.deepcopy(doc)
    pars = doc["parameters"]
    fixed = {k: float(v["initial"]) for k, v in pars.items() if k not in keep}

    def number(match):
        name = match.group(0)
        return f"({fixed[name]!r})" if name in fixed else name

    for mat in doc.get("matrices", {}).values():
        for row in mat:
            for j, entry in enumerate(row):
                if isinstance(entry, str):
                    ex = Expr(entry)
                    if not ex.names & set(keep):
                        row[j] = ex.evaluate(fixed)[0]
                    else:
                        row[j] = re.sub(r"(?<![0-9.])[A-Za-z_][A-Za-z_0-9]*", number, entry)
    doc["parameters"] = {k: v for k, v in pars.items() if k in keep}
    return doc
