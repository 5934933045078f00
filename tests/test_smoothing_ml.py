"""smoothing-ml (docs/methods.md §7): the exact likelihood from the smoother is the same
function as filter-error ML's exact time-varying filter, so both reach the same optimum;
noise covariances as parameters are recovered; J* methods refuse them.

The reference is another algorithm (the Kalman filter's prediction-error decomposition with
its own sensitivities), never smoothing-ml itself; tolerances are in CRB units.
"""
import numpy as np
import pytest

from idbench.data import Dataset, make_maneuver
from idbench.errors import InputError
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario, simulate_outputs
from test_gradient import doc

TIGHT = {"tol": "1e-13", "max_iter": "300"}


def fit(name, model, data, **options):
    method = get_method(name)
    opts = method.parse_options({**TIGHT, **options})
    return method.fit(Problem(model, data), opts)


def assert_same_optimum(a, b, crb_units=0.01):
    assert a.converged and b.converged, (a.message, b.message)
    gap = np.abs(a.estimates - b.estimates) / b.crb
    assert np.all(gap < crb_units), gap


def test_scalar_example_same_optimum_as_exact_filter_error_ml():
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    for seed in (1, 2, 3):
        data = sc.simulate(seed)
        assert_same_optimum(fit("smoothing-ml", model, data), fit("filter-error-ml", model, data))


@pytest.mark.parametrize("time", ["discrete", "continuous"])
def test_mimo_model_same_optimum_as_exact_filter_error_ml(time):
    """Three states, two outputs, two noises, eight parameters in every matrix kind, a
    proper P0, missing samples and a missing channel; two maneuvers with weights."""
    model = model_from_dict(doc(time))
    truth = model.system(model.theta0)
    rng = np.random.default_rng(5)
    mans = []
    for N in (120, 90):
        u = rng.normal(size=(N, 2))
        z = simulate_outputs(truth, u, model.x0, rng)
        z[rng.choice(N, 6, replace=False)] = np.nan
        z[rng.choice(N, 6, replace=False), 1] = np.nan
        mans.append(make_maneuver(u, z))
    data = Dataset.of(mans, [1.0, 0.6])
    start = model_from_dict({**doc(time), "parameters": {
        k: {"initial": float(v) * 1.05} for k, v in zip(model.names, model.theta0)}})
    assert_same_optimum(fit("smoothing-ml", start, data), fit("filter-error-ml", start, data))


def scalar_noise_doc(N):
    return {
        "time": "discrete", "states": ["x"], "inputs": ["u"], "outputs": ["z"],
        "noises": ["w"],
        "matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "Gamma_w": [[1.0]], "H": [["h"]]},
        "noise": {"Q": [["q"]], "R": {"diag": ["r"]}},
        "initial_state": {"mean": [0.0], "covariance": [[0.0]]},
        "parameters": {"a": {"initial": 0.7, "true": 0.9}, "h": {"initial": 0.3, "true": 0.5},
                       "q": {"initial": 0.05, "true": 0.01},
                       "r": {"initial": 0.3, "true": 0.1}},
    }


