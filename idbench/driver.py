"""The objective contract and the drivers every method shares (docs/plugins.md).

A method declares an :class:`Objective` — the cost on the driver's vector x = [θ; extra]
(extra: e.g. each maneuver's initial state), its gradient, optionally a curvature — and
``idbench`` drives it:

* :func:`drive` with ``driver="quasi-newton"``: the paper's rank-two (BFGS) update
  (eq. 10, App. B; :func:`idbench.optimize.quasi_newton`), CRB from the final BFGS matrix
  (eq. 36) or from the Hessian by central differences of the exact gradient;
* ``driver="gauss-newton"``: θ ← θ + α d, d = −M⁻¹∇J with the declared curvature M (the
  information matrix of eq. 14, or an exact Hessian), inside the bounds (active set), α
  halved from 1 while the cost does not fall; CRB = sqrt(diag(M⁻¹)) at the answer.

Both stop by :func:`idbench.optimize.converged_by` (the paper's four-digit rule when ``tol``
is None), record the trace, count passes through the data (measured on ``problem.passes``,
not computed from a formula) and build the :class:`~idbench.result.FitResult`
(:func:`build_result`, which a method with its own loop, like EM, uses too).
"""
from __future__ import annotations

import copy
import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from numpy.linalg import LinAlgError   # scipy.linalg's is this class; importing it costs 0.1 s

from .errors import InputError
from .linalg import spd_inverse, spd_solve
from .optimize import (converged_by, crb_from_information, hessian_by_differences,
                       inverse_hessian_guess, max_step, quasi_newton)
from .result import FitResult, Iteration

MAX_HALVINGS = 30       # step halvings of the Gauss–Newton driver before giving up
NUMERICAL_FAILURES = (LinAlgError, ValueError, FloatingPointError, ZeroDivisionError,
                      OverflowError)


OPTIMAL_STEP = 1e-3     # optimal: the remaining Newton step is below 1e-3 CRB in every parameter
OPTIMAL_TOL = 1e-12     # stop=optimal: relative change of J where the quasi-Newton iterations end
POLISH_ROUNDS = 3       # quasi-Newton restarts from the exact Hessian while not yet optimal
LIKELY_LAST = 10.0      # the next point's predicted Newton step within this × OPTIMAL_STEP:
                        # the run likely ends there (likely_last)
NO_INFORMATION = 1e-12  # a curvature row below this × the largest diagonal: no information
NULL_DIRECTION = 1e-10  # an eigenvalue of the unit-diagonal curvature below this × the largest:
                        # a direction the data do not inform (parameters identifiable only
                        # together); BO-105's smallest ratio is 6e-4, the scalar example's 0.13
NULL_SHARE = 0.1        # a parameter in such a direction: its component above this


def _nonzero_rows(C):
    """Rows of the curvature C that are not (numerically) zero."""
    scale = max(float(np.max(np.abs(np.diag(C)), initial=0.0)), 1e-300)
    return np.max(np.abs(C), axis=1, initial=0.0) > NO_INFORMATION * scale


def informed(C, ident=None):
    """Parameters the curvature C informs: a row of C not (numerically) zero, and no share
    above NULL_SHARE in a direction C does not inform — an eigenvector v of the unit-diagonal
    D^-½ C D^-½ (D = diag C) whose eigenvalue is below NULL_DIRECTION × the largest in
    magnitude (such as the pair h, g when only their product enters the model: the data
    inform h·g, neither alone, and any CRB of h or g would be a number of rounding errors).

    ``ident``: the objective's identifiability matrix (:meth:`Objective.identifiability`),
    positive semi-definite and singular exactly along the directions the data do not
    inform; then the parameters both C and it inform by that rule. An exact Hessian needs
    one: off the exact optimum its gradient term makes it regular along such a direction."""
    ok = _null_free(C)
    return ok if ident is None else ok & _null_free(ident)


def _rows(C, ident=None):
    """Parameters with a row of C — and of the identifiability matrix, where given — not
    (numerically) zero: those without are not informed at all, not only together."""
    ok = _nonzero_rows(C)
    return ok if ident is None else ok & _nonzero_rows(ident)


def _null_free(C):
    """:func:`informed` for one matrix."""
    ok = _nonzero_rows(C)
    idx = np.flatnonzero(ok)
    d = np.diag(C)[idx]
    if idx.size < 2 or not np.all(d > 0) or not np.all(np.isfinite(C)):
        return ok
    S = C[np.ix_(idx, idx)] / np.sqrt(np.outer(d, d))
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    null = np.abs(w) < NULL_DIRECTION * np.max(np.abs(w))
    if null.any():
        ok[idx[np.any(np.abs(V[:, null]) > NULL_SHARE, axis=1)]] = False
    return ok


