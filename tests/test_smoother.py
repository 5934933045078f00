"""The information smoother of docs/methods.md §2 against the dense least-squares oracle."""
import numpy as np
import pytest

from idbench.data import make_maneuver
from idbench.smoother import gradient_matrices, smooth
from oracles import dense_map, random_system


def case(seed, N=40, missing=True, n=3, m=2, q=2, nu=2):
    rng = np.random.default_rng(seed)
    system = random_system(rng, n, m, q, nu)
    u = rng.normal(size=(N, nu))
    z = rng.normal(size=(N, m)) * 2
    if missing:
        z[0, :] = np.nan          # whole sample
        z[5, 1] = np.nan          # one channel
        z[11, 0] = np.nan
        z[N - 1, :] = np.nan      # last sample
    return rng, system, u, z


@pytest.mark.parametrize("prior", ["proper", "diffuse", "known"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smoother_matches_dense_oracle(seed, prior):
    rng, system, u, z = case(seed, n=3 + seed, m=2 + seed % 2, q=2 + seed % 2)
    n = system.Phi.shape[0]
    x0bar = rng.normal(size=n)
    P0 = np.diag(rng.uniform(0.5, 2.0, n)) if prior == "proper" else None
    P0inv = np.linalg.inv(P0) if P0 is not None else None
    sm = smooth(system, make_maneuver(u, z), x0bar, P0inv, x0_known=prior == "known")
    x, w, J = dense_map(system, u, z, x0bar, P0, x0_known=prior == "known")
    assert sm.cost == pytest.approx(J, rel=1e-9)
    scale = np.abs(x).max()
    np.testing.assert_allclose(sm.x, x, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(sm.w, w, rtol=0, atol=1e-9 * np.abs(w).max())


def test_multiplier_identities():
    """ŵ_k = −QΓwᵀλ_{k+1}; λ_k = Φᵀλ_{k+1} − HᵀR⁻¹ν̂_k; x̂_0 = x̄_0 − P_0λ_0 (docs/methods.md §2)."""
    rng, s, u, z = case(7, missing=False)
    x0bar = rng.normal(size=3)
    P0 = np.diag([0.7, 1.3, 2.0])
    sm = smooth(s, make_maneuver(u, z), x0bar, np.linalg.inv(P0))
    np.testing.assert_allclose(sm.w, -(s.Q @ s.Gamma_w.T @ sm.lam[1:].T).T, atol=1e-10)
    nu = z - sm.x @ s.H.T - u @ s.D.T
    rhs = sm.lam[1:] @ s.Phi - np.linalg.solve(s.R, nu[:-1].T).T @ s.H
    np.testing.assert_allclose(sm.lam[:-1], rhs, atol=1e-10)
    np.testing.assert_allclose(sm.x[0], x0bar - P0 @ sm.lam[0], atol=1e-10)


def test_cost_equals_kalman_innovation_form():
    """J* = ½Σ eᵀΣ⁻¹e over the forward filter's innovations (docs/methods.md §2), written here."""
    rng, s, u, z = case(3, missing=False)
    x0bar, P0 = rng.normal(size=3), np.eye(3) * 0.8
    sm = smooth(s, make_maneuver(u, z), x0bar, np.linalg.inv(P0))
    x, P, total = x0bar.copy(), P0.copy(), 0.0
    for k in range(z.shape[0]):
        e = z[k] - s.H @ x - s.D @ u[k]
        Sig = s.H @ P @ s.H.T + s.R
        K = np.linalg.solve(Sig, s.H @ P).T
        total += 0.5 * e @ np.linalg.solve(Sig, e)
        x, P = x + K @ e, P - K @ Sig @ K.T
        x, P = s.Phi @ x + s.Gamma_u @ u[k], s.Phi @ P @ s.Phi.T + s.Gamma_w @ s.Q @ s.Gamma_w.T
    assert sm.cost == pytest.approx(total, rel=1e-9)


@pytest.mark.parametrize("gaps", [False, True])
def test_steady_state_agrees_with_time_varying(gaps):
    """The steady-state smoother freezes the gains once the backward Riccati recursion has
    converged; it must agree with the exact one everywhere (ends included), also when gaps
    in the data send it back to the exact recursion, while storing few exact steps."""
    from idbench.smoother import backward_pass, pattern_matrices, patterns
    rng, s, u, _ = case(4, N=2000, missing=False)
    z = rng.normal(size=(2000, 2))
    if gaps:
        z[700:705, 0] = np.nan
        z[1200, :] = np.nan
    man = make_maneuver(u, z)
    exact = smooth(s, man, np.zeros(3), np.eye(3))
    steady = smooth(s, man, np.zeros(3), np.eye(3), steady=True)
    assert steady.cost == pytest.approx(exact.cost, rel=1e-10)
    np.testing.assert_allclose(steady.x, exact.x, atol=1e-9 * np.abs(exact.x).max())
    np.testing.assert_allclose(steady.w, exact.w, atol=1e-9 * np.abs(exact.w).max())
    Ge, Gs = gradient_matrices(exact, u), gradient_matrices(steady, u)
    for key in Ge:
        np.testing.assert_allclose(Gs[key], Ge[key], atol=1e-8 * np.abs(Ge[key]).max())
    pat, masks = patterns(man.mask)
    W, L, _ = pattern_matrices(s.H, s.R, masks)
    full = int(np.flatnonzero(masks.all(axis=1))[0])
    bp = backward_pass(s.Phi[None], s.Gamma_u, s.Gamma_w, s.Q, W, L, pat, full, s.D, u, man.z,
                       steady=True)
    assert bp.exact_steps < 400  # the recursion converges in tens of steps; gaps add some
