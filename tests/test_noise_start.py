"""The quasi-Newton start of smoothing-ml (docs/methods.md §2, §7): its default H_0
(``initial_hessian=tangent``: the Gauss–Newton matrix of J* from the tangent pass, the
noise parameters' rows and columns from central differences of the exact gradient; with
noise parameters ``auto`` takes the eq. 14 information instead) against dense oracles, and
fits from ordinary starts
that reach the maximum of the likelihood filter-error-ml's exact filter — an independent
implementation — finds. From H_0 = I these fits stopped short (a variance run towards 0,
or max_iter; on the reduced BO-105 model 0.13 CRB short after 50 iterations)."""
import numpy as np
import pytest

from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import Scenario, find_scenario, fix_parameters
from oracles import dense_loglik
from test_em import DIAG, FREE, mimo_case
from test_tangent import central, stacked


@pytest.mark.parametrize("structure,N,seed", [(DIAG, 1000, 3), (FREE, 1000, 6)])
def test_smoothing_ml_reaches_the_likelihood_maximum(structure, N, seed):
    model, data, truth = mimo_case(structure, N, seed)
    sml, fem = get_method("smoothing-ml"), get_method("filter-error-ml")
    res = sml.fit(Problem(model, data), sml.parse_options({}))
    ref = fem.fit(Problem(model, data), fem.parse_options(
        {"gradient": "adjoint", "steady_state": "false", "max_iter": "300"}))
    assert ref.converged, ref.message
    assert res.converged, res.message
    assert res.cost == pytest.approx(ref.cost, abs=1e-6)
    assert np.max(np.abs(res.estimates - ref.estimates) / ref.crb) < 1e-2


def _second_differences(f, x, i, j, rel=1e-4):
    """∂²f/∂x_i∂x_j by the four-point central formula."""
    hi, hj = rel * max(abs(x[i]), 1e-2), rel * max(abs(x[j]), 1e-2)
    ei, ej = np.eye(x.size)[i] * hi, np.eye(x.size)[j] * hj
    return (f(x + ei + ej) - f(x + ei - ej) - f(x - ei + ej) + f(x - ei - ej)) / (4 * hi * hj)


def test_tangent_start_is_gauss_newton_of_j_star_with_the_noise_columns_of_the_nll():
    """At the start of the diagonal-Q, R model (5 system, 4 noise parameters): the system
    block is J*'s Gauss–Newton (variable-projection) matrix J_redᵀJ_red from the dense
    stacked least-squares problem, the noise rows and columns those of ∇²NLL (dense
    joint-Gaussian likelihood, second differences)."""
    model, data, _ = mimo_case(DIAG, 40, 2)
    man = data.maneuvers[0]
    z = np.where(man.mask, man.z, np.nan)
    sml = get_method("smoothing-ml")
    objective = sml.objective(Problem(model, data), sml.parse_options(
        {"initial_hessian": "tangent"}))
    assert objective.initial_hessian == "tangent"
    x = model.theta0.copy()
    H = objective.hessian_guess(x)

    A, b = stacked(model.system(x), man, model.x0, model.P0, False)
    s_hat = np.linalg.lstsq(A, b, rcond=None)[0]
    noise = np.isin(model.names, model.noise_parameters)
    assert noise.sum() == 4 and (~noise).sum() == 5
    sys_idx = np.flatnonzero(~noise)

    def residual(t):                       # r(θ) at the fixed ŝ, system parameters only
        full = x.copy()
        full[sys_idx] = t
        At, bt = stacked(model.system(full), man, model.x0, model.P0, False)
        return At @ s_hat - bt

    dr = central(residual, x[sys_idx], rel=1e-6)
    Qm = np.linalg.qr(A)[0]
    Jred = dr - Qm @ (Qm.T @ dr)
    ref = np.full_like(H, np.nan)
    ref[np.ix_(sys_idx, sys_idx)] = Jred.T @ Jred

    def nll(t):
        return dense_loglik(model.system(t), man.u, z, model.x0, model.P0)

    for i in range(x.size):
        for j in np.flatnonzero(noise):
            ref[i, j] = ref[j, i] = _second_differences(nll, x, i, j)
    scale = np.abs(ref).max()
    assert np.abs(H - ref).max() <= 1e-5 * scale