def noise_data(model, N, seed):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.choice([-1.0, 1.0], size=N // 10 + 1), 10)[:N, None]
    z = simulate_outputs(model.system(model.theta_true), u, np.zeros(1), rng)
    return Dataset.of([make_maneuver(u, z)])


def test_noise_covariances_are_recovered_within_three_crb():
    model = model_from_dict(scalar_noise_doc(2000))
    assert model.noise_parameters == ("q", "r")
    for seed in (1, 2):
        res = fit("smoothing-ml", model, noise_data(model, 2000, seed), steady_state="true")
        assert res.converged, res.message
        z = np.abs(res.estimates - model.theta_true) / res.crb
        assert np.all(z < 3.0), (res.estimates, res.crb)


def test_noise_parameters_same_optimum_as_the_kalman_likelihood():
    """With q and r free, the optimum is where the exact Kalman-filter likelihood (written
    here with the project's Kalman filter, differentiated by central differences) is
    stationary."""
    from idbench.smoother import kalman
    model = model_from_dict(scalar_noise_doc(400))
    data = noise_data(model, 400, 3)
    res = fit("smoothing-ml", model, data)
    man = data.maneuvers[0]

    def nll(theta):
        s = model.system(theta)
        _, _, quad, logdet, count = kalman(s, man, np.zeros(1), np.zeros((1, 1)))
        return quad + 0.5 * logdet
    grad = []
    for i in range(model.p):
        e = np.zeros(model.p)
        e[i] = 1e-6
        grad.append((nll(res.estimates + e) - nll(res.estimates - e)) / 2e-6)
    # a stationary point: the gradient moves θ by far less than its CRB
    assert np.all(np.abs(np.array(grad)) * res.crb ** 2 < 1e-3 * res.crb), grad


@pytest.mark.parametrize("name", ["smoothing-id"])
def test_j_star_methods_refuse_noise_parameters(name):
    model = model_from_dict(scalar_noise_doc(50))
    with pytest.raises(InputError) as exc:
        fit(name, model, noise_data(model, 50, 1))
    assert exc.value.field == "parameters.q"
    assert "no minimum" in exc.value.message and "smoothing-ml" in exc.value.message


def test_a_trial_point_with_a_negative_variance_is_backed_off():
    """Start so close to q = 0 that the first steepest-descent step would make it negative:
    the model refuses the trial point (not positive definite), the line search backs off,
    and the fit ends at a positive variance."""
    model = model_from_dict({**scalar_noise_doc(300), "parameters": {
        "a": {"initial": 0.9}, "h": {"initial": 0.5}, "q": {"initial": 1e-4},
        "r": {"initial": 0.1}}})
    truth = model_from_dict(scalar_noise_doc(300))
    res = fit("smoothing-ml", model, noise_data(truth, 300, 4))
    q = res.estimates[model.names.index("q")]
    assert res.converged and q > 0


def test_a_noise_covariance_not_positive_definite_at_the_start_is_an_input_error():
    bad = scalar_noise_doc(10)
    bad["parameters"]["r"]["initial"] = -0.1
    with pytest.raises(InputError) as exc:
        model_from_dict(bad)
    assert exc.value.field == "noise.R" and "positive definite" in exc.value.message


def test_filter_error_ml_sensitivities_estimate_noise_parameters_too():
    """Gauss–Newton with the sensitivity filters reaches smoothing-ml's optimum with q and r
    unknown: the perturbed filters, and the analytic ones (the default, which differentiate
    Q and R too), steady and time varying."""
    model = model_from_dict(scalar_noise_doc(400))
    data = noise_data(model, 400, 3)
    ml = fit("smoothing-ml", model, data)
    fe = fit("filter-error-ml", model, data, sensitivity="perturbation")
    assert np.all(np.abs(ml.estimates - fe.estimates) / ml.crb < 0.05)
    unset = fit("filter-error-ml", model, data, gradient="sensitivity")
    analytic = fit("filter-error-ml", model, data, gradient="sensitivity",
                   sensitivity="analytic")
    assert unset.converged and np.array_equal(unset.estimates, analytic.estimates)
    assert np.all(np.abs(unset.estimates - ml.estimates) / ml.crb < 0.01)
    steady = fit("filter-error-ml", model, data, steady_state="true", gradient="sensitivity")
    assert steady.converged, steady.message
    assert np.all(np.abs(steady.estimates - ml.estimates) / ml.crb < 0.5)


def test_filter_error_ml_adjoint_estimates_noise_parameters():
    """The adjoint gradient differentiates through Q and R: the same optimum as smoothing-ml."""
    model = model_from_dict(scalar_noise_doc(400))
    data = noise_data(model, 400, 3)
    ml = fit("smoothing-ml", model, data)
    adj = fit("filter-error-ml", model, data, gradient="adjoint")
    assert adj.converged, adj.message
    assert np.all(np.abs(ml.estimates - adj.estimates) / ml.crb < 0.01)


def test_filter_error_ml_adjoint_with_noise_parameters_and_the_steady_filter():
    """With noise parameters the adjoint's H_0 and CRB come from the steady filter's
    analytic sensitivities, which must differentiate Q and R too (when they held them fixed
    and still gave H_0, q ran off)."""
    model = model_from_dict(scalar_noise_doc(1000))
    data = noise_data(model, 1000, 5)
    res = fit("filter-error-ml", model, data, gradient="adjoint", steady_state="true")
    assert res.converged, res.message
    assert np.all(np.abs(res.estimates - model.theta_true) < 4 * res.crb), res.estimates


def test_default_crb_is_the_information_of_the_same_likelihood():
    """crb=information (the default): at smoothing-ml's answer the CRB is sqrt(diag M⁻¹) with
    M = Σ_k ∂eᵀΣ_k⁻¹∂e + ½ tr(Σ_k⁻¹∂Σ_kΣ_k⁻¹∂Σ_k) of the exact time-varying filter (innovations
    of an independent filter written in tests/test_filter_error_ml.py, derivatives by
    central differences; the scalar example, two maneuvers weighted 1 and 0.5, samples
    missing); crb=hessian keeps the Hessian by differences of the exact gradient; both
    judge the same optimum."""
    from test_filter_error_ml import information_by_differences
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    mans = []
    for seed, gap in ((1, 4), (2, 9)):
        man = sc.simulate(seed).maneuvers[0]
        z = np.where(man.mask, man.z, np.nan)
        z[gap] = np.nan
        mans.append(make_maneuver(man.u, z))
    data = Dataset.of(mans, weights=[1.0, 0.5])
    res = fit("smoothing-ml", model, data)
    assert res.converged, res.message
    assert res.crb_method.startswith("information matrix")
    M = information_by_differences(model, data, res.estimates, steady=False)
    np.testing.assert_allclose(res.crb, np.sqrt(np.diag(np.linalg.inv(M))), rtol=1e-5)
    hess = fit("smoothing-ml", model, data, crb="hessian")
    assert hess.converged and hess.crb_method.startswith("Hessian by central differences")
    assert_same_optimum(res, hess, crb_units=1e-3)


def test_noise_parameters_crb_is_the_information_and_a_diffuse_p0_the_hessian():
    """With noise parameters the default CRB is still the eq. 14 information of the same
    likelihood (the analytic sensitivities differentiate Q and R): sqrt(diag M⁻¹) of the
    independent filter by differences; with a diffuse P_0 (no exact filter) the Hessian by
    differences, and it says so."""
    from test_filter_error_ml import information_by_differences
    model = model_from_dict(scalar_noise_doc(200))
    data = noise_data(model, 200, 5)
    res = fit("smoothing-ml", model, data)
    assert res.converged, res.message
    assert res.crb_method.startswith("information matrix")
    M = information_by_differences(model, data, res.estimates, steady=False)
    np.testing.assert_allclose(res.crb, np.sqrt(np.diag(np.linalg.inv(M))), rtol=1e-5)
    doc = scalar_noise_doc(200)
    doc["initial_state"] = {"mean": [0.0], "covariance": "diffuse"}
    diffuse = model_from_dict(doc)
    res = fit("smoothing-ml", diffuse, data)
    assert res.converged, res.message
    assert res.crb_method.startswith("Hessian by central differences")
