"""Verdicts that say what was done (docs/cli.md "Method options"; audits of the user's and
of the numerics, /work/notes/audit_user.md 3–5, audit_num.md 3, 5):

* em under stop=optimal ends at a relative change of J of 1e-12, then the optimality test,
  as the quasi-Newton driver does — not at the paper's four-digit rule;
* output-error names the process noise the model declares and it leaves out;
* statsmodels-ml judges its answer and bounds it with a curvature that is right: at the
  exact optimum it is converged, with the CRBs of the same likelihood's Hessian;
* a run that stopped at max_iter never reads "optimal" beside converged = false.

References are independent of the method under test: the dense Gaussian likelihood
(tests/oracles.py) maximized by scipy, smoothing-ml's Hessian of its own exact NLL.
"""
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from idbench.api import load_data, load_model
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from oracles import dense_loglik

SCALAR = Path(__file__).resolve().parent.parent / "examples" / "scalar"


def fit(name, model, data, **options):
    method = get_method(name)
    return method.fit(Problem(model, data),
                      method.parse_options({k: str(v) for k, v in options.items()}))


def scalar_example():
    model = load_model(SCALAR / "model.toml")
    return model, load_data(model, [SCALAR / "doublet.csv"])


# -- em: stop=optimal's tolerance --------------------------------------------------------------

def test_em_stop_optimal_reaches_the_dense_likelihood_optimum():
    """The shipped example, stop=optimal and tol unset: 57 ECM steps to 1e-12, optimal (the
    four-digit rule stopped it after 22, 0.077 CRB short, and max_iter could not help)."""
    model, data = scalar_example()
    res = fit("em", model, data, max_iter=200)
    assert res.converged and res.optimality <= 1e-3, res.message
    man = data.maneuvers[0]
    z = np.where(man.mask, man.z, np.nan)

    def nll(theta):
        return dense_loglik(model.system(theta), man.u, z, model.x0, model.P0)

    ref = minimize(nll, res.estimates, method="Nelder-Mead",
                   options={"xatol": 1e-10, "fatol": 1e-13, "maxiter": 4000}).x
    assert np.all(np.abs(res.estimates - ref) / res.crb < 1e-3), (res.estimates, ref)
    paper = fit("em", model, data, stop="paper", max_iter=200)
    assert paper.iterations < res.iterations and "four significant digits" in paper.message


def test_em_out_of_iterations_says_max_iter_not_optimal():
    """Default max_iter (50) on the example is 7 steps short of 1e-12: not converged, and the
    message names max_iter and does not read 'optimal' (the answer is 4e-5 CRB away)."""
    model, data = scalar_example()
    res = fit("em", model, data)
    assert not res.converged and res.iterations == 50
    assert "max_iter = 50" in res.message and "; optimal:" not in res.message, res.message
    assert "near the optimum, but not converged" in res.message, res.message


# -- output-error: the process noise it leaves out ---------------------------------------------

def test_output_error_warns_of_the_process_noise_it_does_not_model():
    """Q = 0.01 mapped into the state by Gamma_w: the message warns (CRBs assume white
    residuals) and names the methods that model it; estimates and CRBs are those of the
    same model without process noise (no noises, or Gamma_w = 0), which gets no warning."""
    _, data = scalar_example()
    noisy = fit("output-error", model_from_dict(scalar_doc()), data)
    assert "process noise" in noisy.message and "filter-error-ml" in noisy.message, \
        noisy.message
    assert "white residuals" in noisy.message
    for change in ({"noises": [], "noise": {"R": [[0.1]]},
                    "matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "H": [["h"]]}},
                   {"matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "Gamma_w": [[0.0]],
                                 "H": [["h"]]}}):
        quiet = fit("output-error", model_from_dict({**scalar_doc(), **change}), data)
        assert "process noise" not in quiet.message, quiet.message
        np.testing.assert_array_equal(quiet.estimates, noisy.estimates)
        np.testing.assert_array_equal(quiet.crb, noisy.crb)


def scalar_doc():
    """examples/scalar/model.toml as a dict."""
    return {"time": "discrete", "dt": 1.0, "states": ["x"], "inputs": ["u"], "outputs": ["z"],
            "noises": ["w"],
            "matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "Gamma_w": [[1.0]], "H": [["h"]]},
            "noise": {"Q": [[0.01]], "R": [[0.1]]},
            "initial_state": {"mean": [0.0], "covariance": [[0.0]]},
            "parameters": {"a": {"initial": 0.7}, "h": {"initial": 0.3}}}
