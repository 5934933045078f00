"""JAX as a measured peer of idbench's engine (``idbench bench perf``; optional extra
``idbench[jax]``, docs/results.md §perf).

Three costs of one fully measured maneuver, written in JAX (float64) on the model's own
parameterization and differentiated by ``jax.value_and_grad`` (reverse mode), each with the
prior term ½(θ − θ_0)ᵀΘ⁻¹(θ − θ_0) of docs/methods.md §2:

* ``jax-ml-exact`` — the exact time-varying filter-error likelihood (docs/methods.md §3,
  ``steady_state=false``): the Kalman filter from (x̄_0, P_0) with covariance propagation,
  J = ½Σ_k(e_kᵀΣ_k⁻¹e_k + ln|Σ_k|), Σ_k = HP_{k|k−1}Hᵀ + R (Cholesky factors, no inverse);
  the function filter-error-ml (exact) and smoothing-ml minimize (both without ½M_s ln 2π);
* ``jax-ml-steady`` — the steady-state likelihood (§3, ``steady_state=true``): P from the
  filter DARE, solved inside JAX by a fixed count (:data:`DOUBLING_STEPS`) of
  structure-preserving doubling steps (:func:`dare_doubling`) and differentiated through
  them (no implicit differentiation: the iterates converge quadratically, and so do their
  derivatives); the predictor-form filter from x̄_0, J = ½Σν_kᵀR̄⁻¹ν_k + ½N ln|R̄|;
* ``jax-jstar-steady`` — J*, the cost smoothing-id minimizes (§2), in its innovations
  form J* = ½Σ_k e_kᵀΣ_k⁻¹e_k over the Kalman filter from (x̄_0, P_0) (§2, "Concentrated
  cost"), with the gains frozen once P_k has converged: the first E samples
  (:func:`transient_length`, fixed when the peer is built) propagate P_k, the rest use the
  gain of P_E — the same freezing as idbench's steady smoother, exact to rounding.

The system matrices come from θ as :meth:`idbench.model.Model.evaluate` builds them: the
affine entries as one scatter of the model's own layout, the other entries by walking their
parse trees, and for a continuous model the zero-order hold through
``jax.scipy.linalg.expm`` of the augmented matrix (docs/methods.md §1).
:meth:`Peer.check_system` and :meth:`Peer.check` hold the matrices and the costs and
gradients to idbench's own (perf runs both at every measured size).

One thread: :func:`load` sets :data:`XLA_FLAGS` before jax is first imported (a jax imported
earlier keeps its own flags). Compilation is timed apart (:meth:`Peer.compile`,
ahead of time: ``jit(...).lower(...).compile()``); a timed call is the compiled executable
on arrays already on the device, with ``block_until_ready``.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

LABELS = ("jax-ml-exact", "jax-ml-steady", "jax-jstar-steady")
# the idbench implementation (an idbench.perf row) that computes the same cost and gradient
REFERENCE = {"jax-ml-exact": "filter-error-ml-adjoint-exact",
             "jax-ml-steady": "filter-error-ml-adjoint",
             "jax-jstar-steady": "smoothing-id-steady"}
MISSING = "JAX not installed: pip install idbench[jax]"
XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
DOUBLING_STEPS = 40      # SDA steps: error ~ ρ(A_f)^(2^k), converged long before 40
UNROLL = 4               # lax.scan unroll of the Kalman filter (BO-105: 13 % faster; the
                         # steady recursion gains nothing from it)
MATRIX_TOL, COST_TOL = 1e-10, 1e-8


def load():
    """The jax module with float64 enabled, or None when JAX cannot be imported."""
    if "jax" not in sys.modules:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + XLA_FLAGS).strip()
    try:
        import jax
    except ImportError:
        return None
    jax.config.update("jax_enable_x64", True)
    return jax


def available():
    return load() is not None


# -- θ ↦ system matrices ------------------------------------------------------------------

def _tree(node, theta, index):
    """An expression's parse tree (idbench.expr) evaluated on JAX scalars."""
    kind = node[0]
    if kind == "num":
        return node[1]
    if kind == "name":
        return theta[index[node[1]]]
    if kind == "neg":
        return -_tree(node[1], theta, index)
    a, b = _tree(node[1], theta, index), _tree(node[2], theta, index)
    if kind == "+":
        return a + b
    if kind == "-":
        return a - b
    return a * b if kind == "*" else a / b


