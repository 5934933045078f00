"""Exact negative log-likelihood from the backward information filter (idbench.likelihood,
docs/methods.md) against a dense Gaussian oracle written here, the project's time-varying
Kalman filter, and central differences.

The oracle stacks every present measurement: z = μ + F x_0 + G w + v, with μ from the
inputs, F and G from the impulse response, so z ~ N(μ + F x̄_0, F P_0 Fᵀ + G Q_big Gᵀ +
R_big), and −ln p(z) by Cholesky. A (partly) diffuse prior x_0 = x̄_0 + a + V b (a ~ N(0,
P_0), P_0 singular or zero, V orthonormal, b flat with density (2π)^{−d/2}) is integrated
out in closed form (generalized least squares over b): the definition of the diffuse
likelihood that idbench.likelihood documents.

Symmetric matrices (Q, R, P_0⁻¹): the gradient G is compared with central differences
along symmetric perturbations E = e_ie_jᵀ + e_je_iᵀ (i ≠ j; derivative 2G_ij) and e_ie_iᵀ
(derivative G_ii).
"""
from dataclasses import replace

import numpy as np
import pytest

from idbench.data import Dataset, make_maneuver
from idbench.likelihood import (_log_det, dataset_nll, log_det_terms,
                                negative_log_likelihood)
from idbench.model import System, model_from_dict
from idbench.smoother import kalman

LN2PI = np.log(2 * np.pi)
KEYS = ("Phi", "Gamma_u", "Gamma_w", "H", "D", "Q", "R")


# -- the dense oracle ----------------------------------------------------------------------

def dense_nll(system, u, z, x0bar, P0=None, flat=None):
    """−ln p(z) of the present entries of z (NaN = missing); x_0 = x̄_0 + a + V b with
    a ~ N(0, P0) (None or zeros: a = 0) and b flat, density (2π)^{−d/2}, V = ``flat``."""
    Phi, Gu, Gw, H, D = system.Phi, system.Gamma_u, system.Gamma_w, system.H, system.D
    N, n, q = z.shape[0], Phi.shape[0], Gw.shape[1]
    X0 = np.eye(n)                        # ∂x_k/∂x_0
    Xw = np.zeros((n, q * (N - 1)))       # ∂x_k/∂w
    c = np.zeros(n)                       # input response
    Frows, Grows, mu, Rblocks, vals = [], [], [], [], []
    for k in range(N):
        s = np.isfinite(z[k])
        if s.any():
            Frows.append(H[s] @ X0)
            Grows.append(H[s] @ Xw)
            mu.append(H[s] @ (c + X0 @ x0bar) + D[s] @ u[k])
            Rblocks.append(system.R[np.ix_(s, s)])
            vals.append(z[k][s])
        if k < N - 1:
            X0 = Phi @ X0
            Xw = Phi @ Xw
            Xw[:, q * k:q * (k + 1)] += Gw
            c = Phi @ c + Gu @ u[k]
    F, Gm = np.vstack(Frows), np.vstack(Grows)
    e = np.concatenate(vals) - np.concatenate(mu)
    nz = e.size
    Qbig = np.kron(np.eye(N - 1), system.Q) if q else np.zeros((0, 0))
    Sigma = Gm @ Qbig @ Gm.T
    o = 0
    for Rb in Rblocks:
        Sigma[o:o + Rb.shape[0], o:o + Rb.shape[0]] += Rb
        o += Rb.shape[0]
    if P0 is not None:
        Sigma += F @ P0 @ F.T
    Lc = np.linalg.cholesky(Sigma)
    ew = np.linalg.solve(Lc, e)
    nll = 0.5 * ew @ ew + np.sum(np.log(np.diag(Lc))) + 0.5 * nz * LN2PI
    if flat is not None and flat.shape[1]:
        Bw = np.linalg.solve(Lc, F @ flat)
        Mb = Bw.T @ Bw
        pv = Bw.T @ ew
        Lb = np.linalg.cholesky(Mb)
        t = np.linalg.solve(Lb, pv)
        nll += -0.5 * t @ t + np.sum(np.log(np.diag(Lb)))
    return float(nll)


