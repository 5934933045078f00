"""Augmented-state nonlinear smoother (idbench/methods/augmented_smoother.py; docs/methods.md
§4, paper §III).

References come from independent computations: smoothing identification (docs/methods.md §2, its own
BFGS fit and Hessian-by-differences CRB), finite differences of the augmented model, the
paper's eq. 35 written out by hand.
"""
import json
import sys
from dataclasses import replace

import numpy as np
import pytest

from idbench import cli
from idbench.data import Dataset, make_maneuver
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.problem import Problem
from idbench.simulate import find_scenario, input_design, simulate_outputs

TIGHT = {"tol": 1e-12}


def _module(method_name):
    """The plug-in module the registry loaded (methods/*.py by path)."""
    return sys.modules[type(get_method(method_name)).__module__]


AUG = _module("augmented-smoother")
SID = _module("smoothing-id")


# -- fixtures -----------------------------------------------------------------------------

def scalar(variant="correct-q", prior=False):
    sc = find_scenario("scalar-doublet")
    model = sc.model(variant)
    if prior:
        pars = (replace(model.parameters[0], prior_mean=0.85, prior_std=0.05),
                replace(model.parameters[1], prior_mean=0.45, prior_std=0.1))
        model = replace(model, parameters=pars)
    return model, sc.simulate(1)


def ct_doc(covariance="diffuse", prior=False):
    """2-state continuous-time model, ZOH with dt = 0.1 (docs/methods.md §1); 5 parameters."""
    doc = {
        "name": "ct2", "time": "continuous", "dt": 0.1, "states": ["x1", "x2"],
        "inputs": ["u"], "outputs": ["y1", "y2"], "noises": ["w"],
        "matrices": {"A": [["a11", 1.0], ["a21", "a22"]], "B": [[0.0], ["b2"]],
                     "B_w": [[0.0], [1.0]], "H": [[1.0, 0.0], [0.0, "h2"]]},
        "noise": {"Q": [[0.05]], "R": {"diag": [0.01, 0.02]}},
        "initial_state": {"mean": [0.0, 0.0], "covariance": covariance},
        "parameters": {"a11": {"initial": -0.4, "true": -0.5},
                       "a21": {"initial": -3.0, "true": -4.0},
                       "a22": {"initial": -0.8, "true": -1.0},
                       "b2": {"initial": 1.5, "true": 2.0},
                       "h2": {"initial": 0.8, "true": 1.0}},
    }
    if prior:
        doc["parameters"]["a21"].update(prior_mean=-3.8, prior_std=0.3)
        doc["parameters"]["b2"].update(prior_mean=2.1, prior_std=0.2)
    return doc


def ct_maneuvers(model, seeds, N=100):
    system = model.system(model.theta_true)
    u = input_design({"design": "3211", "width": 5}, N, "test")[:, None]
    out = []
    for s in seeds:
        z = simulate_outputs(system, u, np.array([0.1 * s, 0.0]), np.random.default_rng(s))
        z[0, 1] = np.nan  # a missing channel exercises the per-sample patterns
        out.append(make_maneuver(u, z, name=f"m{s}"))
    return out


def fit(name, model, dataset, **opts):
    method = get_method(name)
    problem = Problem(model, dataset)
    return method.fit(problem, method.parse_options(opts)), problem


def assert_same_theta(aug, ref):
    """Agreement 1e-6 relative or 0.01 CRB (smoothing-id's Hessian CRB), the looser."""
    assert aug.converged and ref.converged, (aug.message, ref.message)
    tol = np.maximum(1e-6 * np.abs(ref.estimates), 0.01 * ref.crb)
    assert np.all(np.abs(aug.estimates - ref.estimates) <= tol), (aug.estimates, ref.estimates)


# -- Jacobians (eq. 35) ---------------------------------------------------------------------
# The augmented model sample by sample: the oracles of the vectorized linearization the fit
# uses (idbench.kernels.augmented_linearization).

def augmented_dynamics(model, y, u, w):
    """y_{k+1} = [Φ(θ)x + Γu(θ)u + Γw(θ)w; θ] (eqs. 31–33)."""
    x, theta = np.asarray(y[:model.n], float), np.asarray(y[model.n:], float)
    s = model.system(theta)
    return np.concatenate([s.Phi @ x + s.Gamma_u @ u + s.Gamma_w @ w, theta])


def augmented_output(model, y, u):
    """z = H(θ)x + D(θ)u (eq. 34, noise free)."""
    s = model.system(np.asarray(y[model.n:], float))
    return s.H @ np.asarray(y[:model.n], float) + s.D @ u


