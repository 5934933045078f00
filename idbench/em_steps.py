"""EM's steps (docs/methods.md §12; idbench.methods.em uses them): the smoothed covariances
and E-step sums, the exact M-step for θ (:func:`m_step`), and the M-step for the noise
covariances — Q and R in closed form from the smoothed second moments, the structures that
have one, and their part of the gradient by Fisher's identity.

A covariance (Q or R) splits into blocks: channels i, j are in one block when the entry
(i, j) is not zero or they share a parameter. Each block is fixed (numbers), or

* ``scale``: a parameter times a fixed matrix, B = θ_i·C (``diag = ["r1", "r2"]`` is two such
  1×1 blocks; ``[["q", 0], [0, "2*q"]]`` one with C = diag(1, 2));
* ``free``: every entry its own parameter, B_ab = c_ab·θ_(ab) (a full symmetric matrix).

Given the α-weighted residual moments of a block — for each measurement pattern p, n_p
samples and E_p = Σ E[ε_sε_sᵀ | Z] over the channels s of the block present in p — the
expected complete-data NLL ½Σ_p (n_p ln|B_s| + tr(B_s⁻¹E_p)) is maximized by

    scale:  θ_i = Σ_p tr(C_s⁻¹E_p) / Σ_p n_p·dim(s)          (any missing channels)
    free:   B = Σ_p E_p / Σ_p n_p                              (channels measured together)

Anything else (an offset, a parameter shared by two blocks or by Q and R, a structural zero
inside a free block, a non-affine entry) is refused by :func:`noise_blocks`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .expr import affine_form
from .linalg import positive_definite, spd_solve, sym
from .optimize import max_step

SUPPORTED = ("EM's closed-form M-step needs every block of the covariance to be one parameter "
             "times fixed numbers (e.g. diag = [\"r1\", \"r2\"] or [[\"q\", 0], [0, \"2*q\"]]) or "
             "fully free (one parameter per entry); smoothing-ml or filter-error-ml estimate "
             "any structure")


@dataclass(frozen=True)
class Block:
    key: str              # "Q" or "R"
    idx: np.ndarray       # the rows/columns of Q or R it covers
    kind: str             # "scale" | "free"
    C: np.ndarray         # scale: C (positive definite); free: the coefficient of each entry
    par: np.ndarray       # scale: the θ index, shape (); free: θ index per entry (d, d)
    sign: float = 1.0     # scale: B = sign·θ_i·C

    def matrix(self, theta):
        """B at θ."""
        return (self.sign * theta[self.par] if self.kind == "scale" else theta[self.par]) * self.C


def _components(d, links):
    """Connected components of {0..d−1} under the pairs ``links`` (sorted lists)."""
    root = list(range(d))

    def find(i):
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i
    for i, j in links:
        root[find(i)] = find(j)
    comps = {}
    for i in range(d):
        comps.setdefault(find(i), []).append(i)
    return list(comps.values())


def process_weight(Gw, Q):
    """W = (ΓwQΓwᵀ)⁺ (eigen-decomposition; directions without process noise get 0)."""
    Sw = Gw @ Q @ Gw.T
    vals, vecs = np.linalg.eigh(0.5 * (Sw + Sw.T))
    keep = vals > 1e-12 * max(float(np.max(vals, initial=0.0)), 1e-300)
    return (vecs[:, keep] / vals[keep]) @ vecs[:, keep].T, vecs[:, keep]


@dataclass
class Moments:
    """The E-step's α-weighted sums (docs/methods.md §12), ξ_k = [x_k; u_k]: over transitions
    (T of them) S = ΣE[ξ_kξ_kᵀ], C = ΣE[x_{k+1}ξ_kᵀ], X = ΣE[x_{k+1}x_{k+1}ᵀ]; per measurement
    pattern (mask → [mask, n_p, S_p = ΣE[ξξᵀ], Cz_p = Σz ξ̂ᵀ, Z_p = Σz zᵀ])."""
    T: float
    S: np.ndarray
    C: np.ndarray
    X: np.ndarray
    patterns: dict

    def residuals(self, F, G):
        """Σ E[(x_{k+1} − Fξ_k)(…)ᵀ] and [(mask, n_p, Σ E[(z − Gξ)(…)ᵀ])] at [Φ Γu] = F,
        [H D] = G (absent channels of z are 0 and not used)."""
        def second(A, C, S, X):
            AC = A @ C.T
            return sym(X - AC - AC.T + A @ S @ A.T)
        return (second(F, self.C, self.S, self.X),
                [(mask, n, second(G, Cz, Sp, Z)) for mask, n, Sp, Cz, Z in self.patterns.values()])


def second_moment(x, P):
    """Σ_k x_kx_kᵀ + Σ_k P_k (P on the leading block), symmetrized."""
    S = x.T @ x
    S[:P.shape[1], :P.shape[1]] += P.sum(axis=0)
    return sym(S)


def noise_model(problem, Gw):
    """(blocks of :func:`noise_blocks`, Γw⁺ = (ΓwᵀΓw)⁻¹Γwᵀ or None without Q parameters) for
    EM; InputError for what its closed forms cannot take: a prior on a noise parameter, a
    free block of R whose channels are not measured together, Q parameters with a Γw not of
    full column rank (then w_k is not determined by the state increments)."""
    model, src = problem.model, problem.model.source
    blocks = noise_blocks(model)
    for name, w in zip(model.names, problem.prior_weight):
        if w > 0 and name in model.noise_parameters:
            raise InputError(src, f"parameters.{name}.prior_std", "a prior on a noise "
                             "parameter: EM's closed-form M-step for Q and R has none")
    check_patterns(blocks, np.vstack([man.patterns[1] for man in problem.dataset.maneuvers]),
                   src)
    if "Q" not in model.noise:
        return blocks, None
    rank = np.linalg.matrix_rank(Gw)
    if rank < Gw.shape[1]:
        raise InputError(src, "matrices.Gamma_w", f"rank {rank} < {Gw.shape[1]} noise channels: "
                         "EM estimates Q only when w_k is determined by the state increments "
                         "(full column rank); smoothing-ml or filter-error-ml estimate it")
    return blocks, spd_solve(Gw.T @ Gw, Gw.T)


def noise_blocks(model):
    """The blocks of Q and R that hold parameters (module docstring); InputError naming the
    first entry of a structure without a closed form."""
    src, index = model.source, {name: i for i, name in enumerate(model.names)}
    blocks, owner = [], {}
    for key, mat in model.noise.items():
        forms, links, where = {}, [], {}
        for r, c, ex in mat.entries:
            forms[(r, c)] = affine_form(ex)
            if forms[(r, c)] is None:
                raise InputError(src, f"noise.{key}[{r}][{c}]", f"parameter {min(ex.names)!r} "
                                 f"enters non-affinely: {SUPPORTED}")
            links.append((r, c))
            for name in ex.names:
                links.append((r, where.setdefault(name, r)))
        links += [tuple(rc) for rc in np.argwhere(mat.constant != 0)]
        for comp in _components(mat.constant.shape[0], links):
            cells = [(r, c) for r in comp for c in comp]
            names = sorted({n for rc in cells if rc in forms for n in forms[rc][1]})
            if not names:
                continue
            block = _classify(src, key, comp, cells, forms, mat.constant, names, index)
            for name in names:
                if name in owner:
                    raise InputError(src, f"parameters.{name}", f"enters two blocks of the noise "
                                     f"covariances ({owner[name]} and noise.{key}): {SUPPORTED}")
                owner[name] = f"noise.{key}"
            blocks.append(block)
    return blocks


def _classify(src, key, comp, cells, forms, constant, names, index):
    def refuse(rc, what):
        raise InputError(src, f"noise.{key}[{rc[0]}][{rc[1]}]", f"{what}: {SUPPORTED}")
    d = len(comp)
    C, par = np.zeros((d, d)), np.full((d, d), -1)
    for a, b in np.ndindex(d, d):
        rc = cells[a * d + b]
        if rc not in forms:
            if constant[rc]:
                refuse(rc, f"a fixed number beside parameter {names[0]!r}")
            continue
        c0, coefs = forms[rc]
        if c0 or len(coefs) != 1:
            refuse(rc, "an offset or several parameters in one entry")
        (name, C[a, b]), = coefs.items()
        par[a, b] = index[name]
    idx = np.array(comp)
    if len(names) == 1:
        sign = 1.0 if C[0, 0] > 0 else -1.0
        return Block(key, idx, "scale", sign * C, np.array(index[names[0]]), sign)
    for a, b in np.ndindex(d, d):
        same = (par == par[a, b]).sum()
        if par[a, b] < 0 or same != (1 if a == b else 2):
            refuse(cells[a * d + b], "a zero or a repeated parameter inside a block of several "
                   "parameters")
    return Block(key, idx, "free", C, par)


def check_patterns(blocks, masks, src):
    """A free block of R with several channels needs them measured together (else its exact
    M-step has no closed form): InputError naming it."""
    for bl in blocks:
        if bl.key == "R" and bl.kind == "free" and len(bl.idx) > 1:
            seen = masks[:, bl.idx]
            if np.any(seen.any(axis=1) & ~seen.all(axis=1)):
                raise InputError(src, f"noise.R[{bl.idx[0]}][{bl.idx[1]}]", "a block of free "
                                 "entries whose channels are not always measured together "
                                 f"(missing values in some of them): {SUPPORTED}")


def block_step(bl, theta, stats, lo, hi):
    """θ with the block's parameters at the maximizer of ½Σ_p(n_p ln|B_s| + tr(B_s⁻¹E_p))
    (module docstring), clipped to the bounds; ``stats``: (present mask, n_p, E_p) on the
    full covariance. The block is left where it was if it saw no sample or the clipped B
    is not positive definite."""
    num, den, E = 0.0, 0.0, np.zeros(bl.C.shape)
    for mask, count, Ep in stats:
        s = np.flatnonzero(mask[bl.idx])
        if s.size:
            Es = Ep[np.ix_(bl.idx[s], bl.idx[s])]
            if bl.kind == "scale":
                num += float(np.trace(spd_solve(bl.C[np.ix_(s, s)], Es)))
                den += count * s.size
            else:
                E += Es
                den += count
    if den == 0.0:
        return theta
    new = theta.copy()
    new[bl.par] = bl.sign * num / den if bl.kind == "scale" else sym(E / den) / bl.C
    new = np.clip(new, lo, hi)
    return new if positive_definite(bl.matrix(new)) else theta


def covariance_gradient(B, stats):
    """∂/∂B of ½Σ_p (n_p ln|B_s| + tr(B_s⁻¹E_p)) = ½Σ_p embed(B_s⁻¹(n_pB_s − E_p)B_s⁻¹)."""
    G = np.zeros(B.shape)
    for mask, count, Ep in stats:
        s = np.flatnonzero(mask)
        if s.size == 0:
            continue
        Bs = B[np.ix_(s, s)]
        X = spd_solve(Bs, count * Bs - Ep[np.ix_(s, s)])
        G[np.ix_(s, s)] += 0.5 * sym(spd_solve(Bs, X.T))
    return G


# -- the E-step's smoothed covariances and sums, the M-step for θ ----------------------

def smoothed_covariances(system, maneuver, P0):
    """(Cov(x_k|Z) (N, n, n), Cov(x_{k+1}, x_k|Z) (N−1, n, n)) by the RTS pass
    idbench.kernels.rts_covariances."""
    from idbench.kernels import rts_covariances
    ok, Ps, Plag = rts_covariances(system.Phi, system.Gamma_w, system.H, system.Q, system.R,
                                   maneuver.mask, np.asarray(P0, float))
    if not ok:
        raise np.linalg.LinAlgError("covariance not positive definite in the RTS pass")
    return Ps, Plag


def add_block(M, b, F, W, S, C, F0):
    """M, b += one block of the expected complete-data NLL (:meth:`EMObjective.e_step`)."""
    M += np.einsum("iab,jad,db->ij", F, np.einsum("ac,jcd->jad", W, F), S)
    b += np.einsum("iab,ab->i", F, W @ (C - F0 @ S))


def m_step(M, b, theta, lo, hi):
    """θ_new = M⁻¹b (Cholesky); active bounds held, the step cut at the first bound."""
    fixed = np.zeros(theta.size, dtype=bool)
    for _ in range(theta.size + 1):
        free, target = ~fixed, theta.copy()
        if free.any():
            target[free] = spd_solve(M[np.ix_(free, free)],
                                     b[free] - M[np.ix_(free, fixed)] @ theta[fixed])
        out = free & (((theta <= lo) & (target < theta)) | ((theta >= hi) & (target > theta)))
        if not out.any():
            break
        fixed |= out
    d = target - theta
    return np.clip(theta + min(1.0, max_step(theta, d, lo, hi)) * d, lo, hi)


def remaining_decrease(previous, last):
    """Aitken: last·ρ/(1−ρ) at the rate ρ = last/previous; ∞ unless ρ < 1, 0 once J is flat."""
    if last <= 0.0:
        return 0.0
    rho = last / previous if math.isfinite(previous) and previous > 0.0 else math.inf
    return last * rho / (1.0 - rho) if rho < 1.0 else math.inf