def _null_directions(C, idx):
    """The eigenvectors of the unit-diagonal D^-½ C D^-½ over the parameters idx whose
    eigenvalue is below NULL_DIRECTION × the largest in magnitude, mapped back to θ
    (D^-½ v); none where the diagonal is not positive there."""
    d = np.diag(C)[idx]
    if not np.all(d > 0):
        return np.zeros((idx.size, 0))
    S = C[np.ix_(idx, idx)] / np.sqrt(np.outer(d, d))
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    return V[:, np.abs(w) < NULL_DIRECTION * np.max(np.abs(w))] / np.sqrt(d)[:, None]


def _informed_space(C, sel, ident=None):
    """(idx, d, S, W) over the parameters ``sel``: their indices, d = diag C, the
    unit-diagonal S = D^-½ C D^-½, and an orthonormal basis W (columns) of the directions
    of S that C and the identifiability matrix ``ident`` both inform — the orthogonal
    complement of their null directions (:func:`_null_directions`, of C and of ident
    over the same parameters, in S's coordinates D^½ v). None where d is not positive."""
    idx = np.flatnonzero(sel)
    d = np.diag(C)[idx]
    if not np.all(d > 0):
        return None
    S = C[np.ix_(idx, idx)] / np.sqrt(np.outer(d, d))
    S = 0.5 * (S + S.T)
    null = [_null_directions(C, idx)] + ([] if ident is None else
                                         [_null_directions(ident, idx)])
    N = np.concatenate(null, axis=1) * np.sqrt(d)[:, None]
    if N.shape[1] == 0:
        return idx, d, S, np.eye(idx.size)
    U, sv, _ = np.linalg.svd(N / np.linalg.norm(N, axis=0), full_matrices=True)
    rank = int(np.sum(sv > 1e-8 * sv[0]))
    return idx, d, S, U[:, rank:]


def _informed_inverse(C, sel, ident=None):
    """C⁺ over the parameters ``sel``: C's inverse on the directions it and ``ident``
    inform (:func:`_informed_space`), D^-½ W (WᵀSW)⁻¹ Wᵀ D^-½, zero along the others — the
    covariance of every estimable combination, so a parameter informed alone keeps its
    uncertainty through its correlation with a combination informed only together (not
    the smaller C[ok, ok]⁻¹ that holds those parameters fixed). LinAlgError where C is not
    positive definite on those directions."""
    space = _informed_space(C, sel, ident)
    if space is None:
        raise LinAlgError("curvature with a non-positive diagonal")
    idx, d, S, W = space
    Sp = W @ spd_solve(W.T @ S @ W, W.T)
    return idx, 0.5 * (Sp + Sp.T) / np.sqrt(np.outer(d, d))


def optimality(C, g, held=None, ident=None):
    """The first-order test at a point, in CRB units: with Δ = C⁻¹g (the remaining Newton
    step) and σ = sqrt(diag C⁻¹) (the CRB), returns (crb, max_i |Δ_i|/σ_i, positive
    definite). Parameters on which C has no information (:func:`informed`, with the
    identifiability matrix ``ident`` where given) get σ = inf and do not count; where some
    are informed only together, C⁻¹ is C's inverse on the directions it informs
    (:func:`_informed_inverse`) and the combinations' own steps count as well
    (:func:`_informed_directions_step`). Parameters ``held`` on a bound that the gradient
    pushes against (the KKT condition holds there) are left out of the step: Δ is the free
    parameters' Newton step given them. (inf…, inf, False) when C restricted to the others
    is not positive definite."""
    size = g.size
    crb = np.full(size, math.inf)
    if C is None or not np.all(np.isfinite(C)) or not np.all(np.isfinite(g)):
        return crb, math.inf, False
    ok = informed(C, ident)
    if not ok.any():
        return crb, math.inf, False
    held = np.zeros(size, bool) if held is None else held
    free = ok & ~held
    rows = _rows(C, ident)
    together = rows & ~ok
    step = np.zeros(size)
    try:
        if not together.any():
            crb[ok] = np.sqrt(np.clip(np.diag(spd_inverse(C[np.ix_(ok, ok)])), 1e-300, None))
            if free.any():
                step[free] = spd_solve(C[np.ix_(free, free)], g[free])
        else:
            idx, Ci = _informed_inverse(C, rows, ident)
            crb[idx] = np.sqrt(np.clip(np.diag(Ci), 1e-300, None))
            crb[~ok] = math.inf
            if free.any():
                idx, Ci = _informed_inverse(C, rows & ~held, ident)
                step[idx] = Ci @ g[idx]
    except LinAlgError:
        return np.full(size, math.inf), math.inf, False
    opt = float(np.max(np.abs(step[free]) / crb[free], initial=0.0))
    if (together & ~held).any():    # informed only in combination: test those directions
        opt = max(opt, _informed_directions_step(C, g, rows & ~held, ident))
    return crb, opt, True


