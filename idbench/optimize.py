"""Quasi-Newton machinery: rank-two inverse update (paper App. B, eq. B4), Wolfe line search,
the paper's stopping rule, and the Gauss–Newton step with step halving (docs/methods.md §3)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def bfgs_inverse_update(Hk, p, q):
    """Eq. B4: H + (1 + qᵀHq/pᵀq) ppᵀ/pᵀq − (p qᵀH + H q pᵀ)/pᵀq; unchanged if pᵀq ≤ 0."""
    pq = float(p @ q)
    if not pq > 1e-300 * max(1.0, float(p @ p)):
        return Hk, False
    Hq = Hk @ q
    c = (1.0 + float(q @ Hq) / pq) / pq
    # p qᵀH + H q pᵀ = p Hqᵀ + Hq pᵀ (H symmetric): one symmetric rank-two term
    return Hk + c * np.outer(p, p) - (np.outer(p, Hq) + np.outer(Hq, p)) / pq, True


def four_digits_unchanged(j_old, j_new):
    """The paper's rule (§III): J agrees to four significant digits between iterations,
    read as |ΔJ| below half a unit of J's fourth significant digit."""
    if not (math.isfinite(j_old) and math.isfinite(j_new)):
        return False
    scale = abs(j_new) if j_new != 0.0 else abs(j_old)
    if scale == 0.0:
        return True
    unit = 10.0 ** (math.floor(math.log10(scale)) - 3)
    return abs(j_new - j_old) < 0.5 * unit


def converged_by(j_old, j_new, tol, predicted=0.0):
    """``tol`` None: the paper's rule; else relative change of J below ``tol``.

    ``predicted`` (≥ 0) is the decrease the quasi-Newton model still expects, ½∇JᵀH∇J; it
    must be below the same threshold, so that one poor step does not pass for convergence.
    """
    if tol is None:
        return (four_digits_unchanged(j_old, j_new)
                and four_digits_unchanged(j_new, j_new - predicted))
    scale = tol * max(abs(j_new), 1e-300)
    return abs(j_new - j_old) <= scale and predicted <= scale


@dataclass
class LineSearchResult:
    alpha: float
    f: float
    g: np.ndarray | None
    evaluations: int
    ok: bool


def _cubic_min(a, fa, da, b, fb, db):
    """Minimizer of the cubic interpolating (a, fa, da), (b, fb, db); None if undefined."""
    d1 = da + db - 3.0 * (fa - fb) / (a - b)
    disc = d1 * d1 - da * db
    if disc < 0:
        return None
    d2 = math.copysign(math.sqrt(disc), b - a)
    denom = db - da + 2.0 * d2
    if denom == 0:
        return None
    return b - (b - a) * (db + d2 - d1) / denom


def wolfe_line_search(evaluate, theta, direction, f0, g0, alpha0=1.0, max_alpha=math.inf,
                      c1=1e-4, c2=0.9, max_evals=30):
    """Strong-Wolfe line search (Nocedal & Wright, Alg. 3.5–3.6, cubic interpolation).

    ``evaluate(θ)`` returns (J, ∇J); a non-finite J at a trial point makes the search back
    off (α ← α/10). Each evaluation is one pass of the calling method, counted by it.
    The result is the best point found with J < J(0); ``ok`` says whether it met Wolfe.
    """
    d0 = float(g0 @ direction)
    if not d0 < 0:
        return LineSearchResult(0.0, f0, g0, 0, False)
    evals = 0
    best = [0.0, f0, g0]

    def phi(a):
        nonlocal evals
        evals += 1
        f, g = evaluate(theta + a * direction)
        if not math.isfinite(f) or g is None or not np.all(np.isfinite(g)):
            return (a, math.inf, None, math.nan)
        if f < best[1]:
            best[:] = [a, f, g]
        return (a, f, g, float(g @ direction))

    def done(ok):
        return LineSearchResult(best[0], best[1], best[2], evals, ok and best[0] > 0)

    def wolfe(pt):
        return pt[1] <= f0 + c1 * pt[0] * d0 and abs(pt[3]) <= -c2 * d0

    prev = (0.0, f0, g0, d0)
    a = min(alpha0, max_alpha)
    while evals < max_evals:
        cur = phi(a)
        if not math.isfinite(cur[1]):
            a = prev[0] + 0.1 * (a - prev[0])
            continue
        if cur[1] > f0 + c1 * a * d0 or (prev[0] > 0 and cur[1] >= prev[1]):
            return done(_zoom(phi, prev, cur, f0, d0, c1, wolfe, evals, max_evals))
        if wolfe(cur):
            return done(True)
        if cur[3] >= 0:
            return done(_zoom(phi, cur, prev, f0, d0, c1, wolfe, evals, max_evals))
        if a >= max_alpha:
            return done(True)
        prev = cur
        a = min(4.0 * a, max_alpha)
    return done(False)


