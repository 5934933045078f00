"""Smoothing identification on the paper's scalar scenario (§III, docs/methods.md §5)."""
import numpy as np
import pytest

from fisher import scalar_crb
from idbench.method import get_method
from idbench.problem import Problem
from idbench.simulate import find_scenario


def test_exact_fisher_matches_the_values_quoted_from_the_paper_design():
    # docs/methods.md §5: ≈ (0.0099, 0.024) at the truth with q = 0.01,
    # ≈ (0.020, 0.044) with q = 0.1
    np.testing.assert_allclose(scalar_crb(0.9, 0.5, 0.01), [0.0099, 0.024], rtol=0.02)
    np.testing.assert_allclose(scalar_crb(0.9, 0.5, 0.1), [0.020, 0.044], rtol=0.02)


@pytest.mark.parametrize("variant, q", [("correct-q", 0.01), ("wrong-q", 0.1)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_converges_from_paper_start_with_hessian_crb_near_exact_fisher(variant, q, seed):
    sc = find_scenario("scalar-doublet")
    method = get_method("smoothing-id")
    res = method.fit(Problem(sc.model(variant), sc.simulate(seed)),
                     method.parse_options({"crb": "hessian"}))
    assert res.converged, res.message
    assert res.trace[0].theta.tolist() == [0.7, 0.3]
    assert 1 <= res.iterations <= 15
    # 15 %: the CRB of the concentrated cost vs the exact Fisher information (issue 2)
    np.testing.assert_allclose(res.crb, scalar_crb(*res.estimates, q), rtol=0.15)
    # the estimate is within 4 CRB of the truth (a loose sanity bound for one realization)
    assert np.all(np.abs(res.estimates - [0.9, 0.5]) < 4 * res.crb)


def test_trace_costs_decrease_and_gradient_vanishes():
    sc = find_scenario("scalar-doublet")
    method = get_method("smoothing-id")
    res = method.fit(Problem(sc.model("correct-q"), sc.simulate(1)), method.parse_options({}))
    costs = [it.cost for it in res.trace]
    assert all(b < a for a, b in zip(costs, costs[1:]))
    assert np.linalg.norm(res.trace[-1].gradient) < 1e-2 * np.linalg.norm(res.trace[0].gradient)
    assert res.trace[-1].theta == pytest.approx(res.estimates)


def test_an_active_bound_gives_the_constrained_minimum():
    """With a ≤ 0.88 (below the unconstrained â ≈ 0.903) the fit must stop on the bound at
    the minimum over h of the dense-oracle J*(0.88, h) (Brent, independent of the method)."""
    from scipy.optimize import minimize_scalar

    from idbench.model import System, model_from_dict
    from oracles import dense_map
    sc = find_scenario("scalar-doublet")
    doc = dict(sc.doc)
    doc["parameters"] = {"a": {"initial": 0.7, "upper": 0.88}, "h": {"initial": 0.3}}
    model = model_from_dict(doc)
    data = sc.simulate(1)
    man = data.maneuvers[0]
    z = np.where(man.mask, man.z, np.nan)

    def dense(h):
        s = System(np.array([[0.88]]), np.eye(1), np.eye(1), np.array([[h]]), np.zeros((1, 1)),
                   np.array([[0.01]]), np.array([[0.1]]))
        return dense_map(s, man.u, z, np.zeros(1), x0_known=True)[2]

    ref = minimize_scalar(dense, bounds=(0.2, 0.9), method="bounded",
                          options={"xatol": 1e-10})
    method = get_method("smoothing-id")
    res = method.fit(Problem(model, data), method.parse_options({"tol": 1e-12}))
    assert res.converged, res.message
    assert res.estimates[0] == 0.88
    assert res.estimates[1] == pytest.approx(ref.x, abs=1e-5)
    assert res.cost == pytest.approx(ref.fun, rel=1e-9)