def system_function(model):
    """θ ↦ (Φ, Γu, Γw, H, D, Q, R) in JAX, as Model.evaluate builds them (docs/methods.md §1:
    continuous time through expm([[A, B, B_w], [0, 0, 0], [0, 0, 0]]·dt))."""
    jax = load()
    jnp = jax.numpy
    st = model._structure()
    const = np.asarray(st["const"])
    pos, par, coef = st["aff_pos"], st["aff_par"], st["aff_coef"]
    n, nu = model.n, len(model.inputs)

    def system(theta):
        flat = jnp.asarray(const).at[pos].add(coef * theta[par])
        for p_, _, ex in st["general"]:
            flat = flat.at[p_].set(_tree(ex.tree, theta, st["index"]))
        mats = {k: flat[o:o + size].reshape(shape)
                for k, (o, size, shape) in st["offsets"].items()}
        if model.time == "continuous":
            top = jnp.concatenate([mats["A"], mats["B"], mats["B_w"]], axis=1) * model.dt
            Mc = jnp.concatenate([top, jnp.zeros((top.shape[1] - n, top.shape[1]))])
            E = jax.scipy.linalg.expm(Mc)
            Phi, Gu, Gw = E[:n, :n], E[:n, n:n + nu], E[:n, n + nu:]
        else:
            Phi, Gu, Gw = mats["Phi"], mats["Gamma_u"], mats["Gamma_w"]
        Q, R = (mats[k] if k in model.noise else jnp.asarray(getattr(model, k))
                for k in ("Q", "R"))
        return Phi, Gu, Gw, mats["H"], mats["D"], Q, R
    return system


# -- the filters -------------------------------------------------------------------------------

def _sym(A):
    return 0.5 * (A + A.T)


def dare_doubling(Phi, H, R, GQG, steps=DOUBLING_STEPS):
    """P of the filter DARE P = ΦP(I + HᵀR⁻¹HP)⁻¹Φᵀ + ΓwQΓwᵀ (docs/methods.md §3) by the
    structure-preserving doubling algorithm: A_0 = Φᵀ, G_0 = HᵀR⁻¹H, X_0 = ΓwQΓwᵀ,
    A' = A(I + GX)⁻¹A, G' = G + A(I + GX)⁻¹GAᵀ, X' = X + AᵀX(I + GX)⁻¹A; X → P."""
    jax = load()
    jnp, sl = jax.numpy, jax.scipy.linalg
    n = Phi.shape[0]
    Lr = jnp.linalg.cholesky(R)
    Hw = sl.solve_triangular(Lr, H, lower=True)

    def body(_, s):
        A, G, X = s
        V = jnp.linalg.solve(jnp.eye(n) + G @ X, jnp.concatenate([A, G], axis=1))
        return A @ V[:, :n], _sym(G + A @ V[:, n:] @ A.T), _sym(X + A.T @ X @ V[:, :n])
    return jax.lax.fori_loop(0, steps, body, (Phi.T, Hw.T @ Hw, GQG))[2]


def _kalman_scan(Phi, H, R, GQG, x0, P0, c, gu):
    """The time-varying Kalman filter over the samples of c_k = z_k − Du_k, gu_k = Γu u_k
    from (x̄_0, P_0): Σ = HPHᵀ + R = LLᵀ, a = L⁻¹HP, b = L⁻¹(c − Hx̄), x̂ = x̄ + aᵀb,
    P_u = P − aᵀa, x̄' = Φx̂ + gu, P' = sym(ΦP_uΦᵀ) + ΓwQΓwᵀ. Returns ((x̄_N, P_N),
    Σ_k bᵀb = Σe_kᵀΣ_k⁻¹e_k, Σ_k ln|L_k| = ½Σ ln|Σ_k|)."""
    jax = load()
    jnp, sl = jax.numpy, jax.scipy.linalg

    def step(carry, inp):
        x, P = carry
        ck, guk = inp
        HP = H @ P
        L = jnp.linalg.cholesky(_sym(HP @ H.T + R))
        a = sl.solve_triangular(L, HP, lower=True)
        b = sl.solve_triangular(L, ck - H @ x, lower=True)
        Pn = _sym(Phi @ (P - a.T @ a) @ Phi.T) + GQG
        return (Phi @ (x + a.T @ b) + guk, Pn), (b @ b, jnp.sum(jnp.log(jnp.diag(L))))
    end, (quad, logdet) = jax.lax.scan(step, (x0, P0), (c, gu), unroll=UNROLL)
    return end, jnp.sum(quad), jnp.sum(logdet)