def _zoom(phi, lo, hi, f0, d0, c1, wolfe, evals, max_evals):
    """Shrink [lo, hi] (lo: lower J, satisfies sufficient decrease) to a Wolfe point."""
    for _ in range(max_evals - evals):
        a = None
        if math.isfinite(hi[1]) and math.isfinite(hi[3]):
            a = _cubic_min(lo[0], lo[1], lo[3], hi[0], hi[1], hi[3])
        left, right = min(lo[0], hi[0]), max(lo[0], hi[0])
        if a is None or not left + 0.1 * (right - left) <= a <= right - 0.1 * (right - left):
            a = 0.5 * (lo[0] + hi[0])
        cur = phi(a)
        if not math.isfinite(cur[1]) or cur[1] > f0 + c1 * a * d0 or cur[1] >= lo[1]:
            hi = cur
        else:
            if wolfe(cur):
                return True
            if cur[3] * (hi[0] - lo[0]) >= 0:
                hi = lo
            lo = cur
        if abs(hi[0] - lo[0]) <= 1e-14 * max(1.0, abs(lo[0])):
            break
    return False


@dataclass
class QuasiNewtonRun:
    theta: np.ndarray
    cost: float
    gradient: np.ndarray
    inverse_hessian: np.ndarray
    trace: list
    iterations: int
    converged: bool
    message: str
    updates: int = 0        # rank-two updates that went into inverse_hessian


def polyak_step(f, g, d, floor):
    """α with f + α ∇Jᵀd = floor: (f − floor)/(−∇Jᵀd), positive along a descent d."""
    slope = -float(g @ d)
    return (f - floor) / slope if slope > 0 and f > floor else 1.0


def first_step_length(theta, g):
    """Trial α of the first (steepest-descent) step: no parameter moves by more than a tenth
    of the largest |θ_i| (or 0.1); the line search expands from there."""
    scale = 0.1 * max(1.0, float(np.max(np.abs(theta), initial=0.0)))
    return min(1.0, scale / max(float(np.max(np.abs(g))), 1e-300))


def at_rounding_level(f, g, d):
    """The decrease predicted along d, −∇Jᵀd, is below what J can resolve (1e-12 |J|)."""
    return -float(g @ d) <= 1e-12 * max(abs(f), 1e-300)


def projected_direction(Hk, g, theta, lo, hi):
    """−H∇J restricted to the parameters not held at a bound (an active bound is one the
    step would cross); the reduced direction uses H's free block. Returns (d, free);
    ``lo`` None means no bounds."""
    free = np.ones(theta.size, dtype=bool)
    if lo is None or not (np.any(theta <= lo) or np.any(theta >= hi)):
        return -(Hk @ g), free
    for _ in range(theta.size + 1):
        d = np.zeros_like(theta)
        d[free] = -Hk[np.ix_(free, free)] @ g[free]
        blocked = free & (((theta <= lo) & (d < 0)) | ((theta >= hi) & (d > 0)))
        if not blocked.any():
            return d, free
        free &= ~blocked
    return np.zeros_like(theta), free


