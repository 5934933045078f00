"""Model files (docs/model-files.md): parameterized linear state-space models.

A :class:`Model` maps the parameter vector θ to the discrete matrices of docs/methods.md §1,

    x_{k+1} = Φ x_k + Γu u_k + Γw w_k,   z_k = H x_k + D u_k + v_k,

exactly, with their derivatives. Continuous-time models are discretized by the zero-order
hold of docs/methods.md §1, ``expm([[A, B, B_w], [0, 0, 0], [0, 0, 0]]·dt)``; gradients are
pulled back
through it with the Fréchet adjoint (one ``expm_frechet`` call for all parameters).
"""
from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.linalg import expm, expm_frechet

from .errors import EvaluationError, InputError, quote
from .expr import NOT_NUMBERS, Expr, ExprError
from .linalg import expm_frechet_many, positive_definite

DISCRETE = ("Phi", "Gamma_u", "Gamma_w", "H", "D")
CONTINUOUS = ("A", "B", "B_w", "H", "D")
NOISE = ("Q", "R")        # noise covariances: numbers or expressions in θ (noise parameters)
TOP_KEYS = {"name", "description", "time", "dt", "states", "inputs", "outputs", "noises",
            "matrices", "noise", "initial_state", "parameters", "simulation", "variants",
            "bench", "delay", "data", "fit"}
PARAM_KEYS = {"initial", "prior_mean", "prior_std", "lower", "upper", "true"}
DATA_KEYS = {"detrend", "keep", "offsets"}
NOISE_KEYS = {"Q", "R"}
INITIAL_KEYS = {"mean", "covariance"}
DETRENDS = ("none", "mean", "linear")
OFFSET_INPUT = "_offset"  # the constant input (1 at every sample) that carries [data] offsets
# sizes (docs/model-files.md §8): refused before any matrix is parsed, so that a model too
# large to identify is said at once instead of filling the memory
MAX_PARAMETERS = 2000     # p
MAX_SIGNALS = 200         # n states, and each of: inputs, outputs, noise channels
MAX_DEPTH = 32            # nesting of tables and arrays in a file
IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z_0-9]*", re.ASCII)


@dataclass(frozen=True)
class Parameter:
    name: str
    initial: float
    prior_mean: float | None = None
    prior_std: float | None = None
    lower: float = -math.inf
    upper: float = math.inf
    true: float | None = None


@dataclass(frozen=True)
class System:
    """Discrete system matrices at one θ (names as docs/methods.md §1)."""
    Phi: np.ndarray
    Gamma_u: np.ndarray
    Gamma_w: np.ndarray
    H: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray


@dataclass(frozen=True)
class _Matrix:
    """A matrix whose entries are numbers or expressions of θ."""
    constant: np.ndarray
    entries: tuple  # ((row, col, Expr), ...)

    def evaluate(self, values):
        """Value and the nonzero derivatives [(row, col, name, ∂X_rc/∂name)], exact."""
        value = self.constant.copy()
        derivs = []
        for r, c, ex in self.entries:
            v, g = ex.evaluate(values)
            value[r, c] = v
            derivs.extend((r, c, name, d) for name, d in g.items())
        return value, derivs


@dataclass(frozen=True)
class Evaluation:
    """The model at one θ: the expression matrices, their sparse derivatives, the discrete
    system. ``pos``/``par``/``dval`` list ∂X_rc/∂θ_i for the flattened expression matrices
    in ``keys`` order (one entry per nonzero), so a pull-back is one ``bincount``."""
    theta: np.ndarray
    values: dict
    keys: tuple
    pos: np.ndarray
    par: np.ndarray
    dval: np.ndarray
    system: "System"
    Mc: np.ndarray | None

    def jacobian(self, key, p):
        """Dense ∂X/∂θ, shape (p, rows, cols), of one expression matrix."""
        shape = self.values[key].shape
        out = np.zeros((p,) + shape)
        start = sum(self.values[k].size for k in self.keys[:self.keys.index(key)])
        sel = (self.pos >= start) & (self.pos < start + int(np.prod(shape)))
        flat = out.reshape(p, -1)
        np.add.at(flat, (self.par[sel], self.pos[sel] - start), self.dval[sel])
        return out


