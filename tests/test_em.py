"""EM with noise parameters (idbench/methods/em.py, idbench/em_steps.py; docs/methods.md §12):
Q and R estimated by an ECM step in closed form.

References are independent of the code under test: smoothing-ml (another implementation of
the same likelihood), the dense Gaussian likelihood of all measurements and its central
differences, and the expected complete-data log-likelihood written here from the dense
posterior of (x_0, w_0, …), maximized by scipy.
"""
import numpy as np
import pytest
from scipy.optimize import minimize

from idbench.data import Dataset, make_maneuver
from idbench.errors import EvaluationError, InputError
from idbench.model import model_from_dict
from idbench.problem import Problem
from test_methods_classical import (EM_TRUE, _module, dense_nll, em_doc, evaluate, joint,
                                    nan_z, simulate_noisy, test_inputs)
from test_smoothing_ml import fit, noise_data, scalar_noise_doc

TIGHT = dict(tol="1e-12", max_iter="20000")

DIAG = ({"diag": ["q1", "q2"]}, {"diag": ["r1", "r2"]},
        dict(q1={"initial": 0.05, "true": 0.02, "lower": 0.0}, q2={"initial": 0.03, "true": 0.01},
             r1={"initial": 0.1, "true": 0.05}, r2={"initial": 0.1, "true": 0.04}))
SCALE = ([["q", "0.5*q"], ["0.5*q", "q"]], {"diag": [0.05, "r2"]},
         dict(q={"initial": 0.05, "true": 0.02}, r2={"initial": 0.1, "true": 0.04}))
FREE = ({"diag": [0.02, "q2"]}, [["r1", "r12"], ["r12", "r2"]],
        dict(q2={"initial": 0.03, "true": 0.01}, r1={"initial": 0.1, "true": 0.05},
             r12={"initial": 0.0, "true": 0.01}, r2={"initial": 0.1, "true": 0.04}))