def _steady_scan(Phi, H, R, P, x0, c, gu):
    """The predictor-form filter with the gain of P frozen: R̄ = HPHᵀ + R = LLᵀ,
    K = PHᵀR̄⁻¹, x̄_{k+1} = Φ(I − KH)x̄_k + ΦKc_k + gu_k (one n×n product per sample, the
    rest one product over the record), ν_k = c_k − Hx̄_k. Returns (Σν_kᵀR̄⁻¹ν_k, ln|L|)."""
    jax = load()
    jnp, sl = jax.numpy, jax.scipy.linalg
    HP = H @ P
    L = jnp.linalg.cholesky(_sym(HP @ H.T + R))
    K = sl.solve_triangular(L.T, sl.solve_triangular(L, HP, lower=True), lower=False).T
    PK = Phi @ K
    Ap = Phi - PK @ H
    X = jax.lax.scan(lambda x, bk: (Ap @ x + bk, x), x0, c @ PK.T + gu)[1]
    E = sl.solve_triangular(L, (c - X @ H.T).T, lower=True)
    return jnp.sum(E * E), jnp.sum(jnp.log(jnp.diag(L)))


def transient_length(system, P0, N, tol=1e-13):
    """E for jax-jstar-steady: the samples after which the filter's P_{k|k−1} from P_0 is
    within tol·max|P_∞| of the DARE solution P_∞ (filtering.steady_gains), plus 8, at most
    N. P_k − P_∞ (and its derivative) decays like A_f^k(·)A_f^kᵀ: from E on, the frozen gain
    is exact to rounding."""
    from .filtering import steady_gains
    Pinf = steady_gains(system).P
    Phi, H, R = system.Phi, system.H, system.R
    GQG = system.Gamma_w @ system.Q @ system.Gamma_w.T
    P, scale = np.array(P0, dtype=float), np.max(np.abs(Pinf))
    for k in range(N):
        if np.max(np.abs(P - Pinf)) <= tol * scale:
            return min(N, k + 8)
        S = H @ P @ H.T + R
        K = np.linalg.solve(S, H @ P).T
        Pu = P - K @ S @ K.T
        P = 0.5 * (Phi @ Pu @ Phi.T + (Phi @ Pu @ Phi.T).T) + GQG
    return N


def cost_functions(model, N, theta=None):
    """({label: J(θ, u, z)} (JAX, module doc), E) for a fully measured record of N samples;
    ``theta`` (default θ_0) fixes E of jax-jstar-steady (None without it)."""
    jax = load()
    jnp = jax.numpy
    system = system_function(model)
    mean, weight = (np.asarray(a, dtype=float) for a in model.prior())
    x0 = np.asarray(model.x0, dtype=float)
    P0 = None if model.P0 is None else np.asarray(model.P0, dtype=float)
    theta = model.theta0 if theta is None else np.asarray(theta, dtype=float)

    def prepared(theta, u, z):
        Phi, Gu, Gw, H, D, Q, R = system(theta)
        d = theta - mean
        return Phi, H, R, _sym(Gw @ Q @ Gw.T), z - u @ D.T, u @ Gu.T, 0.5 * jnp.sum(weight * d * d)

    def ml_steady(theta, u, z):
        Phi, H, R, GQG, c, gu, prior = prepared(theta, u, z)
        quad, logdet = _steady_scan(Phi, H, R, dare_doubling(Phi, H, R, GQG), x0, c, gu)
        return prior + 0.5 * quad + c.shape[0] * logdet
    out = {"jax-ml-steady": ml_steady}
    if P0 is None:          # diffuse P_0: no exact filter, no J* in filter form
        return out, None

    def ml_exact(theta, u, z):
        Phi, H, R, GQG, c, gu, prior = prepared(theta, u, z)
        _, quad, logdet = _kalman_scan(Phi, H, R, GQG, x0, P0, c, gu)
        return prior + 0.5 * quad + logdet

    E = transient_length(model.system(theta), P0, N)

    def jstar_steady(theta, u, z):
        Phi, H, R, GQG, c, gu, prior = prepared(theta, u, z)
        (xE, PE), quad, _ = _kalman_scan(Phi, H, R, GQG, x0, P0, c[:E], gu[:E])
        rest = _steady_scan(Phi, H, R, PE, xE, c[E:], gu[E:])[0] if E < N else 0.0
        return prior + 0.5 * (quad + rest)
    out.update({"jax-ml-exact": ml_exact, "jax-jstar-steady": jstar_steady})
    return out, E


