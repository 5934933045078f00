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
import pytest
from scipy.optimize import minimize

from idbench.api import load_data, load_model
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import simulate_outputs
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
    """max_iter = 50 on the example is 7 steps short of 1e-12: not converged, and the
    message names max_iter and does not read 'optimal' (the answer is 4e-5 CRB away); em's
    own default (1000) reaches the optimum in 57 steps."""
    model, data = scalar_example()
    assert fit("em", model, data).converged
    res = fit("em", model, data, max_iter="50")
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


# -- statsmodels-ml: the verdict at the exact optimum ------------------------------------------

def short_period(noise):
    """The user audit's continuous short period (50 Hz, R ≈ 1e-5: |ln L| ≈ 2000 per 100
    samples, where statsmodels' nested forward differences lose the small curvatures),
    optionally with R's diagonal as parameters."""
    doc = {"time": "continuous", "dt": 0.02, "states": ["alpha", "q"], "inputs": ["de"],
           "outputs": ["am", "qm"], "noises": ["gust"],
           "matrices": {"A": [["Za", 1.0], ["Ma", "Mq"]], "B": [["Zde"], ["Mde"]],
                        "B_w": [[1.0], [0.0]], "H": [[1.0, 0.0], [0.0, 1.0]]},
           "noise": {"Q": [[0.01]], "R": {"diag": [9e-6, 2.5e-5]}},
           "initial_state": {"mean": [0.0, 0.0], "covariance": {"diag": [1e-4, 1e-4]}},
           "parameters": {"Za": {"initial": -0.8, "true": -1.2},
                          "Ma": {"initial": -3.0, "true": -4.5},
                          "Mq": {"initial": -1.0, "true": -1.5},
                          "Zde": {"initial": -0.05, "true": -0.1},
                          "Mde": {"initial": -5.0, "true": -8.0}}}
    if noise:
        doc["noise"]["R"] = {"diag": ["ra", "rq"]}
        doc["parameters"].update(ra={"initial": 2e-5, "true": 9e-6, "lower": 0.0},
                                 rq={"initial": 5e-5, "true": 2.5e-5, "lower": 0.0})
    return model_from_dict(doc)


@pytest.mark.parametrize("N, maneuvers, noise", [(400, 1, False), (200, 2, True)],
                         ids=["one-maneuver", "two-maneuvers-noise"])
def test_statsmodels_ml_at_the_exact_optimum_is_converged_with_its_hessian_crb(
        N, maneuvers, noise):
    """Started at smoothing-ml's optimum: converged, optimal, the same θ̂, and CRBs equal to
    smoothing-ml's Hessian's within 0.2 % (statsmodels' numerical Hessian: 'not positive
    definite … not a minimum' on one maneuver; Zde 0.90, ra 0.87 of it on two)."""
    pytest.importorskip("statsmodels")
    model = short_period(noise)
    rng = np.random.default_rng(1)
    mans = []
    for _ in range(maneuvers):
        u = np.zeros((N, 1))
        u[20:45], u[45:70] = 0.05, -0.05
        z = simulate_outputs(model.system(model.theta_true), u, np.zeros(2), rng)
        z[100:130, 0] = np.nan
        mans.append(make_maneuver(u, z))
    data = Dataset.of(mans)
    ref = fit("smoothing-ml", model, data, crb="hessian")
    assert ref.converged, ref.message
    res = fit("statsmodels-ml", model.with_initial(ref.estimates), data)
    assert res.converged and res.optimality <= 1e-3, res.message
    assert "not a minimum" not in res.message
    assert np.all(np.abs(res.estimates - ref.estimates) / ref.crb < 1e-3)
    np.testing.assert_allclose(res.crb, ref.crb, rtol=2e-3)
    assert "central differences of statsmodels' log-likelihood" in res.crb_method


def test_statsmodels_ml_out_of_iterations_does_not_read_optimal():
    """max_iter = 0 from the example's optimum: L-BFGS-B stops at once (not converged); the
    answer passes the optimality test, and the message says so without 'optimal:'."""
    pytest.importorskip("statsmodels")
    model, data = scalar_example()
    best = fit("statsmodels-ml", model, data)
    assert best.converged, best.message
    res = fit("statsmodels-ml", model.with_initial(best.estimates), data, max_iter=0)
    assert not res.converged
    assert "; optimal:" not in res.message and "max_iter = 0" in res.message, res.message