def mimo_case(structure, N, seed, channel_gaps=True):
    """em_doc's two-state model (docs: test_methods_classical) with noise parameters; a
    missing sample, and (``channel_gaps``) one missing value in each channel."""
    Q, R, extra = structure
    doc = em_doc()
    doc["noise"] = {"Q": Q, "R": R}
    doc["parameters"].update(extra)
    model = model_from_dict(doc)
    truth = np.array(list(EM_TRUE.values()) + [v.get("true", v["initial"]) for v in extra.values()])
    u = test_inputs(N, seed)
    z = simulate_noisy(model.system(truth), u, model.x0, np.random.default_rng(seed))
    if channel_gaps:
        z[5, 1] = z[7, 0] = np.nan
    z[N // 2, :] = np.nan
    return model, Dataset.of([make_maneuver(u, z)]), truth


def tall_case(N=40, seed=2):
    """One noise channel driving both states (Γw 2×1): Q pulled back through Γw⁺."""
    doc = {"name": "tall", "time": "discrete", "states": ["x1", "x2"], "inputs": ["u"],
           "outputs": ["y1", "y2"], "noises": ["w"],
           "matrices": {"Phi": [[0.8, 0.2], [-0.3, 0.6]], "Gamma_u": [["g"], ["0.5*g"]],
                        "Gamma_w": [[1.0], [0.5]], "H": [[1.0, 0.0], [0.0, "h"]],
                        "D": [[0.0], ["d"]]},
           "noise": {"Q": [["q"]], "R": {"diag": ["r1", "r2"]}},
           "initial_state": {"mean": [0.1, -0.1], "covariance": {"diag": [0.2, 0.1]}},
           "parameters": {"g": {"initial": 0.6}, "h": {"initial": 1.1}, "d": {"initial": 0.1},
                          "q": {"initial": 0.05}, "r1": {"initial": 0.08},
                          "r2": {"initial": 0.06}}}
    model = model_from_dict(doc)
    u = test_inputs(N, seed)
    z = simulate_noisy(model.system([0.5, 1.2, 0.2, 0.03, 0.05, 0.04]), u, model.x0,
                       np.random.default_rng(seed))
    z[3, 1] = z[9, 0] = z[N // 2] = np.nan
    return model, Dataset.of([make_maneuver(u, z)])


def reference(model, data, truth):
    """smoothing-ml started at the truth (from EM's start its quasi-Newton search can run a
    variance towards 0: seen on FREE, seed 4, and on DIAG at N = 1000), with crb=hessian:
    its default CRB is the eq. 14 (expected) information since ce5e17f, 3 % from EM's
    observed information on q; the Hessian is the same curvature as EM's."""
    return fit("smoothing-ml", model.with_initial(truth), data, crb="hessian")


def assert_same_optimum(em, ml, crb_units=1e-3):
    assert em.converged and ml.converged, (em.message, ml.message)
    gap = np.abs(em.estimates - ml.estimates) / ml.crb
    assert np.all(gap < crb_units), gap
    np.testing.assert_allclose(em.crb, ml.crb, rtol=1e-3)


# -- (a) the optimum of the likelihood, as smoothing-ml finds it -------------------------------

def test_scalar_q_and_r_same_optimum_as_smoothing_ml():
    model = model_from_dict(scalar_noise_doc(400))
    data = noise_data(model, 400, 3)
    em = fit("em", model, data, **TIGHT)
    assert_same_optimum(em, reference(model, data, model.theta_true))
    costs = [it.cost for it in em.trace]
    assert all(b <= a + 1e-9 * abs(a) for a, b in zip(costs, costs[1:]))   # ECM is monotone


@pytest.mark.parametrize("structure", [DIAG, SCALE], ids=["diag", "scale"])
def test_mimo_noise_parameters_same_optimum_as_smoothing_ml(structure):
    model, data, truth = mimo_case(structure, 200, 3)
    assert_same_optimum(fit("em", model, data, **TIGHT), reference(model, data, truth))


def test_free_block_of_r_same_optimum_as_smoothing_ml():
    model, data, truth = mimo_case(FREE, 200, 4, channel_gaps=False)
    assert_same_optimum(fit("em", model, data, **TIGHT), reference(model, data, truth))


# -- the gradient (Fisher's identity) is the exact score ---------------------------------------

@pytest.mark.parametrize("case", ["diag", "free", "tall", "two maneuvers"])
def test_gradient_of_noise_parameters_is_the_exact_score(case):
    """Also with two maneuvers of weights 1 and 0.6 (the moments are α-weighted sums)."""
    model, data = (tall_case() if case == "tall" else
                   mimo_case(DIAG if case != "free" else FREE, 40, 1, case != "free")[:2])
    if case == "two maneuvers":
        data = Dataset.of([data.maneuvers[0], mimo_case(DIAG, 25, 7)[1].maneuvers[0]],
                          [1.0, 0.6])
    th = model.theta0 * 1.1

    def oracle(t):
        return sum(a * dense_nll(model.system(t), man.u, nan_z(man), model.x0, model.P0)
                   for man, a in zip(data.maneuvers, data.weights))

    J, g = evaluate("em", model, data, th)
    assert J == pytest.approx(oracle(th), rel=1e-11)
    h = 1e-6
    fd = [(oracle(th + h * e) - oracle(th - h * e)) / (2 * h) for e in np.eye(model.p)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)


# -- (b) the M-step for Q and R maximizes the expected complete-data likelihood ----------------

def expected_complete_nll(model, dyn, at, man):
    """f(noise parameters) = E[−ln p(w, v | …)] up to constants, with w_k = Γw⁺(x_{k+1} −
    Φx_k − Γu u_k) and ν_k = z_k − Hx_k − Du_k at the dynamics of θ = ``dyn`` (its noise
    entries ignored), the expectation over the dense Gaussian posterior of (x_0, w_0, …) at
    θ′ = ``at`` (written here, no smoother)."""
    s0 = model.system(at)
    z = nan_z(man)
    T, c, A, mu, Sv, Rb, zz, vbar = joint(s0, man.u, z, model.x0, model.P0)
    Sz = A @ Sv @ A.T + Rb
    vhat = vbar + Sv @ A.T @ np.linalg.solve(Sz, zz - mu)
    Cv = Sv - Sv @ A.T @ np.linalg.solve(Sz, A @ Sv)
    s = model.system(dyn)
    Gp = np.linalg.pinv(s.Gamma_w)

    def moment(L, l):                       # E[(Lv + l)(Lv + l)ᵀ]
        m = L @ vhat + l
        return L @ Cv @ L.T + np.outer(m, m)
    Ew = [moment(Gp @ (T[k + 1] - s.Phi @ T[k]),
                 Gp @ (c[k + 1] - s.Phi @ c[k] - s.Gamma_u @ man.u[k]))
          for k in range(man.N - 1)]
    En = [moment(-s.H @ T[k], z[k] - s.H @ c[k] - s.D @ man.u[k]) for k in range(man.N)]

    def f(noise_values):
        th = np.array(dyn, float)
        th[model_noise(model)] = noise_values
        try:
            sn = model.system(th)
        except EvaluationError:                 # Q or R not positive definite there
            return np.inf
        out = 0.0
        for E in Ew:
            out += 0.5 * (np.linalg.slogdet(sn.Q)[1] + np.trace(np.linalg.solve(sn.Q, E)))
        for k, E in enumerate(En):
            o = np.flatnonzero(man.mask[k])
            if o.size:
                Ro = sn.R[np.ix_(o, o)]
                out += 0.5 * (np.linalg.slogdet(Ro)[1] +
                              np.trace(np.linalg.solve(Ro, E[np.ix_(o, o)])))
        return out
    return f


def model_noise(model):
    return np.isin(model.names, model.noise_parameters)


@pytest.mark.parametrize("case", ["diag", "scale", "free", "tall"])
def test_noise_m_step_maximizes_the_expected_complete_data_likelihood(case):
    if case == "tall":
        model, data = tall_case()
    else:
        model, data, _ = mimo_case({"diag": DIAG, "scale": SCALE, "free": FREE}[case], 30, 2,
                                   channel_gaps=case != "free")
    noise = model_noise(model)
    at = model.theta0
    dyn = at + np.where(noise, 0.0, 0.07)               # Φ, Γu, H, D moved by a CM-step
    from idbench.method import get_method
    method = get_method("em")
    obj = _module("em").EMObjective(Problem(model, data), method.parse_options({}))
    inf = np.full(model.p, np.inf)
    new = obj.noise_step(dyn.copy(), obj.e_step(at), -inf, inf)
    assert np.array_equal(new[~noise], dyn[~noise])    # the dynamics are left alone
    f = expected_complete_nll(model, dyn, at, data.maneuvers[0])
    ref = minimize(f, at[noise], method="Nelder-Mead",
                   options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 20000}).x
    np.testing.assert_allclose(new[noise], ref, rtol=1e-5, atol=1e-8)
    h = 1e-6 * np.abs(new[noise])
    grad = [(f(new[noise] + e) - f(new[noise] - e)) / (2 * e.max()) for e in np.diag(h)]
    np.testing.assert_allclose(grad, 0.0, atol=1e-5 * abs(f(new[noise])))
    assert f(new[noise]) < f(at[noise])


# -- (c) truth recovered --------------------------------------------------------------------

def test_scalar_noise_truth_within_three_crb():
    model = model_from_dict(scalar_noise_doc(1000))
    em = fit("em", model, noise_data(model, 1000, 1), **TIGHT)
    assert em.converged, em.message
    assert np.all(np.abs(em.estimates - model.theta_true) < 3 * em.crb), (em.estimates, em.crb)


def test_mimo_noise_truth_within_three_crb():
    model, data, truth = mimo_case(SCALE, 1000, 5)
    em = fit("em", model, data, **TIGHT)
    assert em.converged, em.message
    assert np.all(np.abs(em.estimates - truth) < 3 * em.crb), (em.estimates, em.crb)


# -- (d) structures without a closed form: one line naming the entry -------------------------

@pytest.mark.parametrize("Q, R, params, gaps, field", [
    ([["q", 0.001], [0.001, "q"]], {"diag": ["r1", "r2"]}, "q r1 r2", True, "noise.Q[0][1]"),
    ({"diag": ["q1", "q2"]}, {"diag": ["r1", "r1 + 0.01"]}, "q1 q2 r1", True, "noise.R[1][1]"),
    ({"diag": ["q1", "q2"]}, {"diag": ["r1", "r2*r2"]}, "q1 q2 r1 r2", True,
     "noise.R[1][1]"),
    ([["q1", "q12"], ["q12", "q1"]], {"diag": ["r1", "r2"]}, "q1 q12 r1 r2", True,
     "noise.Q[0][0]"),
    ({"diag": ["q1", "q2"]}, {"diag": ["q1", "r2"]}, "q1 q2 r2", True, "parameters.q1"),
    ({"diag": ["q1", "q2"]}, [["r1", "r12"], ["r12", "r2"]], "q1 q2 r1 r12 r2", True,
     "noise.R[0][1]"),
])
def test_structures_without_a_closed_form_are_refused_in_one_line(Q, R, params, gaps, field):
    extra = {k: {"initial": 0.001 if len(k) == 3 else 0.05} for k in params.split()}
    model = mimo_case((Q, R, extra), 30, 1, channel_gaps=gaps)[0]
    data = mimo_case(DIAG, 30, 1, channel_gaps=gaps)[1]
    with pytest.raises(InputError) as exc:
        fit("em", model, data)
    line = exc.value.line()
    assert exc.value.field == field
    assert "\n" not in line and field in line and "smoothing-ml" in line


def test_rank_deficient_gamma_w_with_q_parameters_is_refused():
    doc = em_doc()
    doc["matrices"]["Gamma_w"] = [[1.0, 2.0], [0.5, 1.0]]
    doc["matrices"]["Phi"] = [[0.8, 0.2], [-0.3, 0.6]]
    doc["noise"]["Q"] = {"diag": ["q1", 0.01]}
    doc["parameters"] = {"h": {"initial": 1.0}, "q1": {"initial": 0.02}}
    doc["matrices"]["Gamma_u"] = [[1.0], [0.5]]
    doc["matrices"]["D"] = [[0.0], [0.0]]
    model = model_from_dict(doc)
    _, data, _ = mimo_case(DIAG, 30, 1)
    with pytest.raises(InputError) as exc:
        fit("em", model, data)
    assert exc.value.field == "matrices.Gamma_w" and "rank 1" in exc.value.message


def test_a_prior_on_a_noise_parameter_is_refused():
    structure = (DIAG[0], DIAG[1], {**DIAG[2], "r1": {"initial": 0.1, "true": 0.05,
                                                       "prior_mean": 0.05, "prior_std": 0.01}})
    model, data, _ = mimo_case(structure, 30, 1)
    with pytest.raises(InputError) as exc:
        fit("em", model, data)
    assert exc.value.field == "parameters.r1.prior_std"
