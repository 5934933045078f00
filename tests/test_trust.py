"""Answers a user can trust (docs/methods.md §2, §9): converged means optimal, CRBs mean what
they say or are null, ill-posed inputs are input errors — each case through the command
line or the methods, with the expected outcome.

References are independent of the method under test: the truth of a simulation, another
method's bound on the same likelihood, or a property (an irrelevant parameter has no
information at all).
"""
import json

import numpy as np
import pytest

from idbench.cli import main
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario, simulate_outputs

SCALAR_MODEL = """name = "scalar"
states = ["x"]
inputs = ["u", "v"]
outputs = ["z"]
noises = ["w"]
[matrices]
Phi = [["a"]]
Gamma_u = [[1.0, "d"]]
Gamma_w = [[1.0]]
H = [["h"]]
[noise]
Q = [[0.01]]
R = [[0.1]]
[initial_state]
mean = [0.0]
covariance = [[0.0]]
[parameters]
a = { initial = A0 }
h = { initial = 0.3 }
d = { initial = 0.2 }
"""


def scalar_files(tmp_path, N=60, v=0.0, a0=0.7, missing=False):
    """A model with a parameter d on an input v (zero unless asked) and a CSV of N rows."""
    model = tmp_path / "model.toml"
    model.write_text(SCALAR_MODEL.replace("A0", str(a0)))
    rng = np.random.default_rng(4)
    u = np.sign(np.sin(np.arange(N) / 3.0))
    x, rows = 0.0, ["u,v,z"]
    for k in range(N):
        z = 0.5 * x + rng.normal(0, 0.1 ** 0.5)
        rows.append(f"{float(u[k])!r},{v!r},{'' if missing else repr(float(z))}")
        x = 0.9 * x + u[k] + v * 0.3 + rng.normal(0, 0.1)
    data = tmp_path / "data.csv"
    data.write_text("\n".join(rows) + "\n")
    return model, data