def random_case(seed, n=3, q=2, m=2, nu=2, N=20, rho=0.9, missing=True):
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, n))
    Phi *= rho / max(abs(np.linalg.eigvals(Phi)))
    A, B = rng.normal(size=(q, q)), rng.normal(size=(m, m))
    system = System(Phi, rng.normal(size=(n, nu)), rng.normal(size=(n, q)),
                    rng.normal(size=(m, n)), rng.normal(size=(m, nu)),
                    A @ A.T + 0.3 * np.eye(q), B @ B.T + 0.2 * np.eye(m))
    u = rng.normal(size=(N, nu))
    z = rng.normal(size=(N, m)) * 2
    if missing:
        z[rng.random((N, m)) < 0.15] = np.nan     # single channels
        z[3] = np.nan                             # a whole sample
        z[N - 1, 0] = np.nan
    return rng, system, u, z


def prior(kind, rng, n):
    """(x̄_0, P0inv, x0_known, oracle P0, oracle flat basis) for a prior kind."""
    x0bar = rng.normal(size=n)
    if kind == "proper":
        A = rng.normal(size=(n, n))
        P0 = A @ A.T + 0.5 * np.eye(n)
        return x0bar, np.linalg.inv(P0), False, P0, None
    if kind in ("diffuse", "zero"):
        return x0bar, None if kind == "diffuse" else np.zeros((n, n)), False, None, np.eye(n)
    if kind == "partial":
        Qo = np.linalg.qr(rng.normal(size=(n, n)))[0]
        r = n // 2
        lam = rng.uniform(0.5, 2.0, r)
        U, V = Qo[:, :r], Qo[:, r:]
        return x0bar, (U * lam) @ U.T, False, (U / lam) @ U.T, V
    assert kind == "known"
    return x0bar, None, True, None, None


CASES = [  # seed, n, q, m, nu, N, spectral radius of Φ
    (0, 2, 1, 1, 1, 12, 0.9), (1, 3, 2, 2, 2, 20, 0.95), (2, 4, 2, 3, 1, 25, 0.8),
    (3, 4, 1, 2, 2, 30, 1.05), (4, 3, 2, 3, 2, 15, 0.9),
]


@pytest.mark.parametrize("kind", ["proper", "diffuse", "zero", "partial", "known"])
@pytest.mark.parametrize("case", CASES)
def test_nll_equals_dense_gaussian(case, kind):
    seed, n, q, m, nu, N, rho = case
    rng, system, u, z = random_case(seed, n, q, m, nu, N, rho)
    x0bar, P0inv, known, P0, flat = prior(kind, rng, n)
    man = make_maneuver(u, z)
    nll, _ = negative_log_likelihood(system, man, x0bar, P0inv, x0_known=known)
    assert nll == pytest.approx(dense_nll(system, u, z, x0bar, P0, flat), rel=1e-9)
    nll_s, _ = negative_log_likelihood(system, man, x0bar, P0inv, x0_known=known, steady=True)
    assert nll_s == pytest.approx(nll, rel=1e-12)


def test_diffuse_is_the_limit_of_wide_priors():
    """NLL(P_0 = κI) − ½ ln|κI| → the diffuse NLL as κ → ∞ (O(1/κ))."""
    rng, system, u, z = random_case(7, 3, 2, 2, 2, 20)
    man = make_maneuver(u, z)
    x0bar = rng.normal(size=3)
    diffuse, _ = negative_log_likelihood(system, man, x0bar, None)
    kappa = 1e7
    wide, _ = negative_log_likelihood(system, man, x0bar, np.eye(3) / kappa)
    assert wide - 1.5 * np.log(kappa) == pytest.approx(diffuse, rel=1e-6)


def test_log_det_part_does_not_depend_on_the_data():
    rng, system, u, z = random_case(8, 3, 2, 2, 2, 20)
    P0inv = np.eye(3)
    L1, G1 = log_det_terms(system, make_maneuver(u, z), P0inv)
    z2 = np.where(np.isfinite(z), rng.normal(size=z.shape) * 5, np.nan)
    L2, G2 = log_det_terms(system, make_maneuver(u * 3, z2), P0inv)
    assert L1 == L2
    for k in G1:
        np.testing.assert_array_equal(G1[k], G2[k])