def _informed_directions_step(C, g, sel, ident=None):
    """The remaining Newton step along every direction C informs among the parameters
    ``sel``, in that direction's own CRB: max_k |u_kᵀg̃|/sqrt(λ_k) over the eigenpairs of
    WᵀSW, u_k = W q_k (S = D^-½ C D^-½, g̃ = D^-½ g, W the directions C and ``ident``
    inform, :func:`_informed_space`) with λ_k above NULL_DIRECTION × the largest — where
    single parameters have no CRB (informed only together), the combination they are
    informed in must still be at its optimum."""
    space = _informed_space(C, sel, ident)
    if space is None:
        return math.inf
    idx, d, S, W = space
    w, Q = np.linalg.eigh(W.T @ S @ W)
    keep = w > NULL_DIRECTION * np.max(np.abs(w), initial=0.0)
    return float(np.max(np.abs((W @ Q[:, keep]).T @ (g[idx] / np.sqrt(d)))
                        / np.sqrt(w[keep]), initial=0.0))


def covariance(C, ident=None):
    """C⁻¹ on the parameters C informs (:func:`informed`; C's inverse on the directions it
    informs where some are informed only together, :func:`_informed_inverse`; NaN rows
    and columns for the others); None when C is missing or not positive definite there.
    The estimates' covariance behind the CRBs."""
    if C is None or not np.all(np.isfinite(C)):
        return None
    ok, rows = informed(C, ident), _rows(C, ident)
    out = np.full(C.shape, np.nan)
    try:
        if (rows & ~ok).any():
            idx, Ci = _informed_inverse(C, rows, ident)
            out[np.ix_(idx, idx)] = Ci
            out[~ok, :] = out[:, ~ok] = np.nan
        else:
            out[np.ix_(ok, ok)] = spd_inverse(C[np.ix_(ok, ok)])
    except LinAlgError:
        return None
    return out


def held_at_bounds(x, g, lo, hi):
    """Parameters on a bound with the gradient pushing outward (−g points out of the box)."""
    return ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))


def verdict(C, g, names, label, held=None, ident=None):
    """(crb, optimality, converged-at-optimum, message) of the answer (docs/methods.md);
    ``ident`` the identifiability matrix (:func:`informed`)."""
    crb, opt, pd = optimality(C, g, held, ident)
    if not pd:
        return crb, opt, False, f"{label} not positive definite at the answer: not a minimum"
    ok, rows = informed(C, ident), _rows(C, ident)
    none = [n for n, i, r in zip(names, ok, rows) if not i and not r]
    combo = [n for n, i, r in zip(names, ok, rows) if not i and r]
    note = ("; no information on " + ", ".join(none) + ": CRB null") if none else ""
    if combo:
        note += ("; no information on " + ", ".join(combo) + " alone (the data inform only a "
                 "combination of them): CRB null")
    if opt <= OPTIMAL_STEP:
        return crb, opt, True, f"optimal: remaining Newton step {opt:.1e} CRB{note}"
    return crb, opt, False, f"not optimal: remaining Newton step {opt:.2g} CRB{note}"


def judge(converged, message, C, g, names, label, stop, held=None, ident=None):
    """The answer's verdict for a run that stopped with (converged, message): the CRB and
    optimality from curvature C (the parameters informed by :func:`informed`, with the
    identifiability matrix ``ident`` where given); converged needs the first-order test
    (:func:`verdict`) as well as the stopping rule, whichever rule stopped the run
    (``stop="paper"`` only decides when the iterations end: J unchanged in four digits short
    of the optimum is not converged). Returns (converged, message, crb, optimality)."""
    crb, opt, optimal, said = verdict(C, g, names, label, held, ident)
    if stop == "optimal" and converged and optimal:
        return True, said, crb, opt
    if optimal and not converged:   # "optimal: …" beside converged = false would contradict it
        said = said.replace("optimal: ", "near the optimum, but not converged: ", 1)
    return converged and optimal, message + "; " + said, crb, opt


class ObjectiveError(ArithmeticError):
    """The objective cannot be computed at this point (unstable, singular, not finite)."""


@dataclass
class Point:
    """The objective at one x: ``cost`` (reported, traced, tested by the stopping rule),
    ``merit`` (compared by the step control; the cost unless the objective says otherwise),
    ``gradient`` and ``curvature`` when evaluated, ``data`` private to the objective."""
    x: np.ndarray
    cost: float
    gradient: np.ndarray | None = None
    curvature: np.ndarray | None = None
    data: object = None
    merit: float | None = None

    def __post_init__(self):
        if self.merit is None:
            self.merit = self.cost