def max_step(theta, d, lo, hi):
    """Largest α with θ + α d inside [lo, hi] (∞ without bounds; ``lo`` None: none)."""
    if lo is None or not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return math.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(d > 0, (hi - theta) / d, np.inf)
        dn = np.where(d < 0, (lo - theta) / d, np.inf)
    return float(min(np.min(up, initial=np.inf), np.min(dn, initial=np.inf)))


def quasi_newton(evaluate, theta0, max_iter, tol, bounds=None, iteration=None,
                 scale_h0=True, H0=None, cost_floor=None):
    """Paper eq. 10 with the rank-two update (B4): θ ← θ − α H ∇J, H_0 = I.

    The first iteration is steepest descent, as in the paper. With ``scale_h0`` the identity
    is rescaled by pᵀq/qᵀq before the first update (Nocedal & Wright eq. 6.20), which
    removes the units of θ and J from H; without it H_0 = I exactly (the paper's choice).
    ``evaluate(θ)`` → (J, ∇J) (J = inf where the model cannot be evaluated);
    ``cost_floor``: a known lower bound of J (0 for a sum of squares); the first trial step
    is then Polyak's, α = (J − floor)/|∇J|², the step that would reach the floor if J
    fell linearly. ``H0``: a starting inverse Hessian instead of the identity (then the
    first step is a Newton step, α = 1 first, and no rescaling). ``bounds`` (lo, hi):
    parameters at a bound that the step would cross are held there (projected direction)
    and steps stop at the first bound; ``iteration`` builds a trace entry. Stops by
    :func:`converged_by` on J.
    """
    from .result import Iteration
    iteration = iteration or Iteration
    theta = np.array(theta0, dtype=float)
    f, g = evaluate(theta)
    if not math.isfinite(f) or not np.all(np.isfinite(g)):
        return QuasiNewtonRun(theta, f, g, np.eye(theta.size), [iteration(0, f, theta, g)], 0,
                              False, "cost or gradient not finite at the start values")
    Hk = np.eye(theta.size) if H0 is None else np.array(H0, dtype=float)
    scale_h0 = scale_h0 and H0 is None
    trace = [iteration(0, f, theta.copy(), g.copy())]
    message = f"reached max_iter = {max_iter}"
    converged = False
    it = 0
    updates = 0
    lo, hi = bounds if bounds is not None else (None, None)
    if lo is not None and not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        lo = hi = None
    identity = np.eye(theta.size)
    while it < max_iter:
        d, free = projected_direction(Hk, g, theta, lo, hi)
        if not g @ d < 0:
            Hk = identity
            d, free = projected_direction(Hk, g, theta, lo, hi)
        if not np.any(d):
            converged = True
            message = ("gradient is zero" if free.all() else
                       "projected gradient is zero (parameters held at bounds: "
                       + ", ".join(str(i) for i in np.flatnonzero(~free)) + ")")
            break
        alpha0 = 1.0
        if it == 0 and H0 is None:
            alpha0 = (polyak_step(f, g, d, cost_floor) if cost_floor is not None
                      else first_step_length(theta, d))
        ls = wolfe_line_search(evaluate, theta, d, f, g, alpha0=alpha0,
                               max_alpha=max_step(theta, d, lo, hi))
        if ls.alpha == 0.0 and at_rounding_level(f, g, d):
            converged, message = True, "no lower cost at machine precision"
            break
        if ls.alpha == 0.0 and not np.array_equal(Hk, identity):
            # a stale H: restart once in the steepest-descent direction
            d_sd, free = projected_direction(identity, g, theta, lo, hi)
            ls = wolfe_line_search(evaluate, theta, d_sd, f, g,
                                   alpha0=first_step_length(theta, d_sd),
                                   max_alpha=max_step(theta, d_sd, lo, hi))
            if ls.alpha > 0.0:
                Hk, d = identity, d_sd
        if ls.alpha == 0.0:
            message = "line search found no lower cost"
            converged = False
            break
        it += 1
        theta_new = theta + ls.alpha * d if lo is None else np.clip(theta + ls.alpha * d, lo, hi)
        step = theta_new - theta
        g_new = ls.g
        if it == 1 and scale_h0:
            y = g_new - g
            if step @ y > 0:
                Hk = (step @ y) / (y @ y) * np.eye(theta.size)
        Hk, updated = bfgs_inverse_update(Hk, step, g_new - g)
        updates += updated
        trace.append(iteration(it, ls.f, theta_new.copy(), g_new.copy()))
        done = converged_by(f, ls.f, tol, predicted=0.5 * float(g_new @ Hk @ g_new))
        theta, f, g = theta_new, ls.f, g_new
        if done:
            converged = True
            message = ("J unchanged in four significant digits" if tol is None
                       else f"relative change of J below tol = {tol:g}")
            break
    if converged and not np.all(np.isfinite(theta)):
        converged, message = False, "non-finite estimates"
    return QuasiNewtonRun(theta, f, g, Hk, trace, it, converged, message, updates)