@pytest.mark.parametrize("known", [False, True])
def test_nll_equals_kalman_filter_likelihood(known):
    rng, system, u, z = random_case(5, 4, 2, 3, 2, 40)
    man = make_maneuver(u, z)
    x0bar = rng.normal(size=4)
    A = rng.normal(size=(4, 4))
    P0 = np.zeros((4, 4)) if known else A @ A.T + np.eye(4)
    _, _, quad, logdet, count = kalman(system, man, x0bar, P0)
    kf = quad + 0.5 * logdet + 0.5 * count * LN2PI
    assert count == int(man.mask.sum())
    nll, _ = negative_log_likelihood(system, man, x0bar, None if known else np.linalg.inv(P0),
                                     x0_known=known)
    assert nll == pytest.approx(kf, rel=1e-9)


# -- gradients -----------------------------------------------------------------------------

def central_differences(f, system, keys=KEYS):
    """∂f/∂X for each system matrix by central differences; symmetric X (Q, R) along
    symmetric perturbations, reported as the symmetric gradient (module doc)."""
    out = {}
    for key in keys:
        X = getattr(system, key)
        g = np.zeros_like(X)
        sym = key in ("Q", "R")
        for i in range(X.shape[0]):
            for j in range(i if sym else 0, X.shape[1]):
                h = 1e-5 * max(1.0, abs(X[i, j]))
                E = np.zeros_like(X)
                E[i, j] = h
                if sym:
                    E[j, i] = h
                d = (f(replace(system, **{key: X + E})) -
                     f(replace(system, **{key: X - E}))) / (2 * h)
                if sym and i != j:
                    g[i, j] = g[j, i] = d / 2
                else:
                    g[i, j] = d
        out[key] = g
    return out


def assert_gradients(G, fd, rtol=1e-6):
    scale = max(np.abs(v).max() for v in fd.values() if v.size)
    for k, v in fd.items():
        np.testing.assert_allclose(G[k], v, rtol=rtol, atol=rtol * scale, err_msg=k)


@pytest.mark.parametrize("kind", ["proper", "diffuse", "partial", "known"])
def test_gradient_matches_central_differences_of_dense_nll(kind):
    seed, n, q, m, nu, N = {"proper": (11, 3, 2, 2, 2, 16), "diffuse": (12, 4, 2, 3, 1, 14),
                            "partial": (13, 3, 1, 2, 2, 15), "known": (14, 2, 2, 3, 2, 12)}[kind]
    rng, system, u, z = random_case(seed, n, q, m, nu, N)
    x0bar, P0inv, known, P0, flat = prior(kind, rng, n)
    nll, G = negative_log_likelihood(system, make_maneuver(u, z), x0bar, P0inv, x0_known=known)
    fd = central_differences(lambda s: dense_nll(s, u, z, x0bar, P0, flat), system)
    assert_gradients(G, fd)
    if kind == "proper":      # P_0⁻¹ (symmetric convention)
        g = np.zeros((n, n))
        for i in range(n):
            for j in range(i, n):
                E = np.zeros((n, n))
                E[i, j] = E[j, i] = 1e-5
                d = (dense_nll(system, u, z, x0bar, np.linalg.inv(P0inv + E)) -
                     dense_nll(system, u, z, x0bar, np.linalg.inv(P0inv - E))) / 2e-5
                g[i, j] = g[j, i] = d / 2 if i != j else d
        np.testing.assert_allclose(G["P0inv"], g, rtol=1e-6, atol=1e-6 * np.abs(g).max())


