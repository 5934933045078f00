"""The tangent pass (idbench.tangent, docs/methods.md §9): exact Hessian of J*(θ), the
Gauss–Newton matrix and ∂x̂/∂θ against references that share no code with it:

* the Hessian against central differences of the exact gradient (smoothing_id's
  cost_and_gradient: one smoother pass and the envelope theorem);
* the Gauss–Newton matrix against J_redᵀJ_red with A(θ), b(θ) of J = ½‖As − b‖² stacked
  densely here, ∂r/∂θ by central differences at fixed s and the projection by QR;
* ∂x̂/∂θ, ∂ŵ/∂θ against central differences of the smoother's x̂, ŵ.

Models are random MIMO state-space models written as model files (idbench.model) with
expression entries ("a*b", "-1/tau", "t - 0.3"), discrete and continuous time.
"""
import numpy as np
import pytest

from idbench import tangent
from idbench.data import Dataset, make_maneuver
from idbench.methods.smoothing_id import cost_and_gradient
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.smoother import smooth


# -- random models and records -----------------------------------------------------------

def random_doc(rng, n, m, q, nu, time="discrete", prior="proper"):
    """A model file: every entry a constant, a parameter, a product of two parameters or
    an affine/reciprocal expression; returns (document, θ at which to test)."""
    names, theta = [], []

    def par(value):
        names.append(f"t{len(names)}")
        theta.append(float(value))
        return names[-1]

    A = []
    for i in range(n):
        row = []
        for j in range(n):
            v = rng.normal() * (0.5 / n if time == "discrete" else 0.3)
            if i == j:
                v = (0.5 if time == "discrete" else -1.0) + 0.1 * rng.normal()
            kind = rng.integers(4)
            if kind == 0:
                row.append(float(v))
            elif kind == 1:
                row.append(par(v))
            elif kind == 2:
                a = par(abs(v) ** 0.5 + 0.2)
                row.append(f"{a}*{par(v / (abs(v) ** 0.5 + 0.2))}")
            elif time == "continuous" and i == j:
                row.append(f"-1/{par(-1.0 / v)}")
            else:
                row.append(f"{par(v + 0.3)} - 0.3")
        A.append(row)

    def block(rows, cols, scale=1.0):
        return [[par(v) if rng.random() < 0.5 else float(v)
                 for v in rng.normal(size=cols) * scale] for _ in range(rows)]

    B, Bw, H, D = block(n, nu), block(n, q, 0.5), block(m, n), block(m, nu, 0.3)
    keys = ("Phi", "Gamma_u", "Gamma_w") if time == "discrete" else ("A", "B", "B_w")
    Qa, Ra = rng.normal(size=(q, q)), rng.normal(size=(m, m))
    Q, R = Qa @ Qa.T + 0.5 * np.eye(q), 0.3 * (Ra @ Ra.T) + 0.3 * np.eye(m)
    cov = {"proper": np.diag(rng.uniform(0.5, 2.0, n)).tolist(), "diffuse": "diffuse",
           "known": np.zeros((n, n)).tolist()}[prior]
    doc = {"time": time, "dt": 0.1, "states": [f"x{i}" for i in range(n)],
           "inputs": [f"u{i}" for i in range(nu)], "outputs": [f"y{i}" for i in range(m)],
           "noises": [f"w{i}" for i in range(q)],
           "matrices": {keys[0]: A, keys[1]: B, keys[2]: Bw, "H": H, "D": D},
           "noise": {"Q": Q.tolist(), "R": R.tolist()},
           "initial_state": {"mean": rng.normal(size=n).tolist(), "covariance": cov},
           "parameters": {k: {"initial": v} for k, v in zip(names, theta)}}
    return doc, np.array(theta)


