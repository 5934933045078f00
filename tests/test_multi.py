"""Multi-maneuver identification (paper §IV–V): initial states recovered by the smoother at
no extra parameters, and a reduced BO-105 identification that converges in CI time."""
import numpy as np

from idbench.method import get_method
from idbench.methods.smoothing_id import cost_and_gradient
from idbench.optimize import hessian_by_differences
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import Scenario, find_scenario, fix_parameters


def test_smoother_recovers_each_maneuvers_initial_state_without_parameters():
    sc = find_scenario("scalar-multi")
    data = sc.simulate(11)
    model = sc.model("x0-unknown")
    si, ml = get_method("smoothing-id"), get_method("filter-error-ml")
    r_si = si.fit(Problem(model, data), si.parse_options({"crb": "hessian"}))
    r_ml = ml.fit(Problem(model, data), ml.parse_options(
        {"estimate_initial_state": "true", "steady_state": "true", "gradient": "sensitivity"}))
    assert r_si.converged and r_ml.converged
    assert r_si.estimates.size == 2  # θ only: the x0 come with the smoothing pass
    # Newton (the default): per maneuver one smoothing pass and one tangent pass, and a
    # second pair for the Gauss–Newton matrix where the start's Hessian is indefinite
    # (definiteness from central differences of the envelope gradient, not the tangent pass)
    problem = Problem(model, data)
    start = hessian_by_differences(lambda th: cost_and_gradient(problem, th)[1],
                                   np.asarray(model.theta0, float))
    pairs = 1 if np.linalg.eigvalsh(start).min() > 0 else 2
    assert r_si.gradient_passes == 3 * 2 * pairs and r_ml.gradient_passes == 3 * (2 + 1 + 1)
    truth = [3.0, -2.0, 1.0]
    x0_si = np.array(r_si.initial_states).ravel()
    x0_ml = np.array(r_ml.initial_states).ravel()
    # both estimate the same x0 (different costs: J* vs likelihood) near the truth; the
    # x0 posterior std here is ≈ sqrt(r)/h ≈ 0.6, so 0.5 is under one σ
    np.testing.assert_allclose(x0_si, truth, atol=0.5)
    np.testing.assert_allclose(x0_si, x0_ml, atol=0.1)
    assert np.all(np.abs(r_si.estimates - [0.9, 0.5]) < 3 * r_si.crb)


def test_reduced_bo105_identification_converges():
    """10 of the 58 BO-105 parameters free, four maneuvers of 150 samples."""
    sc = find_scenario("bo105-3211")
    keep = ["X_u", "Z_w", "L_p", "L_lat", "M_q", "M_lon", "N_r", "N_ped", "Y_v", "k_u"]
    doc = fix_parameters(sc.doc, keep)
    for man in doc["simulation"]["maneuvers"]:
        man["samples"] = 150
    reduced = Scenario(sc.name, sc.path, doc)
    model = model_from_dict(doc)
    # the fixed parameters sit at their start (DLR) values in the identification model; the
    # data come from the same model with the kept parameters at their true values
    truth = {k: doc["parameters"][k]["true"] for k in keep}
    si = get_method("smoothing-id")
    res = si.fit(Problem(model, reduced.simulate(3)),
                 si.parse_options({"crb": "hessian", "steady_state": "true", "tol": "1e-9",
                                   "max_iter": "200"}))
    assert res.converged, res.message
    z = (res.estimates - np.array([truth[k] for k in model.names])) / res.crb
    assert np.all(np.abs(z) < 4), dict(zip(model.names, np.round(z, 2)))
