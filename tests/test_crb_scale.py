"""CRBs of small parameters: the central-difference Hessian steps each parameter relative to
its own size (idbench.optimize.hessian_by_differences), so a noise variance of 1e-5 gets
the bound of its observed information, checked here against the closed form."""
import numpy as np
import pytest

from idbench.data import Dataset, Maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem

Q = 2e-6          # known process-noise variance
R_TRUE = 1e-5     # the measurement-noise variance to estimate: smaller than 1e-5 steps


def _model():
    return model_from_dict({
        "name": "white", "time": "discrete", "dt": 1.0,
        "states": ["x"], "inputs": ["u"], "outputs": ["z"], "noises": ["w"],
        "matrices": {"Phi": [[0.0]], "Gamma_u": [[0.0]], "Gamma_w": [[1.0]], "H": [[1.0]]},
        "noise": {"Q": [[Q]], "R": [["r"]]},
        "initial_state": {"mean": [0.0], "covariance": [[0.0]]},
        "parameters": {"r": {"initial": 3e-5, "true": R_TRUE, "lower": 0.0}},
    })


def _observed_information(r, z):
    """−∂²ℓ/∂r² of z_0 ~ N(0, r), z_k ~ N(0, q + r) independent (Φ = 0, x_0 = 0 known):
    Σ_k −1/(2s_k²) + z_k²/s_k³."""
    s = np.full(z.size, Q + r)
    s[0] = r
    return float(np.sum(-0.5 / s**2 + z**2 / s**3))


@pytest.mark.parametrize("method,options", [
    ("smoothing-ml", {}),
    ("filter-error-ml", {"gradient": "adjoint"}),
])
def test_crb_of_a_small_variance_is_its_observed_information(method, options):
    model = _model()
    rng = np.random.default_rng(4)
    N = 2000
    x = np.concatenate([[0.0], np.sqrt(Q) * rng.standard_normal(N - 1)])
    z = x + np.sqrt(R_TRUE) * rng.standard_normal(N)
    data = Dataset.of([Maneuver(np.zeros((N, 1)), z[:, None], np.ones((N, 1), bool), "m")])
    meth = get_method(method)
    res = meth.fit(Problem(model, data), meth.parse_options(options))
    assert res.converged, res.message
    r = float(res.estimates[0])
    expected = 1.0 / np.sqrt(_observed_information(r, z))
    assert abs(r - R_TRUE) < 4 * expected            # a sane estimate
    np.testing.assert_allclose(res.crb[0], expected, rtol=1e-3)