class Objective:
    """What a method declares; ``idbench.driver.drive`` does the rest.

    Subclasses implement :meth:`trial` (the cost alone, for step control) and
    :meth:`evaluate` (cost, gradient and — when ``curvature`` is not "none" — the
    curvature), and may add parameters beyond θ (``extra_names``, :meth:`extra_start`).
    Raise :class:`ObjectiveError` (or a numerical error) where the objective cannot be
    computed: a trial point there counts as a rise.
    """
    curvature = "none"           # "gauss-newton" (an information matrix) | "hessian" | "none"
    curvature_label = ""         # how the CRB is described in results (crb_method)
    cost_floor = None            # a known lower bound of the cost (0 for a sum of squares)
    accept_ties = False          # step control accepts a trial with an equal merit
    driver = None                # the objective's own choice of driver (None: the method's)
    note = ""                    # a warning the result's message ends with ("; warning: …")
    initial_hessian = None       # quasi-Newton H_0: "differences" = from hessian() (None: option)

    def __init__(self, problem, options):
        self.problem = problem
        self.options = options
        self.p = problem.model.p

    # -- layout of x ------------------------------------------------------------------
    extra_names: tuple = ()

    def extra_start(self):
        return np.zeros(0)

    @property
    def size(self):
        return self.p + len(self.extra_names)

    @property
    def names(self):
        return tuple(self.problem.model.names) + tuple(self.extra_names)

    def start(self):
        return np.concatenate([self.problem.model.theta0, self.extra_start()])

    def full(self, x):
        """x from θ alone (extra at their start values) or from the full vector."""
        x = np.asarray(x, dtype=float)
        if x.size == self.size:
            return x.copy()
        return np.concatenate([x, self.extra_start()])

    def bounds(self):
        lo, hi = self.problem.bounds()
        extra = np.full(self.size - self.p, np.inf)
        return np.concatenate([lo, -extra]), np.concatenate([hi, extra])

    # -- what a method writes ---------------------------------------------------------
    def trial(self, x):
        """The cost at x (a :class:`Point` without gradient)."""
        raise NotImplementedError

    def evaluate(self, x_or_point, curvature=True):
        """Cost, gradient (and, when asked, the declared curvature) at x, reusing a trial
        Point's data if given."""
        raise NotImplementedError

    def initial_states(self, point):
        """x̂_0 of every maneuver at the answer (may be empty)."""
        return ()

    has_hessian = False          # hessian() below is implemented
    hessian_label = "Hessian by central differences of the exact gradient"

    def hessian(self, x):
        """The exact Hessian at x, for objectives with ``has_hessian`` (else the driver
        takes central differences of the gradient)."""
        return None

    def hessian_guess(self, x):
        """A curvature for the quasi-Newton H_0 (``initial_hessian=tangent``), cheaper than
        the exact Hessian; None: the driver takes the exact one."""
        return None

    final_steps = False     # the final curvature is a better Newton matrix of the same cost

    def final_curvature(self, point):
        """The curvature that judges the answer and gives its CRB (default: the point's)."""
        return point.curvature

    def final_gradient(self, point):
        """The gradient of the cost whose curvature :meth:`final_curvature` is (default: the
        point's): the judge's Newton step is final_curvature⁻¹ · final_gradient."""
        return point.gradient

    answer_likely = False   # set by the Gauss–Newton driver before each evaluate(): the run
                            # likely ends at that point (see identifiability)

    def identifiability(self, point):
        """A positive semi-definite matrix singular exactly along the directions of x the
        data do not inform (parameters informed only together), from which the judge reads
        which parameters get a CRB (:func:`informed`) at the answer ``point``; None (the
        default): the judging curvature itself, right for an information or Gauss–Newton
        matrix. An exact Hessian needs one: off the exact optimum its gradient term makes
        it regular along such directions. Passes made here count as ``*_hessian``; an
        objective that computes it more cheaply with the curvature may do so in the
        evaluation made while :attr:`answer_likely` is set."""
        return None

    # -- Gauss–Newton hooks (defaults: d = −M⁻¹g inside the bounds) -------------------
    def direction(self, point, lo, hi):
        return active_set_direction(point.curvature, point.gradient, point.x, lo, hi, self.p)

    def predicted(self, point, d):
        """Decrease the local model predicts along d: −(∇Jᵀd + ½dᵀMd) (≥ 0)."""
        g, M = point.gradient, point.curvature
        return max(-(float(g @ d) + 0.5 * float(d @ M @ d)), 0.0)

    def stop_guard(self, point, d):
        """The predicted decrease that must also pass the stopping rule."""
        return self.predicted(point, d)

    def step(self, point, d, alpha):
        """The trial point θ + αd (an objective with states may move them too)."""
        return self.trial(point.x + alpha * d)


J_STAR_NO_NOISE = ("J* has no minimum in the noise covariances (J* → 0 as Q → ∞); use "
                   "smoothing-ml or filter-error-ml, which maximize the likelihood")


def refuse_noise_parameters(problem, method, why):
    """InputError naming the first parameter that enters Q or R, for a method whose cost
    cannot estimate noise covariances."""
    names = problem.model.noise_parameters
    if names:
        raise InputError(problem.model.source, f"parameters.{names[0]}",
                         f"enters the noise covariances; {method} cannot estimate it: {why}")


def safely(func, *args):
    """func(*args), or None where the objective cannot be computed there."""
    try:
        return func(*args)
    except (ObjectiveError,) + NUMERICAL_FAILURES:
        return None