def reduced_bo105():
    """Ten BO-105 parameters free (the others at their start values), four maneuvers of
    150 samples, seed 3 (as tests/test_multi.py)."""
    sc = find_scenario("bo105-3211")
    keep = ["X_u", "Z_w", "L_p", "L_lat", "M_q", "M_lon", "N_r", "N_ped", "Y_v", "k_u"]
    doc = fix_parameters(sc.doc, keep)
    for man in doc["simulation"]["maneuvers"]:
        man["samples"] = 150
    model = model_from_dict(doc)
    data = Scenario(sc.name, sc.path, doc).simulate(3)
    return model, data


def test_smoothing_ml_default_start_reaches_the_optimum_on_a_reduced_bo105():
    """Ten BO-105 parameters, four 150-sample maneuvers (continuous time, no noise
    parameters): smoothing-ml with its default H_0 reaches filter-error-ml's (exact filter)
    likelihood maximum; from H_0 = I it was 0.13 CRB short after 50 iterations."""
    model, data = reduced_bo105()
    sml, fem = get_method("smoothing-ml"), get_method("filter-error-ml")
    res = sml.fit(Problem(model, data), sml.parse_options({}))
    ref = fem.fit(Problem(model, data), fem.parse_options(
        {"gradient": "adjoint", "steady_state": "false", "max_iter": "300"}))
    assert ref.converged and res.converged, (ref.message, res.message)
    assert res.iterations <= 20
    assert np.max(np.abs(res.estimates - ref.estimates) / ref.crb) < 1e-3


def test_smoothing_id_bfgs_from_the_tangent_start():
    """The paper's BFGS on J* with ``initial_hessian=tangent`` stops optimal within 25
    iterations (5 measured) at Newton's answer (whose Hessian and optimum
    tests/test_tangent.py checks against dense oracles); from the identity the same fit
    needs more than twice as many (56 measured)."""
    model, data = reduced_bo105()
    si = get_method("smoothing-id")

    def fit(**opts):
        return si.fit(Problem(model, data), si.parse_options(
            {k: str(v) for k, v in {"max_iter": 200, **opts}.items()}))
    newton = fit()
    bfgs = fit(optimizer="bfgs", initial_hessian="tangent")
    plain = fit(optimizer="bfgs")
    assert newton.converged and bfgs.converged and plain.converged
    assert bfgs.iterations <= 25 and plain.iterations > 2 * bfgs.iterations
    assert np.max(np.abs(bfgs.estimates - newton.estimates) / newton.crb) < 1e-3


def test_auto_start_with_noise_parameters_is_the_information_of_the_likelihood():
    """initial_hessian=auto on a model with noise parameters: H_0's curvature is the eq. 14
    information of the same likelihood — Σ ∂eᵀΣ⁻¹∂e + ½tr(Σ⁻¹∂ΣΣ⁻¹∂Σ) of an independent
    filter by central differences (tests/test_filter_error_ml.py) — not the tangent
    matrix; without noise parameters auto stays tangent."""
    from test_filter_error_ml import information_by_differences
    model, data, _ = mimo_case(DIAG, 40, 2)
    sml = get_method("smoothing-ml")
    objective = sml.objective(Problem(model, data), sml.parse_options({}))
    x = model.theta0.copy()
    M = information_by_differences(model, data, x, steady=False)
    np.testing.assert_allclose(objective.hessian_guess(x), M, rtol=1e-5,
                               atol=1e-7 * np.max(np.abs(M)))
    plain = find_scenario("scalar-doublet").model("correct-q")
    obj = sml.objective(Problem(plain, find_scenario("scalar-doublet").simulate(1)),
                        sml.parse_options({}))
    assert obj.guess == "tangent"