def model_doc(time):
    A = "Phi" if time == "discrete" else "A"
    B = "Gamma_u" if time == "discrete" else "B"
    Bw = "Gamma_w" if time == "discrete" else "B_w"
    a11 = "-a/4 + 0.5" if time == "discrete" else "-a/4"
    return {
        "time": time, "dt": 0.1, "states": ["x1", "x2", "x3"], "inputs": ["u1", "u2"],
        "outputs": ["y1", "y2"], "noises": ["w1", "w2"],
        "matrices": {A: [[a11, 0.1, 0.0], ["b*c", "-1/tau + 0.5", 0.2],
                         [0.0, "c/(1+b)", "-0.3"]],
                     B: [["b", 0.0], [1.0, "d"], [0.0, 0.5]],
                     Bw: [[1.0, 0.0], ["e", 1.0], [0.0, "0.3*f"]],
                     "H": [[1.0, "f", 0.0], [0.0, 1.0, "g*2"]],
                     "D": [["d - e", 0.0], [0.0, 0.0]]},
        "noise": {"Q": [[0.1, 0.02], [0.02, 0.2]], "R": [[0.05, 0.01], [0.01, 0.08]]},
        "initial_state": {"mean": [0.1, 0.0, -0.2], "covariance": {"diag": [1.0, 2.0, 0.5]}},
        "parameters": {k: {"initial": v} for k, v in
                       zip("a b c tau d e f g".split(), (1.1, 0.4, 0.7, 0.8, 0.3, -0.2, 0.15,
                                                         0.4))},
    }