def damped_direction(M, g, free):
    """d = −M⁻¹g on the free parameters (Cholesky; a little Levenberg damping if M is
    singular there), 0 on the others."""
    d = np.zeros(g.size)
    if not free.any():
        return d
    Mf = M[np.ix_(free, free)]
    scale = max(float(np.max(np.abs(np.diag(Mf)), initial=0.0)), 1e-300)
    for lam in (0.0, 1e-12, 1e-9, 1e-6, 1e-3, 1.0):
        try:
            d[free] = -spd_solve(Mf + lam * scale * np.eye(Mf.shape[0]), g[free])
            return d
        except (LinAlgError, ValueError):     # ValueError: a non-finite curvature
            continue
    d[free] = -g[free] / scale
    return d


def active_set_direction(M, g, x, lo, hi, p):
    """Gauss–Newton direction inside the bounds: a parameter whose step would leave
    [lower, upper] is moved to its bound and held there, the others re-solved given that
    move, until the full step is feasible (so x + αd is feasible for every α ∈ [0, 1])."""
    size = g.size
    th = x[:p]
    fixed = np.zeros(size, bool)
    dc = np.zeros(size)
    for _ in range(p + 1):
        d = damped_direction(M, g + M @ dc, ~fixed) + dc
        new = th + d[:p]
        viol = np.zeros(size, bool)
        viol[:p] = ~fixed[:p] & ((new < lo[:p]) | (new > hi[:p]))
        if not viol.any():
            return d
        fixed |= viol
        dc[:p] = np.where(fixed[:p], np.clip(new, lo[:p], hi[:p]) - th, 0.0)
    return dc


def stop_message(tol):
    return ("J unchanged in four significant digits" if tol is None
            else f"relative change of J below tol = {tol:g}")


def _total(passes):
    return sum(passes.values())


@dataclass
class Run:
    """What a driver leaves for :func:`build_result`."""
    point: Point | None
    x: np.ndarray
    converged: bool
    iterations: int
    trace: list
    message: str
    gradient_passes: int
    crb: np.ndarray | None = None
    crb_method: str = ""
    optimality: float = math.nan   # the remaining Newton step in CRB units (max over θ)
    covariance: np.ndarray | None = None   # of the estimates (θ and extras), behind the CRB


def gauss_newton(objective, max_iter, tol, stop="paper"):
    """The Gauss–Newton / Newton driver with step halving (module docstring). ``stop``:
    "paper" — J unchanged in four significant digits (or by ``tol``), with the predicted
    decrease as guard; "optimal" — the remaining Newton step, with the declared curvature,
    below OPTIMAL_STEP CRB in every parameter (:func:`optimality`), and the relative change
    of J below ``tol`` when one is given."""
    problem, p = objective.problem, objective.p
    lo, hi = objective.bounds()
    x = objective.start()
    before = _total(problem.passes)
    try:
        point = objective.evaluate(x)
    except (ObjectiveError,) + NUMERICAL_FAILURES as exc:
        trace = [Iteration(0, math.inf, x[:p].copy(), np.full(p, np.nan))]
        return Run(None, x, False, 0, trace, f"cannot evaluate at the start values: {exc}",
                   _total(problem.passes) - before)
    gradient_passes = _total(problem.passes) - before
    trace = [Iteration(0, point.cost, point.x[:p].copy(), point.gradient[:p].copy())]
    it, converged = 0, False
    final = final_point = None       # the judge's curvature, once computed at a point
    message = f"reached max_iter = {max_iter}"
    d = safely(objective.direction, point, lo, hi)
    if d is None or not np.all(np.isfinite(d)):
        return Run(point, point.x, False, 0, trace, "no step can be computed at the start "
                   "values (curvature not finite)", gradient_passes)
    # the remaining Newton step (CRB) at the point and at the one before
    now, before = optimality(point.curvature, point.gradient,
                             held_at_bounds(point.x, point.gradient, lo, hi))[1], math.inf
    while it < max_iter:
        predicted = objective.predicted(point, d)
        alpha = min(1.0, max_step(point.x[:p], d[:p], lo[:p], hi[:p]))
        trial = None
        for _ in range(MAX_HALVINGS):
            if not alpha > 0:
                break
            cand = safely(objective.step, point, d, alpha)
            if cand is not None and (cand.merit < point.merit or objective.accept_ties
                                     and cand.merit == point.merit):
                trial = cand
                break
            alpha *= 0.5
        if trial is None:
            converged = (converged_by(point.merit, point.merit - predicted, tol)
                         or predicted <= 1e-12 * abs(point.merit))
            if stop == "optimal":
                converged = optimality(point.curvature, point.gradient,
                                       held_at_bounds(point.x, point.gradient, lo, hi))[1] \
                    <= OPTIMAL_STEP
            message = ("no lower cost along the Gauss–Newton step, which predicts no "
                       "further decrease" if converged else "step halving found no lower cost")
            break
        objective.answer_likely = likely_last(now, before)
        try:
            new = objective.evaluate(trial)
        except (ObjectiveError,) + NUMERICAL_FAILURES as exc:
            message = f"gradient cannot be computed at iteration {it + 1}: {exc}"
            break
        it += 1
        d_new = safely(objective.direction, new, lo, hi)
        if d_new is None or not np.all(np.isfinite(d_new)):
            trace.append(Iteration(it, new.cost, new.x[:p].copy(), new.gradient[:p].copy()))
            point, message = new, "no step can be computed (curvature not finite)"
            break
        trace.append(Iteration(it, new.cost, new.x[:p].copy(), new.gradient[:p].copy()))
        before, now = now, optimality(new.curvature, new.gradient,
                                      held_at_bounds(new.x, new.gradient, lo, hi))[1]
        done = stop != "optimal" or now <= OPTIMAL_STEP
        if done and stop == "optimal" and objective.final_steps:
            final, final_point = objective.final_curvature(new), new
            _, still, definite = optimality(final, new.gradient,
                                            held_at_bounds(new.x, new.gradient, lo, hi))
            if definite and still > OPTIMAL_STEP:
                # the judge's (exact) curvature says not yet: one more step with it
                new.curvature, done, final, now = final, False, None, still
                d_new = safely(objective.direction, new, lo, hi)
                if d_new is None or not np.all(np.isfinite(d_new)):
                    point, message = new, "no step can be computed (curvature not finite)"
                    break
        if stop != "optimal" or tol is not None:     # an explicit tol applies as well
            done = done and converged_by(point.cost, new.cost, tol,
                                         predicted=objective.stop_guard(new, d_new))
        point, d = new, d_new
        if done:
            converged, message = True, stop_message(tol)
            break
    objective.answer_likely = False
    if converged and not np.all(np.isfinite(point.x)):
        converged, message = False, "non-finite estimates"
    if final is None or final_point is not point:
        final = objective.final_curvature(point)
    g_final = objective.final_gradient(point)
    with hessian_passes(problem):
        ident = safely(objective.identifiability, point)
    converged, message, crb, opt = judge(converged, message, final, g_final, objective.names,
                                         objective.curvature_label or "curvature", stop,
                                         held_at_bounds(point.x, g_final, lo, hi), ident)
    return Run(point, point.x, converged, it, trace, message, gradient_passes, crb,
               optimality=opt, covariance=covariance(final, ident))