# -- the peer of one record --------------------------------------------------------------------

class Peer:
    """The JAX costs of ``model`` on the fully measured maneuver ``man`` at θ (default θ_0):
    compile each (:meth:`compile`), call (:meth:`call`), check (:meth:`check_system`,
    :meth:`check`)."""

    def __init__(self, model, man, theta=None):
        jax = load()
        if jax is None:
            raise ImportError(MISSING)
        if not np.all(man.mask):
            raise ValueError("the JAX peer takes fully measured records")
        self.jax, self.model = jax, model
        self.theta_np = model.theta0 if theta is None else np.asarray(theta, dtype=float)
        self.costs, self.transient = cost_functions(model, man.N, self.theta_np)
        self.labels = tuple(k for k in LABELS if k in self.costs)
        self.args = tuple(jax.device_put(np.asarray(a, dtype=float))
                          for a in (self.theta_np, man.u, man.z))
        self.compiled, self.memory = {}, {}

    def compile(self, label):
        """Process CPU seconds of compiling value_and_grad of ``label`` for this record;
        its temporary memory (bytes, XLA's estimate) in ``self.memory[label]``."""
        jax = self.jax
        t0 = time.process_time()
        exe = jax.jit(jax.value_and_grad(self.costs[label])).lower(*self.args).compile()
        seconds = time.process_time() - t0
        self.compiled[label] = exe
        try:
            self.memory[label] = float(exe.memory_analysis().temp_size_in_bytes)
        except Exception:  # no estimate from this jax version
            self.memory[label] = float("nan")
        return seconds

    def call(self, label):
        """(J, ∇J) of the compiled ``label`` at θ, on the device, waited for."""
        return self.jax.block_until_ready(self.compiled[label](*self.args))

    def result(self, label):
        J, g = self.call(label)
        return float(J), np.asarray(g)

    def check_system(self, tol=MATRIX_TOL):
        """The JAX matrices equal Model.system(θ) to ``tol`` relative to max(1, max|X|);
        AssertionError naming the matrix otherwise."""
        mine = self.jax.jit(system_function(self.model))(self.args[0])
        ref = self.model.system(self.theta_np)
        names = ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")
        for name, X in zip(names, mine):
            Y = getattr(ref, name)
            err = float(np.max(np.abs(np.asarray(X) - Y), initial=0.0))
            if not err <= tol * max(1.0, float(np.max(np.abs(Y), initial=0.0))):
                raise AssertionError(f"JAX {name} differs from idbench's by {err:.3g}")

    def check(self, label, J_ref, g_ref, tol=COST_TOL):
        """JAX's (J, ∇J) of ``label`` equal idbench's (J_ref, g_ref) to ``tol`` relative
        (|ΔJ| ≤ tol·|J|, ‖Δg‖ ≤ tol·‖g‖); returns the two relative errors."""
        J, g = self.result(label)
        g_ref = np.asarray(g_ref, dtype=float)
        eJ = abs(J - J_ref) / max(abs(J_ref), 1e-300)
        eg = float(np.linalg.norm(g - g_ref) / max(np.linalg.norm(g_ref), 1e-300))
        if not (eJ <= tol and eg <= tol):
            raise AssertionError(f"{label}: JAX cost/gradient differ from "
                                 f"{REFERENCE[label]}'s by {eJ:.2g}/{eg:.2g} (relative)")
        return eJ, eg