@dataclass(frozen=True)
class Model:
    name: str
    time: str
    dt: float
    states: tuple
    inputs: tuple
    outputs: tuple
    noises: tuple
    matrices: dict
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray | None            # None: diffuse (P0^{-1} = 0); all zeros: x0 known
    parameters: tuple
    source: str = "<model>"
    # Q or R whose entries are expressions of θ (noise parameters), as _Matrix; a covariance
    # not listed here is the constant field Q or R (for those listed, Q and R hold the value
    # at the start values)
    noise: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)  # scenario keys: simulation, variants, bench
    # what data loading does (docs/model-files.md §12): per-input delays in samples (the
    # model sees u_{k-d}); [data]: detrend ("none" | "mean" | "linear"), keep (signals not
    # detrended), offsets (output → expression), synthetic (constant inputs the loader adds)
    delay: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)
    document: dict = field(default_factory=dict, repr=False, compare=False)  # the parsed file
    # derived data (the parsed structure, the latest evaluation): never passed to __init__,
    # so dataclasses.replace(model, ...) starts from an empty cache and cannot go stale
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # -- sizes and θ ---------------------------------------------------------------
    @property
    def noise_parameters(self):
        """Names of the parameters that enter Q or R (the noise parameters), in θ order."""
        used = set()
        for mat in self.noise.values():
            for _, _, ex in mat.entries:
                used |= ex.names
        return tuple(n for n in self.names if n in used)

    @property
    def n(self):
        return len(self.states)

    @property
    def p(self):
        return len(self.parameters)

    @property
    def names(self):
        return tuple(par.name for par in self.parameters)

    @property
    def theta0(self):
        return np.array([par.initial for par in self.parameters], dtype=float)

    @property
    def theta_true(self):
        vals = [par.true for par in self.parameters]
        return None if any(v is None for v in vals) else np.array(vals, dtype=float)

    def with_initial(self, theta):
        pars = tuple(replace(par, initial=float(t)) for par, t in zip(self.parameters, theta))
        return replace(self, parameters=pars)

    def prior(self):
        """(θ_0, Θ^{-1} diagonal) of the prior term; weights 0 where no prior is given."""
        mean = np.array([par.prior_mean if par.prior_std else 0.0 for par in self.parameters])
        weight = np.array([1.0 / par.prior_std ** 2 if par.prior_std else 0.0
                           for par in self.parameters])
        return mean, weight

    # -- matrices ------------------------------------------------------------------
    def _structure(self):
        """θ-independent layout of the expression matrices, flattened in ``keys`` order:
        affine entries become one scatter (their derivatives are constants); the others are
        evaluated through their parse trees."""
        st = self._cache.get("structure")
        if st is not None:
            return st
        from .expr import affine_form
        index = {name: i for i, name in enumerate(self.names)}
        mats = {**self.matrices, **self.noise}
        keys, offsets, const = tuple(mats), {}, []
        aff_pos, aff_par, aff_coef, general, offset = [], [], [], [], 0
        for key in keys:
            mat = mats[key]
            offsets[key] = (offset, mat.constant.size, mat.constant.shape)
            flat = mat.constant.ravel().copy()
            cols = mat.constant.shape[1]
            for r, c, ex in mat.entries:
                pos = offset + r * cols + c
                form = affine_form(ex)
                if form is None:
                    general.append((pos, key, ex))
                    continue
                flat[r * cols + c] = form[0]
                for name, coef in form[1].items():
                    aff_pos.append(pos)
                    aff_par.append(index[name])
                    aff_coef.append(coef)
            const.append(flat)
            offset += flat.size
        st = dict(keys=keys, offsets=offsets, size=offset,
                  const=np.concatenate(const) if const else np.zeros(0),
                  aff_pos=np.array(aff_pos, dtype=np.int64),
                  aff_par=np.array(aff_par, dtype=np.int64), aff_coef=np.array(aff_coef),
                  general=general, index=index)
        self._cache["structure"] = st
        return st

    def evaluate(self, theta):
        """:class:`Evaluation` at θ (the last one is cached: methods ask for the system and
        then for the pull-back at the same θ)."""
        theta = np.asarray(theta, dtype=float)
        cache = self._cache.setdefault("last", [None])
        last = cache[0]
        if last is not None and np.array_equal(last.theta, theta):
            return last
        st = self._structure()
        flat = st["const"] + np.bincount(st["aff_pos"], weights=st["aff_coef"] *
                                         theta[st["aff_par"]], minlength=st["size"])
        pos, par, dval = [st["aff_pos"]], [st["aff_par"]], [st["aff_coef"]]
        if st["general"]:
            values = dict(zip(self.names, (float(t) for t in theta)))
            gp, gi, gd = [], [], []
            for p_, key, ex in st["general"]:
                try:
                    v, g = ex.evaluate(values)
                except ExprError as exc:
                    raise EvaluationError(self.source, _field(key),
                                          f"{exc} at θ = {_short(values)}") from None
                flat[p_] = v
                for name, d in g.items():
                    gp.append(p_)
                    gi.append(st["index"][name])
                    gd.append(d)
            pos.append(np.array(gp, dtype=np.int64))
            par.append(np.array(gi, dtype=np.int64))
            dval.append(np.array(gd))
        mats = {k: flat[o:o + size].reshape(shape)
                for k, (o, size, shape) in st["offsets"].items()}
        Mc = None
        if self.time == "continuous":
            n, nu = self.n, len(self.inputs)
            Mc = self._augmented(mats)
            E = expm(Mc)
            disc = {"Phi": E[:n, :n], "Gamma_u": E[:n, n:n + nu], "Gamma_w": E[:n, n + nu:],
                    "H": mats["H"], "D": mats["D"]}
        else:
            disc = mats
        noise = {k: mats[k] if k in self.noise else getattr(self, k) for k in NOISE}
        for key in self.noise:
            if not _positive_definite(noise[key]):
                raise EvaluationError(self.source, _field(key), "not positive definite at "
                                      f"θ = {_short(dict(zip(self.names, theta)))}")
        system = System(*(np.ascontiguousarray(disc[k]) for k in DISCRETE), noise["Q"],
                        noise["R"])
        ev = Evaluation(theta.copy(), mats, st["keys"], np.concatenate(pos),
                        np.concatenate(par), np.concatenate(dval), system, Mc)
        cache[0] = ev
        return ev

    def _augmented(self, mats):
        n, nu, nq = self.n, len(self.inputs), len(self.noises)
        size = n + nu + nq
        Mc = np.zeros((size, size))
        Mc[:n, :n] = mats["A"]
        Mc[:n, n:n + nu] = mats["B"]
        Mc[:n, n + nu:] = mats["B_w"]
        return Mc * self.dt

    def augmented_derivatives(self, jacs):
        """∂Mc/∂θ_i for every parameter (p, s, s), from the jacobians of A, B, B_w."""
        n, nu = self.n, len(self.inputs)
        size = n + nu + len(self.noises)
        dM = np.zeros((self.p, size, size))
        dM[:, :n, :n] = jacs["A"]
        dM[:, :n, n:n + nu] = jacs["B"]
        dM[:, :n, n + nu:] = jacs["B_w"]
        return dM * self.dt

    def system(self, theta, jacobians=False):
        """The discrete :class:`System` at θ; with ``jacobians`` also ∂X/∂θ, X ∈ DISCRETE and
        Q, R (zero unless they hold noise parameters), dense (p, rows, cols).

        Continuous: Φ, Γu, Γw are the blocks of expm(Mc) (docs/methods.md §1); ∂/∂θ_i through
        the Fréchet derivatives L(Mc, ∂Mc/∂θ_i), all parameters in one
        :func:`idbench.linalg.expm_frechet_many` (only the ML, augmented and Newton
        methods need them).
        """
        ev = self.evaluate(theta)
        if not jacobians:
            return ev.system
        jacs = {k: ev.jacobian(k, self.p) for k in ev.keys}
        if self.time == "continuous":
            n, nu = self.n, len(self.inputs)
            dM = self.augmented_derivatives(jacs)
            live = np.flatnonzero(np.any(dM.reshape(self.p, -1), axis=1))
            dE = np.zeros((self.p,) + ev.Mc.shape)
            dE[live] = expm_frechet_many(ev.Mc, dM[live])
            jacs = {"Phi": dE[:, :n, :n], "Gamma_u": dE[:, :n, n:n + nu],
                    "Gamma_w": dE[:, :n, n + nu:],
                    **{k: jacs[k] for k in ("H", "D") + tuple(self.noise)}}
        return ev.system, {k: jacs[k] if k in jacs else
                           np.zeros((self.p,) + getattr(ev.system, k).shape)
                           for k in DISCRETE + NOISE}

    def pull_back(self, theta, G):
        """∂J/∂θ_i = Σ_X ⟨G_X, ∂X/∂θ_i⟩_F for the discrete gradient matrices G (docs/methods.md
        §2), X ∈ DISCRETE, and Q, R where they depend on θ (G_Q, G_R with dJ = ⟨G_Q, dQ⟩_F;
        a key left out counts as zero).

        Continuous time: G_Mc = expm_frechet(Mcᵀ, G_E) (adjoint of the Fréchet derivative),
        then G_A = dt·G_Mc[:n, :n], G_B, G_Bw the next blocks — one call for all parameters.
        """
        ev = self.evaluate(theta)
        G = {**{k: np.zeros(ev.values[k].shape) for k in self.noise}, **G}
        if self.time == "continuous":
            n, nu = self.n, len(self.inputs)
            GE = np.zeros_like(ev.Mc)
            GE[:n, :n] = G["Phi"]
            GE[:n, n:n + nu] = G["Gamma_u"]
            GE[:n, n + nu:] = G["Gamma_w"]
            L = expm_frechet(ev.Mc.T, GE, compute_expm=False) * self.dt
            G = {"A": L[:n, :n], "B": L[:n, n:n + nu], "B_w": L[:n, n + nu:],
                 **{k: G[k] for k in ("H", "D") + tuple(self.noise)}}
        flat = np.concatenate([np.asarray(G[k]).ravel() for k in ev.keys])
        return np.bincount(ev.par, weights=ev.dval * flat[ev.pos], minlength=self.p)