def likely_last(now, before):
    """Whether the Gauss–Newton driver's next point likely ends the run: the remaining
    Newton step ``now`` (CRB), shrunk once more by its last contraction now/before (1 where
    it grew or is the first), is within LIKELY_LAST × OPTIMAL_STEP. Only a matter of cost
    (:meth:`Objective.identifiability`): a wrong guess costs the objective a little in
    that evaluation, a missed one a pass at the answer."""
    shrink = min(now / before, 1.0) if 0 < before < math.inf else 1.0
    return bool(now * shrink <= LIKELY_LAST * OPTIMAL_STEP)


@contextmanager
def counted_as(problem, suffix):
    """Passes made inside are counted as KIND + suffix (they do not serve the iterations:
    the benchmark's per-iteration CPU leaves out "_hessian" and "_check" passes)."""
    saved = dict(problem.passes)
    try:
        yield
    finally:
        for kind in list(problem.passes):
            extra = problem.passes[kind] - saved.get(kind, 0)
            if extra and not kind.endswith(suffix):
                problem.passes[kind] -= extra
                problem.passes[kind + suffix] += extra
                if not problem.passes[kind]:
                    del problem.passes[kind]


def hessian_passes(problem):
    """Passes made inside are counted as KIND_hessian: they serve a Hessian (for H_0 or the
    CRB), not the iterations."""
    return counted_as(problem, "_hessian")


GRADIENT_CHECK_STEPS = (1e-4, 1e-6)   # relative steps along the scaled direction
GRADIENT_CHECK_TOL = 1e-3             # relative disagreement that fails the check
GRADIENT_CHECK_ROUNDING = 1e3 * np.finfo(float).eps   # × |J| / h: the differences' rounding