def record(rng, N, nu, m, missing=True):
    """Random inputs and data; missing whole samples (first, last, one inside) and cells."""
    u, z = rng.normal(size=(N, nu)), rng.normal(size=(N, m))
    if missing:
        z[rng.random(size=z.shape) < 0.1] = np.nan
        z[0] = z[N // 2] = z[N - 1] = np.nan
        z[3, 0] = np.nan
    return make_maneuver(u, z)


def case(seed, n, m, q, nu, time="discrete", prior="proper", N=40, missing=True):
    rng = np.random.default_rng(seed)
    doc, theta = random_doc(rng, n, m, q, nu, time, prior)
    model = model_from_dict(doc)
    return model, theta, Problem(model, Dataset.of([record(rng, N, nu, m, missing)]))


def central(f, theta, rel=1e-5):
    """Central differences of the vector function f, one column per parameter."""
    cols = []
    for i in range(theta.size):
        h = rel * max(1.0, abs(theta[i]))
        e = np.zeros_like(theta)
        e[i] = h
        cols.append((f(theta + e) - f(theta - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def fd_hessian(problem, theta, steady=False):
    H = central(lambda t: cost_and_gradient(problem, t, steady)[1], theta)
    return 0.5 * (H + H.T)


def close(actual, expected, tol=1e-6):
    np.testing.assert_allclose(actual, expected, rtol=tol, atol=tol * np.abs(expected).max())


# -- exact Hessian ----------------------------------------------------------------------

CASES = {   # seed, n, m, q, nu, time, prior
    "discrete-2x1": (0, 2, 1, 1, 1, "discrete", "proper"),
    "discrete-3x2": (1, 3, 2, 2, 2, "discrete", "proper"),
    "discrete-4x3": (2, 4, 3, 2, 1, "discrete", "proper"),
    "continuous": (3, 3, 2, 2, 2, "continuous", "proper"),
    "continuous-4x3": (4, 4, 3, 1, 2, "continuous", "proper"),
    "diffuse": (5, 3, 2, 2, 2, "discrete", "diffuse"),
    "continuous-diffuse": (6, 2, 2, 1, 1, "continuous", "diffuse"),
    "known-x0": (7, 3, 2, 2, 2, "discrete", "known"),
    "continuous-known-x0": (8, 3, 3, 2, 1, "continuous", "known"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hessian_matches_differences_of_the_exact_gradient(name):
    seed, n, m, q, nu, time, prior = CASES[name]
    model, theta, problem = case(seed, n, m, q, nu, time, prior)
    cv = tangent.problem_hessian(problem, theta)
    J, g = cost_and_gradient(problem, theta)
    assert cv.cost == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(cv.grad, g, rtol=1e-10, atol=1e-12 * np.abs(g).max())
    close(cv.hessian, fd_hessian(problem, theta))
    np.testing.assert_array_equal(cv.hessian, cv.hessian.T)
    J2, g2, H2, GN2 = cv                        # unpacks as (J, ∇J, ∇²J, Gauss–Newton)
    assert J2 == cv.cost and H2 is cv.hessian and GN2 is cv.gauss_newton


def test_nonlinear_entries_need_the_second_derivative_term():
    """Products, reciprocals and the zero-order hold make ∂²X ≠ 0: hessian() without the
    hook misses exactly Σ⟨G, ∂²X⟩, which second_term supplies."""
    model, theta, problem = case(3, 3, 2, 2, 2, "continuous")
    system, jac = model.system(theta, jacobians=True)
    man = problem.dataset.maneuvers[0]
    args = (system, jac, man, problem.x0bar, problem.P0inv)
    bare = tangent.hessian(*args)
    full = tangent.hessian(*args, second=tangent.second_term(model, theta))
    fd = fd_hessian(problem, theta)
    close(full.hessian, fd)
    assert np.abs(bare.hessian - fd).max() > 1e-3 * np.abs(fd).max()
    np.testing.assert_allclose(full.gauss_newton, bare.gauss_newton, rtol=0, atol=0)


def test_zero_order_hold_second_term_with_a_large_gradient_matrix():
    """⟨G_E, ∂²expm(Mc)⟩ with Mc affine in θ (so ∂²Mc = 0) and G_E of size 1e6 (BO-105's
    is 4e5 at its answer) against the complex step of scipy's Fréchet derivative,
    Im⟨G_E, L(Mc + ih∂_jMc, ∂_iMc)⟩/h: exact to rounding, not to 1e-10 (the block
    [[Mcᵀ, G_E], [0, Mcᵀ]] must not be scaled and squared by ‖G_E‖)."""
    from scipy.linalg import expm_frechet
    doc = {"time": "continuous", "dt": 0.1, "states": ["x0", "x1"], "inputs": ["u0"],
           "outputs": ["y0"], "noises": ["w0"],
           "matrices": {"A": [["a", "b"], ["c", "d"]], "B": [["e"], [0.5]],
                        "B_w": [[0.3], ["f"]], "H": [[1.0, 0.0]], "D": [[0.0]]},
           "noise": {"Q": [[1.0]], "R": [[1.0]]},
           "initial_state": {"mean": [0.0, 0.0], "covariance": [[1.0, 0.0], [0.0, 1.0]]},
           "parameters": {k: {"initial": v} for k, v in
                          zip("abcdef", (-0.8, 0.4, -0.3, -1.5, 0.7, 0.2))}}
    model = model_from_dict(doc)
    theta = model.theta0.copy()
    rng = np.random.default_rng(9)
    G = {"Phi": rng.normal(size=(2, 2)) * 1e6, "Gamma_u": rng.normal(size=(2, 1)) * 1e6,
         "Gamma_w": rng.normal(size=(2, 1)) * 1e6, "H": np.zeros((1, 2)),
         "D": np.zeros((1, 1))}
    got = tangent.second_term(model, theta)(G)
    ev = model.evaluate(theta)
    jacs = {k: ev.jacobian(k, model.p) for k in ("A", "B", "B_w")}
    dM = model.augmented_derivatives(jacs)
    GE = np.zeros_like(ev.Mc)
    GE[:2, :2], GE[:2, 2:3], GE[:2, 3:] = G["Phi"], G["Gamma_u"], G["Gamma_w"]
    h = 1e-30
    ref = np.array([[np.sum(GE * np.imag(expm_frechet(ev.Mc + 1j * h * dM[j],
                                                      dM[i].astype(complex),
                                                      compute_expm=False)) / h)
                     for j in range(model.p)] for i in range(model.p)])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())


def test_two_maneuvers_with_weights_and_a_prior():
    """J_T = prior + Σ α_j J*_j (as cost_and_gradient): Hessian and Gauss–Newton matrix
    are the α-weighted sums plus the prior's diagonal."""
    rng = np.random.default_rng(9)
    doc, theta = random_doc(rng, 3, 2, 2, 2, "continuous")
    first = next(iter(doc["parameters"]))
    doc["parameters"][first].update(prior_mean=theta[0] + 0.1, prior_std=0.5)
    model = model_from_dict(doc)
    mans = [record(rng, 30, 2, 2), record(rng, 45, 2, 2)]
    alphas = (0.7, 1.8)
    problem = Problem(model, Dataset.of(mans, alphas))
    cv = tangent.problem_hessian(problem, theta)
    J, g = cost_and_gradient(problem, theta)
    assert cv.cost == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(cv.grad, g, rtol=1e-10, atol=1e-12 * np.abs(g).max())
    close(cv.hessian, fd_hessian(problem, theta))
    parts = [tangent.problem_hessian(Problem(model, Dataset.of([mm])), theta) for mm in mans]
    weight = problem.prior_weight
    np.testing.assert_allclose(
        cv.gauss_newton, sum(a * p_.gauss_newton for a, p_ in zip(alphas, parts))
        + (1 - sum(alphas)) * np.diag(weight), rtol=1e-12, atol=1e-12)
    # without the prior: the maneuvers' weighted sum alone
    bare = tangent.dataset_hessian(model, theta, problem.dataset, problem.x0bar,
                                   problem.P0inv, prior=False)
    np.testing.assert_allclose(bare.hessian + np.diag(weight), cv.hessian, rtol=1e-12,
                               atol=1e-12 * np.abs(cv.hessian).max())
    assert bare.cost == pytest.approx(cv.cost - 0.5 * (0.1 / 0.5) ** 2, rel=1e-12)


@pytest.mark.parametrize("many", [False, True])
def test_steady_state_sweep_with_frozen_gains(monkeypatch, many):
    """A record long enough for the gains to freeze, with gaps (gains exact again), in
    short chunks: the frozen chunks take the fast path (right-hand sides from the nominal
    signals); steady and exact sweeps agree, and both match differences of the gradient.
    ``many``: Σ E R̃ Eᵀ chunk by chunk (as with many measurement patterns)."""
    monkeypatch.setattr(tangent, "CHUNK", 32)
    if many:
        monkeypatch.setattr(tangent, "MANY_PATTERNS", 1)
    rng = np.random.default_rng(10)
    doc, theta = random_doc(rng, 3, 2, 2, 2, "continuous")
    model = model_from_dict(doc)
    man = record(rng, 600, 2, 2, missing=False)
    z = np.where(man.mask, man.z, np.nan)
    z[300, 1] = np.nan
    z[301:304] = np.nan
    man = make_maneuver(man.u, z)
    problem = Problem(model, Dataset.of([man]))
    steady = tangent.problem_hessian(problem, theta, steady=True)
    exact = tangent.problem_hessian(problem, theta, steady=False)
    close(steady.hessian, exact.hessian, 1e-10)
    close(steady.gauss_newton, exact.gauss_newton, 1e-10)
    gn_only = tangent.problem_hessian(problem, theta, steady=True, exact=False)
    close(gn_only.gauss_newton, exact.gauss_newton, 1e-10)     # frozen fast path too
    close(steady.hessian, fd_hessian(problem, theta, steady=True))
    system = model.system(theta)
    bp = smooth(system, man, problem.x0bar, problem.P0inv, steady=True, store_S=True).backward
    gains = tangent._Gains(bp, system.Phi, system.Gamma_w)
    first = int(bp.pivots.first[0])
    assert np.count_nonzero(gains.tslot == first) > 300   # most transitions share frozen gains


def test_many_measurement_patterns(monkeypatch):
    """Σ E R̃ Eᵀ summed chunk by chunk instead of by pattern gives the same Hessian."""
    model, theta, problem = case(11, 3, 3, 2, 2, N=60)
    by_pattern = tangent.problem_hessian(problem, theta)
    monkeypatch.setattr(tangent, "MANY_PATTERNS", 1)
    by_chunk = tangent.problem_hessian(problem, theta)
    close(by_chunk.hessian, by_pattern.hessian, 1e-12)
    close(by_chunk.gauss_newton, by_pattern.gauss_newton, 1e-12)
    close(by_chunk.hessian, fd_hessian(problem, theta))


def test_newton_matrix_and_pass_count():
    """Away from the optimum the exact Hessian may be indefinite: newton() falls back to
    the Gauss–Newton matrix; one smoother and one tangent pass per maneuver."""
    model, theta, problem = case(13, 3, 2, 2, 2, "continuous")
    cv = tangent.problem_hessian(problem, theta)
    assert dict(problem.passes) == {"smoother": 1, "tangent": 1}
    M, kind = cv.newton()
    if np.linalg.eigvalsh(cv.hessian).min() > 0:
        assert kind == "hessian" and M is cv.hessian
    else:
        assert kind == "gauss-newton" and M is cv.gauss_newton
    indefinite = tangent.Curvature(cv.cost, cv.grad, -np.eye(theta.size), cv.gauss_newton,
                                   cv.G)
    assert indefinite.newton()[1] == "gauss-newton"


def test_without_gauss_newton_columns():
    model, theta, problem = case(12, 3, 2, 2, 2)
    system, jac = model.system(theta, jacobians=True)
    man = problem.dataset.maneuvers[0]
    args = (system, jac, man, problem.x0bar, problem.P0inv)
    both = tangent.hessian(*args)
    only = tangent.hessian(*args, gauss_newton=False)
    assert only.gauss_newton is None
    np.testing.assert_allclose(only.hessian, both.hessian, rtol=1e-13,
                               atol=1e-13 * np.abs(both.hessian).max())


# -- Gauss–Newton matrix against a dense variable-projection oracle ----------------------

def _inv_sqrt(M):
    """Lᵀ with L Lᵀ = M⁻¹ (whitening: ‖Lᵀv‖² = vᵀM⁻¹v)."""
    return np.linalg.cholesky(np.linalg.inv(M)).T


def stacked(system, man, x0bar, P0, known):
    """A, b of J(s) = ½‖As − b‖² over s = [x_0; w_0 … w_{N−2}] (w only when x_0 is known),
    written out: x_k = T_k s + c_k by propagation, one block row per prior, noise and
    measured sample (only the present channels)."""
    u, z = man.u, np.where(man.mask, man.z, np.nan)
    N, n, q = z.shape[0], system.Phi.shape[0], system.Gamma_w.shape[1]
    ns = n + q * (N - 1)
    T = np.zeros((N, n, ns))
    c = np.zeros((N, n))
    T[0][:, :n] = np.eye(n)
    for k in range(N - 1):
        T[k + 1] = system.Phi @ T[k]
        T[k + 1][:, n + q * k:n + q * (k + 1)] += system.Gamma_w
        c[k + 1] = system.Phi @ c[k] + system.Gamma_u @ u[k]
    if known:
        c = c + T[:, :, :n] @ x0bar
        T = T[:, :, n:]
    off = 0 if known else n
    rows, rhs = [], []
    if not known and P0 is not None:
        Li = _inv_sqrt(P0)
        rows.append(np.hstack([Li, np.zeros((n, T.shape[2] - n))]))
        rhs.append(Li @ x0bar)
    Qi = _inv_sqrt(system.Q)
    for k in range(N - 1):
        blk = np.zeros((q, T.shape[2]))
        blk[:, off + q * k:off + q * (k + 1)] = Qi
        rows.append(blk)
        rhs.append(np.zeros(q))
    for k in range(N):
        s = np.isfinite(z[k])
        if s.any():
            Ri = _inv_sqrt(system.R[np.ix_(s, s)])
            rows.append(Ri @ system.H[s] @ T[k])
            rhs.append(Ri @ (z[k][s] - system.H[s] @ c[k] - system.D[s] @ u[k]))
    return np.vstack(rows), np.concatenate(rhs)


def dense_gauss_newton(model, theta, problem):
    """(J*, J_redᵀJ_red) of the problem's one maneuver from the stacked A, b: ŝ by least
    squares, ∂r/∂θ at fixed ŝ by central differences, the projection by QR."""
    man = problem.dataset.maneuvers[0]
    P0 = None if problem.P0inv is None else model.P0
    A, b = stacked(model.system(theta), man, problem.x0bar, P0, problem.x0_known)
    s_hat = np.linalg.lstsq(A, b, rcond=None)[0]

    def residual(t):
        At, bt = stacked(model.system(t), man, problem.x0bar, P0, problem.x0_known)
        return At @ s_hat - bt

    dr = central(residual, theta, rel=1e-6)
    Qm = np.linalg.qr(A)[0]
    Jred = dr - Qm @ (Qm.T @ dr)
    return 0.5 * float((A @ s_hat - b) @ (A @ s_hat - b)), Jred.T @ Jred


@pytest.mark.parametrize("name", ["discrete-3x2", "discrete-4x3", "continuous", "diffuse",
                                  "known-x0"])
def test_gauss_newton_matches_dense_variable_projection(name):
    seed, n, m, q, nu, time, prior = CASES[name]
    model, theta, problem = case(seed, n, m, q, nu, time, prior, N=30)
    man = problem.dataset.maneuvers[0]
    J, GN = dense_gauss_newton(model, theta, problem)
    system, jac = model.system(theta, jacobians=True)
    cv = tangent.hessian(system, jac, man, problem.x0bar, problem.P0inv, problem.x0_known)
    assert cv.cost == pytest.approx(J, rel=1e-9)
    close(cv.gauss_newton, GN)
    assert np.linalg.eigvalsh(cv.gauss_newton).min() > -1e-10 * np.abs(GN).max()
    only = tangent.hessian(system, jac, man, problem.x0bar, problem.P0inv, problem.x0_known,
                           exact=False)        # the Gauss–Newton columns alone
    assert only.hessian is None
    close(only.gauss_newton, GN)


def test_frozen_gains_come_from_the_smoothers_backward_pass():
    """The tangent pass takes its gains from the smoother's own Riccati recursion: on a
    record long enough to freeze, with missing samples inside the frozen stretch (the
    recursion re-enters the exact steps there, then freezes again), the steady and exact
    Hessians, Gauss–Newton matrices and tangents agree, and the steady Gauss–Newton matrix
    matches the dense variable-projection oracle."""
    rng = np.random.default_rng(22)
    doc, theta = random_doc(rng, 3, 2, 2, 2, "discrete")
    model = model_from_dict(doc)
    man = record(rng, 300, 2, 2, missing=False)
    z = np.where(man.mask, man.z, np.nan)
    z[150:153] = np.nan
    man = make_maneuver(man.u, z)
    problem = Problem(model, Dataset.of([man]))
    bp = smooth(model.system(theta), man, problem.x0bar, problem.P0inv, steady=True,
                store_S=True).backward
    assert np.all(bp.slot[160:270] < 0) and np.all(bp.slot[:120] < 0)   # frozen around
    assert np.all(bp.slot[149:152] >= 0)                                  # exact in the gap
    system, jac = model.system(theta, jacobians=True)
    args = (system, jac, man, problem.x0bar, problem.P0inv)
    steady = tangent.hessian(*args, steady=True, tangents=True)
    exact = tangent.hessian(*args, steady=False, tangents=True)
    for a, b in ((steady.hessian, exact.hessian), (steady.gauss_newton, exact.gauss_newton),
                 (steady.dx, exact.dx), (steady.dw, exact.dw)):
        close(a, b, 1e-9)
    J, GN = dense_gauss_newton(model, theta, problem)
    assert steady.cost == pytest.approx(J, rel=1e-9)
    close(steady.gauss_newton, GN)


# -- derivative of the smoothed trajectory ------------------------------------------------

@pytest.mark.parametrize("name,steady", [("discrete-3x2", False), ("continuous", False),
                                         ("continuous-4x3", True), ("known-x0", False),
                                         ("diffuse", False)])
def test_tangent_of_the_smoothed_states(name, steady):
    seed, n, m, q, nu, time, prior = CASES[name]
    model, theta, problem = case(seed, n, m, q, nu, time, prior)
    man = problem.dataset.maneuvers[0]
    system, jac = model.system(theta, jacobians=True)
    cv = tangent.hessian(system, jac, man, problem.x0bar, problem.P0inv, problem.x0_known,
                         steady=steady, tangents=True)

    def smoothed(t):
        sm = smooth(model.system(t), man, problem.x0bar, problem.P0inv, steady=steady,
                    x0_known=problem.x0_known)
        return np.concatenate([sm.x.ravel(), sm.w.ravel()])

    fd = central(smoothed, theta, rel=1e-6)
    N = man.N
    dx = np.moveaxis(fd[:N * n].reshape(N, n, -1), -1, 0)
    dw = np.moveaxis(fd[N * n:].reshape(N - 1, q, -1), -1, 0)
    close(cv.dx, dx)
    close(cv.dw, dw)
    if prior == "known":
        np.testing.assert_array_equal(cv.dx[:, 0], 0.0)