def augmented_jacobians(model, y, u, w):
    """(F, G, H_y) = (∂y_{k+1}/∂y, ∂y_{k+1}/∂w, ∂z/∂y) at (y, u, w) — eq. 35 in general:

    F = [[Φ, ∂Φ/∂θ x + ∂Γu/∂θ u + ∂Γw/∂θ w], [0, I]],  G = [Γw; 0],
    H_y = [H, ∂H/∂θ x + ∂D/∂θ u].
    """
    n, p = model.n, model.p
    x, theta = np.asarray(y[:n], float), np.asarray(y[n:], float)
    s, jac = model.system(theta, jacobians=True)
    u, w = np.atleast_1d(np.asarray(u, float)), np.atleast_1d(np.asarray(w, float))
    F = np.zeros((n + p, n + p))
    F[:n, :n], F[n:, n:] = s.Phi, np.eye(p)
    F[:n, n:] = (jac["Phi"] @ x + jac["Gamma_u"] @ u + jac["Gamma_w"] @ w).T
    G = np.vstack([s.Gamma_w, np.zeros((p, s.Gamma_w.shape[1]))])
    return F, G, np.hstack([s.H, (jac["H"] @ x + jac["D"] @ u).T])


def fd_jacobians(model, y, u, w, h=1e-6):
    F = np.column_stack([(augmented_dynamics(model, y + h * e, u, w)
                          - augmented_dynamics(model, y - h * e, u, w)) / (2 * h)
                         for e in np.eye(y.size)])
    G = np.column_stack([(augmented_dynamics(model, y, u, w + h * e)
                          - augmented_dynamics(model, y, u, w - h * e)) / (2 * h)
                         for e in np.eye(w.size)])
    Hy = np.column_stack([(augmented_output(model, y + h * e, u)
                           - augmented_output(model, y - h * e, u)) / (2 * h)
                          for e in np.eye(y.size)])
    return F, G, Hy


@pytest.mark.parametrize("which", ["scalar", "continuous"])
def test_jacobians_match_finite_differences(which):
    rng = np.random.default_rng(3)
    if which == "scalar":
        model = scalar()[0]
        y = np.array([0.7, 0.85, 0.45])
    else:
        model = model_from_dict(ct_doc())
        y = np.concatenate([rng.normal(size=2), model.theta_true + 0.1 * rng.normal(size=5)])
    u, w = rng.normal(size=1), rng.normal(size=1)
    F, G, Hy = augmented_jacobians(model, y, u, w)
    Fd, Gd, Hd = fd_jacobians(model, y, u, w)
    np.testing.assert_allclose(F, Fd, atol=1e-8)
    np.testing.assert_allclose(G, Gd, atol=1e-8)
    np.testing.assert_allclose(Hy, Hd, atol=1e-8)