@pytest.mark.parametrize("time", ["discrete", "continuous"])
def test_dataset_nll_through_a_model(time):
    model = model_from_dict(model_doc(time))
    theta = model.theta0
    rng = np.random.default_rng(21)
    data = []
    for N in (18, 25):
        u = rng.normal(size=(N, 2))
        z = rng.normal(size=(N, 2))
        z[2, 1] = np.nan
        z[7] = np.nan
        data.append((u, z))
    alphas = (0.7, 1.8)
    dataset = Dataset.of([make_maneuver(u, z) for u, z in data], alphas)
    x0bar, P0 = model.x0, model.P0
    P0inv = np.linalg.inv(P0)

    def dense(th):
        s = model.system(th)
        return sum(a * dense_nll(s, u, z, x0bar, P0) for a, (u, z) in zip(alphas, data))

    total, grad = dataset_nll(model, theta, dataset, x0bar, P0inv, False, False)
    assert total == pytest.approx(dense(theta), rel=1e-9)
    parts = [negative_log_likelihood(model.system(theta), man, x0bar, P0inv)[0]
             for man in dataset.maneuvers]
    assert total == pytest.approx(sum(a * p for a, p in zip(alphas, parts)), rel=1e-13)
    fd = np.zeros_like(theta)
    for i in range(theta.size):
        h = 1e-5 * max(1.0, abs(theta[i]))
        e = np.zeros_like(theta)
        e[i] = h
        fd[i] = (dense(theta + e) - dense(theta - e)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    total_s, grad_s = dataset_nll(model, theta, dataset, x0bar, P0inv, False, True)
    assert total_s == pytest.approx(total, rel=1e-12)
    np.testing.assert_allclose(grad_s, grad, rtol=1e-10, atol=1e-10 * np.abs(grad).max())


# -- steady state --------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["proper", "diffuse", "known"])
def test_steady_equals_exact_on_a_long_record(kind):
    rng, system, u, z = random_case(31, 4, 2, 3, 2, 2000, missing=False)
    z[700, 1] = np.nan               # one channel: back to exact steps, then re-freeze
    z[1200:1205] = np.nan            # a gap
    z[1500, 0] = z[1500, 2] = np.nan
    man = make_maneuver(u, z)
    x0bar, P0inv, known, _, _ = prior(kind, rng, 4)
    Le, Ge, ie = _log_det(system, man, P0inv, known, steady=False)
    Ls, Gs, info = _log_det(system, man, P0inv, known, steady=True)
    assert ie.frozen_steps == 0 and ie.exact_steps == 1999
    assert info.frozen_steps > 1800 and info.lyapunov_runs >= 3
    assert Ls == pytest.approx(Le, rel=1e-10)
    for k in Ge:
        np.testing.assert_allclose(Gs[k], Ge[k], rtol=0, atol=1e-10 * np.abs(Ge[k]).max(),
                                   err_msg=k)
    nll_e, G_e = negative_log_likelihood(system, man, x0bar, P0inv, known, steady=False)
    nll_s, G_s = negative_log_likelihood(system, man, x0bar, P0inv, known, steady=True)
    assert nll_s == pytest.approx(nll_e, rel=1e-9)
    for k in G_e:
        np.testing.assert_allclose(G_s[k], G_e[k], rtol=0, atol=1e-9 * np.abs(G_e[k]).max(),
                                   err_msg=k)
    if kind == "proper":             # and the long record against the Kalman filter
        _, _, quad, logdet, count = kalman(system, man, x0bar, np.linalg.inv(P0inv))
        assert nll_e == pytest.approx(quad + 0.5 * logdet + 0.5 * count * LN2PI, rel=1e-9)


@pytest.mark.parametrize("steady", [False, True])
def test_gradient_on_a_long_record_against_the_kalman_filter(steady):
    """Longer than the adjoint's BLAS chunks (ADJ_CHUNK exact steps), with missing channels,
    a gap and (steady) frozen runs both looped and summed by Lyapunov equations: the
    gradient against central differences of the Kalman filter's likelihood."""
    import idbench.likelihood as lk
    rng, system, u, z = random_case(51, 3, 2, 2, 2, 700, missing=False)
    assert z.shape[0] > 3 * lk.ADJ_CHUNK
    z[[90, 333], 0] = np.nan
    z[400:405] = np.nan
    man = make_maneuver(u, z)
    x0bar, P0inv, _, P0, _ = prior("proper", rng, 3)

    def kf(s):
        _, _, quad, logdet, count = kalman(s, man, x0bar, P0)
        return quad + 0.5 * logdet + 0.5 * count * LN2PI

    nll, G = negative_log_likelihood(system, man, x0bar, P0inv, steady=steady)
    assert nll == pytest.approx(kf(system), rel=1e-10)
    _, _, info = _log_det(system, man, P0inv, steady=steady)
    if steady:
        assert info.lyapunov_runs >= 2 and info.frozen_steps > 500
        assert info.exact_steps + info.frozen_steps == 699
    else:
        assert info.exact_steps == 699
    assert_gradients(G, central_differences(kf, system))


def test_no_process_noise():
    """q = 0: only the x_0 block and the measurements (ln|AᵀA| = ln|S_{0|0} + P_0⁻¹|)."""
    rng = np.random.default_rng(3)
    n, m, nu, N = 3, 2, 1, 15
    Phi = rng.normal(size=(n, n))
    Phi *= 0.9 / max(abs(np.linalg.eigvals(Phi)))
    B = rng.normal(size=(m, m))
    system = System(Phi, rng.normal(size=(n, nu)), np.zeros((n, 0)), rng.normal(size=(m, n)),
                    rng.normal(size=(m, nu)), np.zeros((0, 0)), B @ B.T + 0.2 * np.eye(m))
    u, z = rng.normal(size=(N, nu)), rng.normal(size=(N, m))
    z[2, 0] = np.nan
    x0bar, P0 = rng.normal(size=n), 2.0 * np.eye(n)
    nll, G = negative_log_likelihood(system, make_maneuver(u, z), x0bar, np.linalg.inv(P0))
    assert nll == pytest.approx(dense_nll(system, u, z, x0bar, P0), rel=1e-9)
    assert_gradients(G, central_differences(lambda s: dense_nll(s, u, z, x0bar, P0), system))


def test_frozen_runs_in_closed_form_equal_the_loop(monkeypatch):
    """The Lyapunov sums over frozen runs equal the adjoint loop over the same frozen steps."""
    import idbench.likelihood as lk
    _, system, u, z = random_case(41, 3, 2, 2, 1, 600, missing=False)
    z[300, 0] = np.nan
    man = make_maneuver(u, z)
    La, Ga, ia = _log_det(system, man, np.eye(3), False, steady=True)
    monkeypatch.setattr(lk, "LYAPUNOV_MIN", 10 ** 9)
    Lb, Gb, ib = _log_det(system, man, np.eye(3), False, steady=True)
    assert ia.lyapunov_runs == 2 and ib.lyapunov_runs == 0 and ib.frozen_steps > 400
    assert La == Lb
    for k in Ga:
        np.testing.assert_allclose(Ga[k], Gb[k], rtol=0, atol=1e-12 * np.abs(Gb[k]).max(),
                                   err_msg=k)
