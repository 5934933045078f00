"""The engine's forward Kalman filter vs filterpy's KalmanFilter (an independent code),
on a model with inputs. (filterpy's rts_smoother ignores B·u: filters only.)"""
import numpy as np
import pytest

from idbench.data import make_maneuver
from idbench.smoother import kalman, smooth
from oracles import random_system

filterpy = pytest.importorskip("filterpy.kalman")


def test_kalman_filter_matches_filterpy():
    rng = np.random.default_rng(8)
    s = random_system(rng, n=4, m=3, q=2, nu=2)
    N = 60
    u, z = rng.normal(size=(N, 2)), rng.normal(size=(N, 3))
    x0, P0 = rng.normal(size=4), np.eye(4) * 0.5
    xpred, xfilt, quad, _, count = kalman(s, make_maneuver(u, z), x0, P0)

    kf = filterpy.KalmanFilter(dim_x=4, dim_z=3, dim_u=2)
    kf.x, kf.P = x0.copy(), P0.copy()
    kf.F, kf.B, kf.H, kf.R = s.Phi, s.Gamma_u, s.H, s.R
    kf.Q = s.Gamma_w @ s.Q @ s.Gamma_w.T
    ref_pred, ref_filt, ref_quad = [], [], 0.0
    for k in range(N):
        ref_pred.append(kf.x.copy())
        kf.update(z[k] - s.D @ u[k])
        ref_quad += 0.5 * float(kf.y @ np.linalg.solve(kf.S, kf.y))
        ref_filt.append(kf.x.copy())
        kf.predict(u=u[k])
    np.testing.assert_allclose(xpred, np.array(ref_pred), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(xfilt, np.array(ref_filt), rtol=1e-9, atol=1e-10)
    assert quad == pytest.approx(ref_quad, rel=1e-9)
    assert count == N * 3
    # the smoother's J* equals the filter's innovation form (docs/methods.md §2)
    assert smooth(s, make_maneuver(u, z), x0, np.linalg.inv(P0)).cost == pytest.approx(
        quad, rel=1e-9)