def _field(key):
    return f"noise.{key}" if key in NOISE else f"matrices.{key}"


def _short(values, limit=80):
    text = ", ".join(f"{k}={v:.6g}" for k, v in values.items())
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _positive_definite(M):
    if not M.size:
        return True
    if not np.all(np.isfinite(M)) or not np.allclose(M, M.T, rtol=1e-12, atol=1e-14):
        return False
    return positive_definite(M)


# -- loading ---------------------------------------------------------------------------

def _names(src, doc, key, required=True):
    val = doc.get(key, [] if not required else None)
    if val is None:
        raise InputError(src, key, "missing (a list of names)")
    if not isinstance(val, list) or not all(isinstance(v, str) and v for v in val):
        raise InputError(src, key, "must be a list of non-empty names")
    if len(val) > MAX_SIGNALS:
        raise InputError(src, key, f"{len(val)} names: at most {MAX_SIGNALS}")
    for v in val:
        if v != v.strip() or not v.isprintable():
            raise InputError(src, key, f"name {quote(v)}: no spaces around it and no control "
                             "characters (it is a data-file column)")
    if len(set(val)) != len(val):
        raise InputError(src, key, "names repeat")
    return tuple(val)


def did_you_mean(word, known):
    """"; did you mean 'X'?" for the known word nearest to a misspelled ``word`` (case
    ignored), or "": the end of a message."""
    if not isinstance(word, str):
        return ""
    lower = {k.lower(): k for k in known}
    near = difflib.get_close_matches(word.lower(), list(lower), n=1, cutoff=0.6)
    return f"; did you mean {quote(lower[near[0]])}?" if near else ""