def gradient_check(objective, x):
    """A plug-in's gradient against its own cost at the start values x: ∇J·d against the
    central difference (J(x + hd) − J(x − hd)) / 2h along a seeded random direction d
    (scaled by max(|x_i|, 1e-3)), at two steps h, so that truncation and rounding errors
    cannot both exceed the tolerance; a disagreement within the differences' rounding,
    GRADIENT_CHECK_ROUNDING·|J|/h (a start at the optimum, where ∇J·d is itself rounding),
    passes. "" when they agree (or the check cannot be made there:
    a point where the cost fails), else the message that makes the fit not converged: a
    stationary point of a wrong gradient is not an optimum. Passes counted as KIND_check."""
    with counted_as(objective.problem, "_check"):
        pt = safely(objective.evaluate, x, False)
        if pt is None or pt.gradient is None or not np.all(np.isfinite(pt.gradient)):
            return ""
        d = np.random.default_rng(0).standard_normal(x.size) * np.maximum(np.abs(x), 1e-3)
        gd, errs = float(pt.gradient @ d), []
        for h in GRADIENT_CHECK_STEPS:
            plus, minus = safely(objective.trial, x + h * d), safely(objective.trial, x - h * d)
            if plus is None or minus is None or not np.isfinite(plus.cost - minus.cost):
                return ""
            fd = (plus.cost - minus.cost) / (2 * h)
            floor = GRADIENT_CHECK_ROUNDING * abs(pt.cost) / h
            errs.append((max(abs(fd - gd) - floor, 0.0) / max(abs(fd), abs(gd), 1e-300), fd))
    err, fd = min(errs)
    if err <= GRADIENT_CHECK_TOL:
        return ""
    return (f"the gradient disagrees with the cost: along a random direction d at the start "
            f"values ∇J·d = {gd:.6g}, the cost's central differences {fd:.6g} (relative "
            f"error {err:.2g}); an answer where this gradient vanishes is not an optimum")


def quasi_newton_run(objective, max_iter, tol, crb="bfgs", initial_hessian="identity",
                     stop="paper"):
    """The paper's rank-two quasi-Newton driver on an objective (module docstring).

    ``stop="optimal"``: the iterations end at a relative change of J of OPTIMAL_TOL (or
    ``tol``); then the Hessian by central differences of the exact gradient decides — the
    remaining Newton step must be below OPTIMAL_STEP CRB — and, while it is not, the
    quasi-Newton method restarts from there with that Hessian (at most POLISH_ROUNDS
    times). ``stop="paper"``: the paper's four-digit rule (or ``tol``) alone."""
    problem = objective.problem
    last = {}
    measured = []      # passes of the first cost-and-gradient evaluation

    def evaluate(x):  # keeps the latest points: the answer's data without an extra pass
        before = _total(problem.passes)
        try:
            pt = objective.evaluate(x)
        except (ObjectiveError,) + NUMERICAL_FAILURES:
            return math.inf, None
        finally:
            if not measured:
                measured.append(_total(problem.passes) - before)
        if not math.isfinite(pt.cost):
            return math.inf, None
        if len(last) > 32:
            last.pop(next(iter(last)))
        last[x.tobytes()] = pt
        return pt.cost, pt.gradient

    def gradient_or_nan(x):  # for a finite-difference Hessian
        with hessian_passes(problem):
            pt = safely(objective.evaluate, x)
        return pt.gradient if pt is not None else np.full(objective.size, np.nan)

    def exact_hessian(x):   # the objective's own Hessian, else central differences
        if not objective.has_hessian:
            return hessian_by_differences(gradient_or_nan, x)
        with hessian_passes(problem):
            hess = safely(objective.hessian, x)
        return hess if hess is not None else np.full((objective.size,) * 2, np.nan)

    H0 = None
    x0 = objective.start()
    if initial_hessian == "differences":
        H0 = inverse_hessian_guess(exact_hessian(x0))
    elif initial_hessian == "tangent":
        with hessian_passes(problem):
            guess = safely(objective.hessian_guess, x0)
        if guess is None:     # the cheap curvature cannot be computed there: the exact one
            objective.note += ("; H_0 from the exact Hessian (the tangent pass's curvature "
                               "could not be computed at the start)")
        H0 = inverse_hessian_guess(guess if guess is not None else exact_hessian(x0))
    bounds = objective.bounds()
    p = objective.p

    def entry(i, f, x, g):      # the trace holds θ (extras such as initial states left out)
        g = np.full(x.size, np.nan) if g is None else g
        return Iteration(i, f, x[:p].copy(), g[:p].copy())

    qn = quasi_newton(evaluate, x0, max_iter, tol if stop == "paper" or tol is not None
                      else OPTIMAL_TOL, bounds=bounds, H0=H0, cost_floor=objective.cost_floor,
                      iteration=entry)
    trace, iterations, updates = list(qn.trace), qn.iterations, qn.updates
    hess, exact, ident = None, None, None
    started = qn.gradient is not None   # no gradient: the cost failed at the start values

    def judged_at(theta):   # the exact Hessian at θ and the identifiability matrix there
        hess = exact_hessian(theta)
        with hessian_passes(problem):
            ident = safely(objective.identifiability,
                           last.get(theta.tobytes()) or Point(theta, qn.cost, qn.gradient))
        return hess, ident

    if started and (stop == "optimal" or crb == "hessian"):
        hess, ident = judged_at(qn.theta)
    for _ in range(POLISH_ROUNDS if stop == "optimal" and started else 0):
        opt = optimality(hess, qn.gradient, held_at_bounds(qn.theta, qn.gradient, *bounds),
                         ident)[1]
        if opt <= OPTIMAL_STEP or iterations >= max_iter or not np.all(np.isfinite(hess)):
            break   # optimal, out of iterations, or no Hessian to restart from
        qn = quasi_newton(evaluate, qn.theta, max_iter - iterations, tol or OPTIMAL_TOL,
                          bounds=bounds, H0=inverse_hessian_guess(hess), iteration=entry)
        trace += [Iteration(iterations + t.iteration, t.cost, t.theta, t.gradient)
                  for t in qn.trace[1:]]
        iterations += qn.iterations
        updates += qn.updates
        hess, ident = judged_at(qn.theta)
    point = last.get(qn.theta.tobytes()) or safely(objective.evaluate, qn.theta)
    message, converged, opt = qn.message, qn.converged, math.nan
    if hess is not None:
        converged, message, exact, opt = judge(
            converged, message, hess, qn.gradient, objective.names, "Hessian", stop,
            held_at_bounds(qn.theta, qn.gradient, *bounds), ident)
    cov = covariance(hess, ident) if crb != "bfgs" else None
    if hess is None and started:
        message += ("; optimality not checked (stop=paper with crb=bfgs computes no exact "
                    "curvature: converged means the paper's rule only)")
    if crb == "bfgs" and updates == 0 and H0 is None:
        bounds = np.full(objective.size, np.inf)   # H is still the identity: no bound
        message += "; no rank-two update was made: CRB unknown (use crb=hessian)"
    elif crb == "bfgs":
        bounds = np.sqrt(np.clip(np.diag(qn.inverse_hessian), 0, None))
        cov = qn.inverse_hessian
        if updates < objective.size and initial_hessian != "differences":
            message += (f"; BFGS matrix from {updates} updates for "
                        f"{objective.size} parameters: CRB rough (crb=hessian is exact)")
    else:
        bounds = exact
    if point is None:
        point = Point(qn.theta, qn.cost, qn.gradient)
    return Run(point, qn.theta, converged, iterations, trace, message, measured[0], bounds,
               "BFGS matrix (paper eq. 36; approximate)" if crb == "bfgs"
               else objective.hessian_label, opt, cov)