def identify(capsys, *argv):
    code = main(["identify", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("N, missing", [(1, False), (2, False), (40, True)])
def test_too_little_data_is_an_input_error(tmp_path, capsys, N, missing):
    """N = 1 or 2 samples for a, h, d, or every measurement missing: said, not fitted."""
    model, data = scalar_files(tmp_path, N=N, missing=missing)
    code, out, err = identify(capsys, model, data)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert ("too few" in err) if not missing else ("no measurement" in err)


@pytest.mark.parametrize("method", ["smoothing-id", "smoothing-ml", "filter-error-ml",
                                    "output-error", "augmented-smoother", "statsmodels-ml"])
def test_a_parameter_with_no_effect_gets_a_null_crb_and_is_named(tmp_path, capsys, method):
    """d multiplies an input that is zero throughout: no method may give it a bound."""
    model, data = scalar_files(tmp_path)
    code, out, err = identify(capsys, model, data, "--method", method)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["parameters"]["d"]["crb"] is None, doc["parameters"]
    assert doc["parameters"]["a"]["crb"] is not None and doc["parameters"]["h"]["crb"]
    assert "no information on d" in doc["message"], doc["message"]


def test_converged_means_a_minimum(tmp_path, capsys):
    """From a = 10 (far outside the stable region) a method either reaches a minimum where
    the exact Hessian is positive definite, or says it did not: never 'converged' where
    the Hessian is not positive definite."""
    model, data = scalar_files(tmp_path, a0=10.0)
    ran = 0
    for method in ("smoothing-id", "smoothing-ml", "filter-error-ml"):
        code, out, err = identify(capsys, model, data, "--method", method)
        if code == 2:                      # an input error (e.g. no steady filter) is fine
            assert len(err.strip().splitlines()) == 1, err
            continue
        assert code == 0, err
        ran += 1
        doc = json.loads(out)
        if doc["converged"]:
            assert doc["optimality"] <= 1e-3 and abs(doc["parameters"]["a"]["estimate"]) < 1.2
        else:
            assert doc["message"].startswith(("not optimal", "reached max_iter", "step halving",
                                              "line search", "no ")), doc["message"]
    assert ran >= 1                        # the test must see at least one answer


def test_a_steady_state_filter_needs_one_at_the_start(tmp_path, capsys):
    """filter-error-ml with steady_state=true from an unstable, unobservable start: an input
    error naming the poles, not a different 'converged' answer per method."""
    doc = SCALAR_MODEL.replace("A0", "1.5").replace('H = [["h"]]', 'H = [[0.0]]').replace(
        'h = { initial = 0.3 }\n', "").replace('Gamma_u = [[1.0, "d"]]', 'Gamma_u = [[1.0, "h"]]')
    doc = doc.replace('d = { initial = 0.2 }', 'h = { initial = 0.2 }')
    _, data = scalar_files(tmp_path)
    (tmp_path / "model.toml").write_text(doc)
    code, out, err = identify(capsys, tmp_path / "model.toml", data, "--method",
                              "filter-error-ml", "--option", "steady_state=true")
    assert code == 2 and out == "" and "poles" in err and "1.5" in err, err


def test_output_error_crb_uses_the_residual_covariance():
    """The model's R 10× too small must not make output error's CRBs √10 too small: with
    R̂ estimated from the residuals the bounds agree with the right-R fit's."""
    sc = find_scenario("scalar-doublet")
    data = sc.simulate(3)
    doc = {k: v for k, v in sc.doc.items() if k not in ("simulation", "variants", "bench")}
    right = model_from_dict(doc)
    wrong = model_from_dict({**doc, "noise": {"Q": [[0.01]], "R": [[0.01]]}})
    oe = get_method("output-error")
    r_right = oe.fit(Problem(right, data), oe.parse_options({}))
    r_wrong = oe.fit(Problem(wrong, data), oe.parse_options({}))
    np.testing.assert_allclose(r_wrong.estimates, r_right.estimates, rtol=1e-6)
    np.testing.assert_allclose(r_wrong.crb, r_right.crb, rtol=1e-6)
    assert "R̂ =" in r_wrong.message


def test_statsmodels_ml_sums_the_information_of_two_maneuvers():
    """Two maneuvers: statsmodels-ml's CRBs equal filter-error-ml's (the same exact
    likelihood, its eq. 14 information) within 2 %, whatever the file order."""
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    mans = [sc.simulate(1).maneuvers[0], sc.simulate(2).maneuvers[0]]
    ml, sm = get_method("filter-error-ml"), get_method("statsmodels-ml")
    ref = ml.fit(Problem(model, Dataset.of(mans)), ml.parse_options({}))
    for order in (mans, mans[::-1]):
        res = sm.fit(Problem(model, Dataset.of(order)), sm.parse_options({}))
        np.testing.assert_allclose(res.crb, ref.crb, rtol=0.02)


def test_newton_reaches_the_tight_optimum_of_a_mimo_case():
    """smoothing-id's Newton steps and its BFGS at a tight tolerance reach the same θ̂ to
    1e-6 CRB on a 3-state, 2-output model with eight parameters and two maneuvers."""
    from test_gradient import doc
    model = model_from_dict(doc("discrete"))
    truth = model.system(model.theta0)
    rng = np.random.default_rng(8)
    mans = []
    for N in (150, 100):
        u = rng.normal(size=(N, 2))
        mans.append(make_maneuver(u, simulate_outputs(truth, u, model.x0, rng)))
    data = Dataset.of(mans, [1.0, 0.5])
    start = model_from_dict({**doc("discrete"), "parameters": {
        k: {"initial": float(v) * 1.1} for k, v in zip(model.names, model.theta0)}})
    si = get_method("smoothing-id")
    newton = si.fit(Problem(start, data), si.parse_options({"tol": "1e-14"}))
    bfgs = si.fit(Problem(start, data), si.parse_options(
        {"optimizer": "bfgs", "tol": "1e-14", "max_iter": "500"}))
    assert newton.converged and bfgs.converged, (newton.message, bfgs.message)
    assert newton.iterations < bfgs.iterations
    assert np.all(np.abs(newton.estimates - bfgs.estimates) / newton.crb < 1e-6)