def _unknown(src, fld, table, known, listing=True):
    """InputError on the first (sorted) key of ``table`` not in ``known``, at FLD.KEY: one
    line naming the key, the known one it is nearest to and (``listing``) all known keys."""
    extra = sorted(set(table) - set(known))
    if extra:
        key = extra[0]
        known_list = f" (known: {', '.join(sorted(known))})" if listing else ""
        raise InputError(src, f"{fld}.{key}" if fld else key,
                         f"unknown key{known_list}{did_you_mean(key, known)}")


def _diag(src, fld, value, rows, what):
    """The list of ``{ diag = [...] }`` (checked: the only key, ``rows`` items)."""
    _unknown(src, fld, value, {"diag"}, listing=False)
    if "diag" not in value:
        raise InputError(src, fld, "a table here must be { diag = [...] }")
    diag = value["diag"]
    if not isinstance(diag, list) or len(diag) != rows:
        raise InputError(src, fld, f"diag must list {rows} {what}")
    return diag


def _float(src, fld, value):
    """A TOML number as a float; an integer beyond the float range is an input error."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(src, fld, f"must be a number, got {quote(value)}")
    try:
        return float(value)
    except OverflowError:
        raise InputError(src, fld, f"too large for a float: an integer of {len(str(value))} "
                         "digits") from None


def _number(src, fld, value):
    value = _float(src, fld, value)
    if not math.isfinite(value):
        raise InputError(src, fld, f"must be finite, got {quote(value)}")
    return value


def _bound(src, fld, value):
    """``lower``/``upper``: a number, ±inf allowed, NaN not."""
    value = _float(src, fld, value)
    if math.isnan(value):
        raise InputError(src, fld, "must be a number or ±inf, got nan")
    return value


def _numeric_matrix(src, fld, value, rows, cols, symmetric_pd=False, allow_diffuse=False):
    if allow_diffuse and value == "diffuse":
        return None
    if allow_diffuse and isinstance(value, str):
        raise InputError(src, fld, f"must be \"diffuse\", {{ diag = [...] }} or a {rows}x{cols} "
                         f"matrix (list of rows), got {quote(value)}"
                         f"{did_you_mean(value, ['diffuse'])}")
    if isinstance(value, dict):
        mat = np.diag([_number(src, fld, d) for d in _diag(src, fld, value, rows, "numbers")])
    else:
        if not isinstance(value, list) or len(value) != rows or not all(
                isinstance(r, list) and len(r) == cols for r in value):
            raise InputError(src, fld, f"must be a {rows}x{cols} matrix (list of rows)")
        mat = np.array([[_number(src, fld, v) for v in r] for r in value], dtype=float).reshape(
            rows, cols)
    if symmetric_pd and rows:
        if not np.allclose(mat, mat.T, rtol=1e-12, atol=1e-14):
            raise InputError(src, fld, "must be symmetric")
        try:
            np.linalg.cholesky(mat)
        except np.linalg.LinAlgError:
            raise InputError(src, fld, "must be positive definite") from None
    return mat


def _noise_matrix(src, fld, value, rows):
    """A noise covariance: numbers (symmetric positive definite, checked here) or expressions
    in the parameters (symmetric structure checked here, positive definiteness at every θ by
    :meth:`Model.evaluate`); ``{ diag = [...] }`` for a diagonal one."""
    if isinstance(value, dict):
        diag = _diag(src, fld, value, rows, "entries")
        value = [[diag[i] if i == j else 0.0 for j in range(rows)] for i in range(rows)]
    mat = _expr_matrix(src, fld, value, rows, rows)
    if not mat.entries:
        _numeric_matrix(src, fld, mat.constant.tolist(), rows, rows, symmetric_pd=True)
        return mat
    text = {(r, c): ex.text for r, c, ex in mat.entries}
    for r in range(rows):
        for c in range(r):
            if text.get((r, c)) != text.get((c, r)) or (
                    (r, c) not in text and mat.constant[r, c] != mat.constant[c, r]):
                raise InputError(src, f"{fld}[{r}][{c}]", "must equal its transposed entry "
                                 "(a covariance is symmetric)")
    return mat


def _expr_matrix(src, fld, value, rows, cols):
    if value is None:
        return _Matrix(np.zeros((rows, cols)), ())
    if not isinstance(value, list) or len(value) != rows or not all(
            isinstance(r, list) and len(r) == cols for r in value):
        raise InputError(src, fld, f"must be a {rows}x{cols} matrix (list of rows)")
    const = np.zeros((rows, cols))
    entries = []
    for r, row in enumerate(value):
        for c, v in enumerate(row):
            where = f"{fld}[{r}][{c}]"
            if isinstance(v, str):
                try:
                    ex = Expr(v)
                except ExprError as exc:
                    raise InputError(src, where, f"{exc} in {quote(v, 60)}") from None
                entries.append((r, c, ex))
            else:
                const[r, c] = _number(src, where, v)
    return _Matrix(const, tuple(entries))


def _parameter(src, name, spec):
    fld = f"parameters.{name}"
    if not IDENTIFIER.fullmatch(name) or name.lower() in NOT_NUMBERS:
        raise InputError(src, fld, "a parameter's name must be an ASCII identifier "
                         "([A-Za-z_][A-Za-z_0-9]*, not nan or inf): expressions use it")
    if not isinstance(spec, dict):
        raise InputError(src, fld, "must be a table with an 'initial' value, e.g. "
                         "{ initial = 0.0 }")
    _unknown(src, fld, spec, PARAM_KEYS)
    if "initial" not in spec:
        raise InputError(src, f"{fld}.initial", "missing (the start value; a parameter "
                         "table must have one)")
    vals = {k: _number(src, f"{fld}.{k}", v) if k not in ("lower", "upper") else
            _bound(src, f"{fld}.{k}", v) for k, v in spec.items()}
    par = Parameter(name=name, **vals)
    if (par.prior_std is None) != (par.prior_mean is None):
        raise InputError(src, fld, "prior_mean and prior_std go together")
    if par.prior_std is not None and par.prior_std <= 0:
        raise InputError(src, f"{fld}.prior_std", "must be positive")
    if not par.lower <= par.initial <= par.upper:
        raise InputError(src, f"{fld}.initial", "outside [lower, upper]")
    return par


def _delays(src, doc, inputs):
    """``delay = { INPUT = SAMPLES }``: integers ≥ 0 for declared inputs."""
    spec = doc.get("delay", {})
    if not isinstance(spec, dict):
        raise InputError(src, "delay", "must be a table { INPUT = SAMPLES, … }")
    out = {}
    for name, d in spec.items():
        if name not in inputs:
            raise InputError(src, f"delay.{name}", "not an input of the model"
                             f"{did_you_mean(name, inputs)}")
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise InputError(src, f"delay.{name}", f"must be an integer ≥ 0 (samples), got "
                             f"{quote(d)}")
        out[name] = int(d)
    return out


def _data_table(src, doc, inputs, outputs):
    """``[data]``: detrend, keep, offsets (checked; offsets parsed later with the matrices)."""
    spec = doc.get("data", {})
    if not isinstance(spec, dict):
        raise InputError(src, "data", "must be a table")
    _unknown(src, "data", spec, DATA_KEYS)
    detrend = spec.get("detrend", "none")
    if detrend not in DETRENDS:
        raise InputError(src, "data.detrend", f"must be one of {', '.join(DETRENDS)}, "
                         f"got {quote(detrend)}")
    keep = spec.get("keep", [])
    if not isinstance(keep, list) or not all(isinstance(k, str) for k in keep):
        raise InputError(src, "data.keep", "must be a list of input or output names")
    for k in keep:
        if k not in inputs and k not in outputs:
            raise InputError(src, "data.keep", f"{quote(k)} is not an input or output")
    offsets = spec.get("offsets", {})
    if not isinstance(offsets, dict):
        raise InputError(src, "data.offsets", "must be a table { OUTPUT = \"PARAMETER\", … }")
    for out, v in offsets.items():
        if out not in outputs:
            raise InputError(src, f"data.offsets.{out}", "not an output of the model"
                             f"{did_you_mean(out, outputs)}")
        if isinstance(v, bool) or not isinstance(v, (str, int, float)):
            raise InputError(src, f"data.offsets.{out}", "must be an expression in the "
                             f"parameters (a string) or a number, got {quote(v)}")
    if offsets and OFFSET_INPUT in set(inputs) | set(outputs):
        raise InputError(src, "data.offsets", f"{quote(OFFSET_INPUT)} is reserved for the "
                         "offsets' constant input")
    return {"detrend": detrend, "keep": tuple(keep), "offsets": dict(offsets),
            "synthetic": (OFFSET_INPUT,) if offsets else ()}


def _with_offsets(src, matrices, offsets, outputs, time, declared):
    """The matrices with one more input column, the constant input ``_offset``: zero in
    Γu (B), the offset expressions in D — z_k = H x_k + D u_k + c + v_k."""
    bkey = "Gamma_u" if time == "discrete" else "B"
    out = dict(matrices)
    B = matrices[bkey]
    out[bkey] = _Matrix(np.hstack([B.constant, np.zeros((B.constant.shape[0], 1))]),
                        B.entries)
    D = matrices["D"]
    col = D.constant.shape[1]
    const = np.hstack([D.constant, np.zeros((D.constant.shape[0], 1))])
    entries = list(D.entries)
    for name, v in offsets.items():
        where = f"data.offsets.{name}"
        r = outputs.index(name)
        if isinstance(v, str):
            try:
                ex = Expr(v)
            except ExprError as exc:
                raise InputError(src, where, f"{exc} in {quote(v, 60)}") from None
            missing = ex.names - declared
            if missing:
                first = sorted(missing)[0]
                raise InputError(src, where, f"parameter {quote(first)} is not declared"
                                 f"{did_you_mean(first, declared)}")
            entries.append((r, col, ex))
        else:
            const[r, col] = _number(src, where, v)
    out["D"] = _Matrix(const, tuple(entries))
    return out


def model_from_dict(doc, source="<model>"):
    """Validate a parsed model document (docs/model-files.md) and build the :class:`Model`."""
    src = source
    _unknown(src, "", doc, TOP_KEYS, listing=False)
    name = doc.get("name", Path(src).stem)
    time = doc.get("time", "discrete")
    if time not in ("discrete", "continuous"):
        raise InputError(src, "time", f"must be 'discrete' or 'continuous', got {quote(time)}")
    if "dt" in doc:
        dt = _number(src, "dt", doc["dt"])
        if dt <= 0:
            raise InputError(src, "dt", "must be positive")
    elif time == "continuous":
        raise InputError(src, "dt", "required for a continuous-time model")
    else:
        dt = 1.0
    states = _names(src, doc, "states")
    if not states:
        raise InputError(src, "states", "at least one state is needed")
    inputs = _names(src, doc, "inputs", required=False)
    outputs = _names(src, doc, "outputs")
    if not outputs:
        raise InputError(src, "outputs", "at least one output is needed")
    noises = _names(src, doc, "noises", required=False)
    if "time" in inputs or "time" in outputs:
        raise InputError(src, "inputs" if "time" in inputs else "outputs",
                         "'time' is the data files' time column, not a signal name")
    clash = set(inputs) & set(outputs)
    if clash:
        raise InputError(src, "outputs", f"{quote(sorted(clash)[0])} is also an input")
    n, nu, m, nq = len(states), len(inputs), len(outputs), len(noises)
    pars_doc = doc.get("parameters", {})
    if isinstance(pars_doc, dict) and len(pars_doc) > MAX_PARAMETERS:
        raise InputError(src, "parameters", f"{len(pars_doc)} parameters: at most "
                         f"{MAX_PARAMETERS} (docs/model-files.md §8)")

    keys = DISCRETE if time == "discrete" else CONTINUOUS
    shapes = dict(zip(keys, ((n, n), (n, nu), (n, nq), (m, n), (m, nu))))
    mats_doc = doc.get("matrices", {})
    if not isinstance(mats_doc, dict):
        raise InputError(src, "matrices", "must be a table")
    for k in mats_doc:
        if k not in keys:
            raise InputError(src, f"matrices.{k}", f"unknown matrix for a {time} model "
                             f"(expected {', '.join(keys)}){did_you_mean(k, keys)}")
    matrices = {k: _expr_matrix(src, f"matrices.{k}", mats_doc.get(k), *shapes[k]) for k in keys}
    delay = _delays(src, doc, inputs)
    data = _data_table(src, doc, inputs, outputs)
    fit = doc.get("fit", {})
    if not isinstance(fit, dict):
        raise InputError(src, "fit", "must be a table (written by identify --save-model; "
                         "ignored when read)")

    noise = doc.get("noise", {})
    if not isinstance(noise, dict):
        raise InputError(src, "noise", "must be a table with Q and R")
    _unknown(src, "noise", noise, NOISE_KEYS)
    if nq and "Q" not in noise:
        raise InputError(src, "noise.Q", "required when noises are declared")
    if "R" not in noise:
        raise InputError(src, "noise.R", "missing")
    covariances = {"R": _noise_matrix(src, "noise.R", noise["R"], m)}
    if nq:
        covariances["Q"] = _noise_matrix(src, "noise.Q", noise["Q"], nq)
    Q = covariances["Q"].constant if nq else np.zeros((0, 0))
    R = covariances["R"].constant
    noise_exprs = {k: v for k, v in covariances.items() if v.entries}

    init = doc.get("initial_state", {})
    if not isinstance(init, dict):
        raise InputError(src, "initial_state", "must be a table with mean and covariance")
    _unknown(src, "initial_state", init, INITIAL_KEYS)
    mean = init.get("mean", [0.0] * n)
    if not isinstance(mean, list) or len(mean) != n:
        raise InputError(src, "initial_state.mean", f"must list {n} numbers")
    x0 = np.array([_number(src, "initial_state.mean", v) for v in mean])
    cov = init.get("covariance", "diffuse")
    P0 = _numeric_matrix(src, "initial_state.covariance", cov, n, n, allow_diffuse=True)
    if P0 is not None and np.any(P0):  # all zeros: the initial state is known exactly
        P0 = _numeric_matrix(src, "initial_state.covariance", cov, n, n, symmetric_pd=True)

    if not isinstance(pars_doc, dict):
        raise InputError(src, "parameters", "must be a table")
    parameters = tuple(_parameter(src, k, v) for k, v in pars_doc.items())
    if not parameters:
        raise InputError(src, "parameters", "at least one parameter is needed")
    declared = {par.name for par in parameters}
    if data["offsets"]:
        matrices = _with_offsets(src, matrices, data["offsets"], outputs, time, declared)
        inputs = inputs + data["synthetic"]
    used = set()
    for key, mat in {**matrices, **noise_exprs}.items():
        for r, c, ex in mat.entries:
            missing = ex.names - declared
            if missing:
                first = sorted(missing)[0]
                raise InputError(src, f"{_field(key)}[{r}][{c}]", f"parameter {quote(first)} "
                                 f"is not declared{did_you_mean(first, declared)}")
            used |= ex.names
    if declared - used:
        raise InputError(src, f"parameters.{sorted(declared - used)[0]}",
                         "declared but used in no matrix")
    model = Model(name=str(name), time=time, dt=dt, states=states, inputs=inputs,
                  outputs=outputs, noises=noises, matrices=matrices, Q=Q, R=R, x0=x0, P0=P0,
                  parameters=parameters, source=src, noise=noise_exprs,
                  extra={k: doc[k] for k in ("simulation", "variants") if k in doc},
                  delay=delay, data=data, document=doc)
    try:      # expressions must evaluate, finitely, at the start; noise covariances PD
        ev = model.evaluate(model.theta0)
    except EvaluationError as exc:
        raise InputError(exc.source, exc.field, exc.message.replace(" at θ =", " at the start "
                                                                   "values θ =")) from None
    for key, value in ev.values.items():
        bad = np.argwhere(~np.isfinite(value))
        if bad.size:
            r, c = bad[0]
            raise InputError(src, f"{_field(key)}[{r}][{c}]", "not finite at the start values")
    if noise_exprs:
        model = replace(model, Q=ev.system.Q.copy(), R=ev.system.R.copy())
    return model


def load_model(path):
    """Read and validate a model (or scenario) TOML file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, "", "not UTF-8 text") from None
    doc = parse_toml(path, text)
    return model_from_dict(doc, source=str(path))


def parse_toml(path, text):
    """The TOML document of a model or scenario file; syntax errors, and nesting deeper
    than :data:`MAX_DEPTH` (tomllib recurses: 50,000 ``[`` overflow its stack), are input
    errors naming the file."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, "", f"TOML syntax: {str(exc)[:200]}") from None
    except RecursionError:
        raise InputError(path, "", f"TOML nesting too deep (at most {MAX_DEPTH} levels of "
                         "tables and arrays)") from None
    check_depth(path, doc)
    return doc


def check_depth(path, doc, limit=MAX_DEPTH):
    """InputError when tables and arrays nest deeper than ``limit`` (iterative walk)."""
    stack = [(doc, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > limit:
            raise InputError(path, "", f"TOML nesting too deep (more than {limit} levels of "
                             "tables and arrays)")
        children = node.values() if isinstance(node, dict) else node
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))