def test_scalar_jacobians_are_eq35_corrected():
    """Eq. 35 with the third row of Φ read [0 0 1] (docs/methods.md §6)."""
    model = scalar()[0]
    x, a, h = 0.7, 0.85, 0.45
    F, G, Hy = augmented_jacobians(model, np.array([x, a, h]), np.array([1.0]),
                                   np.array([0.2]))
    np.testing.assert_array_equal(F, [[a, x, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(G, [[1], [0], [0]])
    np.testing.assert_array_equal(Hy, [[h, 0, x]])


def test_trajectory_linearization_matches_pointwise_jacobians():
    """The vectorized Φ(k), H(k) the fit uses equal augmented_jacobians at each sample."""
    model = model_from_dict(ct_doc())
    man = ct_maneuvers(model, [1], N=12)[0]
    problem = Problem(model, Dataset.of([man]))
    obj = AUG.AugmentedObjective(problem, get_method("augmented-smoother").parse_options({}))
    theta = model.theta0
    rng = np.random.default_rng(0)
    x, w = rng.normal(size=(12, 2)), rng.normal(size=(11, 1))
    system, jac = model.system(theta, jacobians=True)
    lin = obj._linearize(system, jac, theta, 0, x, w)
    for k in (0, 5, 10):
        F, G, Hy = augmented_jacobians(model, np.concatenate([x[k], theta]), man.u[k], w[k])
        np.testing.assert_allclose(lin["Phis"][k], F, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lin["Gw"], G, rtol=1e-12)
        np.testing.assert_allclose(lin["Hs"][k], Hy, rtol=1e-12, atol=1e-14)


# -- same θ as smoothing identification ----------------------------------------------------

@pytest.mark.parametrize("variant", ["correct-q", "wrong-q"])
@pytest.mark.parametrize("prior", [False, True])
def test_scalar_same_theta_as_smoothing_id(variant, prior):
    model, ds = scalar(variant, prior)
    ref, _ = fit("smoothing-id", model, ds, crb="hessian", **TIGHT)
    for start in ("smoothed", "open-loop"):
        aug, _ = fit("augmented-smoother", model, ds, start=start, **TIGHT)
        assert_same_theta(aug, ref)
        assert aug.cost == pytest.approx(ref.cost, rel=1e-10)


@pytest.mark.parametrize("covariance,prior", [([[0.1, 0.0], [0.0, 0.1]], False),
                                              ("diffuse", True), ("diffuse", False)])
def test_continuous_same_theta_as_smoothing_id(covariance, prior):
    model = model_from_dict(ct_doc(covariance, prior))
    ds = Dataset.of(ct_maneuvers(model, [1]))
    ref, _ = fit("smoothing-id", model, ds, crb="hessian", **TIGHT)
    aug, _ = fit("augmented-smoother", model, ds, **TIGHT)
    assert_same_theta(aug, ref)
    # the smoothed x̂_0 at θ̂: smoothing-id's initial state
    np.testing.assert_allclose(aug.initial_states[0], ref.initial_states[0], atol=1e-5)


def test_two_maneuvers_same_theta_as_smoothing_id():
    """Exact combination at k = 0 (Schur complement per maneuver), weights α_j."""
    sc = find_scenario("scalar-doublet")
    model = sc.model("correct-q")
    ds = Dataset.of([sc.simulate(1).maneuvers[0], sc.simulate(2).maneuvers[0]], [1.0, 0.5])
    ref, _ = fit("smoothing-id", model, ds, crb="hessian", **TIGHT)
    aug, problem = fit("augmented-smoother", model, ds, **TIGHT)
    assert_same_theta(aug, ref)
    # the first evaluation, measured: per maneuver the smoothed start, its propagation and
    # one augmented pass
    assert aug.gradient_passes == 3 * 2
    assert problem.passes["augmented_smoother"] == 2 * (aug.iterations + 1)
    # diffuse x_0 per maneuver, continuous time
    model = model_from_dict(ct_doc())
    ds = Dataset.of(ct_maneuvers(model, [1, 2]), [1.0, 0.5])
    ref, _ = fit("smoothing-id", model, ds, crb="hessian", **TIGHT)
    aug, _ = fit("augmented-smoother", model, ds, **TIGHT)
    assert_same_theta(aug, ref)
    for xa, xr in zip(aug.initial_states, ref.initial_states):
        np.testing.assert_allclose(xa, xr, atol=1e-5)


# -- CRB, iterations, trace --------------------------------------------------------------

@pytest.mark.parametrize("variant", ["correct-q", "wrong-q"])
def test_crb_within_5_percent_of_hessian_bound(variant):
    model, ds = scalar(variant)
    ref, _ = fit("smoothing-id", model, ds, crb="hessian", **TIGHT)
    aug, _ = fit("augmented-smoother", model, ds, **TIGHT)
    np.testing.assert_allclose(aug.crb, ref.crb, rtol=0.05)


def test_scalar_iterations_paper_rule(capsys):
    model, ds = scalar()
    aug, problem = fit("augmented-smoother", model, ds, stop="paper")
    with capsys.disabled():
        print(f"\naugmented-smoother, scalar-doublet seed 1 correct-q: {aug.iterations} "
              f"iterations (paper: 4), θ = {aug.estimates}, CRB = {aug.crb}")
    assert aug.converged and aug.message.startswith("J unchanged in four significant digits")
    assert 1 <= aug.iterations <= 10
    assert len(aug.trace) == aug.iterations + 1
    assert aug.trace[0].iteration == 0
    np.testing.assert_array_equal(aug.trace[0].theta, model.theta0)
    np.testing.assert_array_equal(aug.trace[-1].theta, aug.estimates)
    assert problem.passes["augmented_smoother"] == aug.iterations + 1
    assert aug.gradient_passes == 3          # smoothed start, propagation, augmented pass
    assert np.all(np.isfinite(aug.estimates)) and np.all(np.isfinite(aug.crb))


def test_trace_cost_is_the_concentrated_cost():
    """J*(θ_i) from the augmented pass equals smoothing-id's J*(θ_i); the first gradient
    (smoothed start) is smoothing-id's exact gradient (paper eq. 7)."""
    model, ds = scalar("wrong-q")
    aug, _ = fit("augmented-smoother", model, ds)
    problem = Problem(model, ds)
    for it in aug.trace:
        J, _ = SID.cost_and_gradient(problem, it.theta)
        assert it.cost == pytest.approx(J, rel=1e-10)
    _, g0 = SID.cost_and_gradient(problem, model.theta0)
    np.testing.assert_allclose(aug.trace[0].gradient, g0, rtol=1e-9)
    assert aug.cost == pytest.approx(SID.cost_and_gradient(problem, aug.estimates)[0],
                                     rel=1e-12)


# -- evaluate and pass counting ----------------------------------------------------------

@pytest.mark.parametrize("nman", [1, 2])
def test_evaluate_one_augmented_pass_per_maneuver(nman):
    model = model_from_dict(ct_doc([[0.1, 0.0], [0.0, 0.1]]))
    ds = Dataset.of(ct_maneuvers(model, list(range(1, nman + 1))))
    method = get_method("augmented-smoother")
    problem = Problem(model, ds)
    opts = method.parse_options({})
    J, g = method.evaluate(problem, model.theta0, opts)
    assert problem.passes["augmented_smoother"] == nman
    assert problem.passes["smoother"] == 0
    J2, _ = method.evaluate(problem, model.theta0, opts)
    assert problem.passes["augmented_smoother"] == 2 * nman
    # J is the exact concentrated cost; g is gradient-like (a descent direction)
    Jref, gref = SID.cost_and_gradient(Problem(model, ds), model.theta0)
    assert J == pytest.approx(Jref, rel=1e-10) and J2 == J
    assert g.shape == (model.p,) and float(g @ gref) > 0


def test_step_control_backs_off_on_linalg_error(monkeypatch):
    """A trial trajectory that cannot be computed counts as a rise: the driver halves α."""
    from idbench.driver import gauss_newton
    model, ds = scalar()
    method = get_method("augmented-smoother")
    obj = method.objective(Problem(model, ds), method.parse_options({}))
    start = obj.evaluate(obj.start())
    theta_hat = start.data[1].theta_hat
    propagate = obj.propagate
    calls = []

    def failing(theta, x0s, ws):
        calls.append(theta)
        if len(calls) == 2:   # calls[0]: the start trajectory, calls[1]: the first trial
            raise np.linalg.LinAlgError("singular at the trial point")
        return propagate(theta, x0s, ws)

    monkeypatch.setattr(obj, "propagate", failing)
    run = gauss_newton(obj, 1, None)
    assert run.iterations == 1 and run.point.merit <= start.merit
    np.testing.assert_allclose(calls[2], model.theta0 + 0.5 * (theta_hat - model.theta0))


# -- command line ------------------------------------------------------------------------

def test_cli_identify_end_to_end(tmp_path, capsys):
    assert cli.main(["simulate", "scalar-doublet", "--output", str(tmp_path)]) == 0
    out = tmp_path / "result.json"
    rc = cli.main(["identify", str(tmp_path / "model.toml"), str(tmp_path / "doublet.csv"),
                   "--method", "augmented-smoother", "--output", str(out)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    assert doc["method"] == "augmented-smoother" and doc["converged"] is True
    assert doc["passes"]["augmented_smoother"] == doc["iterations"] + 1
    # the same J* as smoothing-id (docs/methods.md §4): both must land on the same θ within a small
    # fraction of the CRB (the paper's four-digit rule stops both a little early)
    si_out = tmp_path / "si.json"
    assert cli.main(["identify", str(tmp_path / "model.toml"), str(tmp_path / "doublet.csv"),
                     "--method", "smoothing-id", "--output", str(si_out)]) == 0
    si = json.loads(si_out.read_text())["parameters"]
    for name, par in doc["parameters"].items():
        assert abs(par["estimate"] - si[name]["estimate"]) < 0.05 * par["crb"], name


def test_active_bound_gives_the_constrained_minimum():
    """With a ≤ 0.88 (below the free optimum) θ̂ is (0.88, argmin_h J*(0.88, h)); the 1-D
    reference minimizes smoothing-id's J* (docs/methods.md §2) by Brent's method."""
    from scipy.optimize import minimize_scalar
    model, ds = scalar()
    model = replace(model, parameters=(replace(model.parameters[0], upper=0.88),
                                       model.parameters[1]))
    problem = Problem(model, ds)
    ref = minimize_scalar(lambda h: SID.cost_and_gradient(problem, np.array([0.88, h]))[0],
                          bracket=(0.4, 0.6), tol=1e-10)
    aug, _ = fit("augmented-smoother", model, ds, **TIGHT)
    assert aug.converged, aug.message
    assert aug.estimates[0] == 0.88
    assert aug.estimates[1] == pytest.approx(ref.x, abs=1e-6)
    assert aug.cost == pytest.approx(ref.fun, rel=1e-10)