def curvature_crb(objective, point, message):
    """sqrt(diag(M⁻¹)) of the declared curvature at the answer (inf if not positive definite)."""
    if point is None or point.curvature is None:
        return np.full(objective.size, math.inf), message
    crb, ok = crb_from_information(point.curvature)
    if not ok:
        message += f"; {objective.curvature_label or 'curvature'} not positive definite: " \
                   "CRB infinite"
    return crb, message


def build_result(method, objective, run, crb_method=None):
    """The FitResult of a run: θ̂ (the first p entries of x), CRBs, trace, measured passes."""
    problem, p = objective.problem, objective.p
    crb, message = run.crb, run.message
    if crb is None:
        crb, message = curvature_crb(objective, run.point, message)
    x0s = tuple(objective.initial_states(run.point) or ()) if run.point is not None else ()
    message += objective.note
    return FitResult(method=method.name, names=problem.model.names,
                     estimates=np.array(run.x[:p], dtype=float), crb=np.asarray(crb)[:p],
                     cost=run.point.cost if run.point is not None else math.inf,
                     converged=run.converged, iterations=run.iterations,
                     trace=tuple(run.trace), passes=dict(problem.passes),
                     gradient_passes=int(run.gradient_passes),
                     initial_states=x0s,
                     message=message, options=dict(objective.options),
                     optimality=run.optimality,
                     bounds=tuple(b[:p] for b in objective.bounds()),
                     covariance=(None if run.covariance is None
                                 else np.array(run.covariance[:p, :p])),
                     crb_method=crb_method or run.crb_method or objective.curvature_label)


def drive(method, objective, options):
    """Run ``method.driver`` on the objective and build the FitResult."""
    stop = options.get("stop", "optimal")
    driver = objective.driver or method.driver
    if driver == "gauss-newton":
        run = gauss_newton(objective, options["max_iter"], options["tol"], stop)
    elif driver == "quasi-newton":
        run = quasi_newton_run(objective, options["max_iter"], options["tol"],
                               crb="bfgs" if options.get("crb") == "bfgs" else "hessian",
                               initial_hessian=objective.initial_hessian
                               or options.get("initial_hessian", "identity"),
                               stop=stop)
    else:
        raise ValueError(f"{method.name}: unknown driver {driver!r}")
    result = build_result(method, objective, run)
    if not type(method).__module__.startswith("idbench.methods."):
        # a plug-in: its gradient is checked once (idbench's own are checked by its tests)
        wrong = gradient_check(objective, objective.start())
        result = copy.copy(result)     # (not dataclasses.replace: no second __post_init__)
        object.__setattr__(result, "passes", dict(objective.problem.passes))
        if wrong:
            result._not_converged(wrong, "a stationary point of a wrong gradient")
    return result