def hessian_by_differences(gradient, theta, rel_step=1e-5, floor=1e-3):
    """∇²J by central differences of the exact gradient (2p gradient evaluations), steps
    h_j = rel_step·max(|θ_j|, floor): relative to the parameter, so that a small one (a
    noise variance of 1e-5, say) is not stepped by its own size — which overstates the
    curvature of ½ln r + e²/2r several times and makes its CRB too small."""
    Hs = hessian_columns(gradient, theta, range(theta.size), rel_step, floor)
    return 0.5 * (Hs + Hs.T)


def hessian_columns(gradient, theta, columns, rel_step=1e-5, floor=1e-3):
    """The columns ``columns`` of ∇²J by central differences of the exact gradient, steps
    as :func:`hessian_by_differences` (2 gradient evaluations per column); (p, len)."""
    columns = list(columns)
    out = np.zeros((theta.size, len(columns)))
    for c, j in enumerate(columns):
        h = rel_step * max(floor, abs(theta[j]))
        e = np.zeros(theta.size)
        e[j] = h
        out[:, c] = (gradient(theta + e) - gradient(theta - e)) / (2 * h)
    return out


def inverse_hessian_guess(hess):
    """A starting H for the quasi-Newton method: ∇²J⁻¹ where ∇²J is positive definite
    (Cholesky), else diag(1/|∂²J/∂θ_i²|) (floored at 1e-12 of the largest): each parameter
    on its own scale, no trust in the off-diagonal curvature of a start that is not convex.
    Measured against the alternatives (BO-105 with its 11 noise variances, the scalar
    example with q and r, four two-output noise fits): damping ∇²J + μI unscaled left the
    variances (1e4 times smaller than the derivatives) where they started; the
    absolute-value modification V|Λ|⁻¹Vᵀ sent the scalar example's q to its bound from a
    far start; Levenberg damping in the scaled parameters took 160–300 iterations where
    this takes 80–85 on BO-105's noise fit (though 23 against 52 on BO-105's BFGS)."""
    from scipy.linalg import cho_factor, cho_solve
    hess = 0.5 * (hess + hess.T)
    try:
        return cho_solve(cho_factor(hess), np.eye(hess.shape[0]))
    except (np.linalg.LinAlgError, ValueError):   # ValueError: a non-finite entry
        pass
    diag = np.abs(np.diag(hess))
    diag = np.where(np.isfinite(diag), diag, 0.0)
    diag = np.maximum(diag, max(1e-12 * float(diag.max(initial=0.0)), 1e-300))
    return np.diag(1.0 / diag)


def crb_from_information(M):
    """sqrt(diag(M⁻¹)) by Cholesky; inf where M is not positive definite (eq. 36)."""
    from scipy.linalg import cho_factor, cho_solve
    if not np.all(np.isfinite(M)):       # e.g. a difference step outside a bound
        return np.full(M.shape[0], math.inf), False
    try:
        c = cho_factor(M)
    except np.linalg.LinAlgError:
        return np.full(M.shape[0], math.inf), False
    cov = cho_solve(c, np.eye(M.shape[0]))   # diag(M⁻¹) from the factor already made
    return np.sqrt(np.clip(np.diag(cov), 0, None)), True
