"""The Gauss–Newton / Newton driver on a quadratic whose answer is known in closed form:
J(θ) = ½(θ − θ*)ᵀA(θ − θ*), minimum θ*, Hessian A, CRB sqrt(diag A⁻¹)."""
from collections import Counter
from types import SimpleNamespace
from pathlib import Path

import numpy as np
import pytest

from idbench.driver import OPTIMAL_STEP, Objective, Point, gauss_newton

A = np.array([[4.0, 1.0], [1.0, 3.0]])
STAR = np.array([1.0, -2.0])


class Quadratic(Objective):
    """Steps with a curvature ``scale`` × A (a poor Newton matrix for scale ≠ 1: the
    in-loop test measures the step in its units), judged by the exact A."""
    curvature = "hessian"

    def __init__(self, scale, final_steps):
        model = SimpleNamespace(theta0=np.zeros(2), names=("a", "b"), p=2)
        problem = SimpleNamespace(model=model, passes=Counter(),
                                  bounds=lambda: (np.full(2, -np.inf), np.full(2, np.inf)))
        super().__init__(problem, {})
        self.scale, self.final_steps = scale, final_steps

    def trial(self, x):
        d = np.asarray(x.x if isinstance(x, Point) else x, float) - STAR
        return Point(d + STAR, 0.5 * float(d @ A @ d))

    def evaluate(self, x, curvature=True):
        pt = self.trial(x)
        return Point(pt.x, pt.cost, A @ (pt.x - STAR), self.scale * A)

    def final_curvature(self, point):
        return A


def test_a_stop_the_exact_curvature_disputes_takes_one_more_step_with_it():
    """With steps 1e-8 × a Newton step, the in-loop test (in the poor matrix's units) says
    optimal after one iteration while the exact Hessian says the answer is far away: the
    driver steps once with the exact Hessian (reaching θ* exactly) and then stops."""
    run = gauss_newton(Quadratic(1e8, final_steps=True), 20, None, stop="optimal")
    assert run.converged, run.message
    np.testing.assert_allclose(run.x, STAR, rtol=0, atol=1e-12)
    assert run.iterations == 2
    np.testing.assert_allclose(run.crb, np.sqrt(np.diag(np.linalg.inv(A))), rtol=1e-12)
    assert run.optimality <= OPTIMAL_STEP


def test_without_final_steps_the_judge_still_says_not_optimal():
    """An objective whose final curvature is not a Newton matrix of the cost (output-error's
    rescaled information) does not step with it: the verdict is honest, not converged."""
    run = gauss_newton(Quadratic(1e8, final_steps=False), 20, None, stop="optimal")
    assert not run.converged
    assert "not optimal" in run.message
    assert run.optimality > 1.0


def test_parameters_identifiable_only_together_get_a_null_crb(tmp_path, capsys):
    """H = h·g: the data inform the product, neither factor (the likelihood is constant
    along h·g = const). The information (eq. 14) is singular there in exact arithmetic;
    its CRBs for h and g would be rounding errors: null, named in the message, while a
    keeps its CRB and the fit its verdict (driver.informed, NULL_DIRECTION)."""
    import json

    from idbench.cli import main
    root = Path(__file__).resolve().parents[1] / "examples" / "scalar"
    text = (root / "model.toml").read_text().replace('H = [["h"]]', 'H = [["h*g"]]')
    text = text.replace("h = { initial = 0.3, true = 0.5 }", "h = { initial = 0.5 }\n"
                        "g = { initial = 0.6 }")
    model = tmp_path / "hg.toml"
    model.write_text(text)
    # the oracle for a's CRB: the same model with the combination c = h·g as one parameter
    c_model = tmp_path / "c.toml"
    c_model.write_text(text.replace('H = [["h*g"]]', 'H = [["c"]]').replace(
        "h = { initial = 0.5 }\ng = { initial = 0.6 }", "c = { initial = 0.3 }"))
    for method in ("smoothing-ml", "filter-error-ml"):
        assert main(["identify", str(model), str(root / "doublet.csv"), "--method",
                     method]) == 0
        doc = json.loads(capsys.readouterr().out)
        crb = {k: v["crb"] for k, v in doc["parameters"].items()}
        assert crb["h"] is None and crb["g"] is None and crb["a"] > 0, (method, crb)
        assert "no information on h, g alone" in doc["message"] and doc["converged"]
        assert main(["identify", str(c_model), str(root / "doublet.csv"), "--method",
                     method]) == 0
        ref = json.loads(capsys.readouterr().out)["parameters"]["a"]["crb"]
        # a's CRB is the marginal over c (C's inverse on the informed directions), not
        # the 12 % smaller 1/sqrt(C_aa) with h and g held fixed
        assert crb["a"] == pytest.approx(ref, rel=1e-5), (method, crb["a"], ref)


def test_parameters_informed_only_together_leave_the_others_their_marginal_crb():
    """C = JᵀJ, J = [[1, 0.6, 0.5], [0, 0.6, 0.5]]: the data inform a and c = 0.6h + 0.5g,
    not h or g alone. In (a, c) the information is [[1, 1], [1, 2]], whose inverse gives
    a the variance 2 (by hand) — the CRB sqrt(2), correlated with c; a's row of C alone,
    1/sqrt(C_aa) = 1, would be its CRB with c known."""
    from idbench.driver import covariance, optimality
    J = np.array([[1.0, 0.6, 0.5], [0.0, 0.6, 0.5]])
    C = J.T @ J
    crb, opt, pd = optimality(C, np.zeros(3))
    assert pd and opt == 0.0 and np.isinf(crb[1]) and np.isinf(crb[2])
    assert crb[0] == pytest.approx(np.sqrt(2.0), rel=1e-12)
    cov = covariance(C)
    assert cov[0, 0] == pytest.approx(2.0, rel=1e-12) and np.isnan(cov[1:]).all()


def test_an_identifiability_matrix_decides_where_the_curvature_is_regular():
    """An exact Hessian off the exact optimum: C = JᵀJ + E (J as above, E = 1e-7·diag(0, 1,
    1), a gradient term) is regular, its unit-diagonal eigenvalue ratio 1e-7 above
    NULL_DIRECTION: by itself it informs h and g. With the Gauss–Newton matrix JᵀJ as the
    identifiability matrix, h and g get no CRB and are named, and a the CRB sqrt(2) of
    the previous test (to O(1e-7))."""
    from idbench.driver import informed, verdict
    J = np.array([[1.0, 0.6, 0.5], [0.0, 0.6, 0.5]])
    GN = J.T @ J
    C = GN + 1e-7 * np.diag([0.0, 1.0, 1.0])
    assert informed(C).all()
    crb, opt, ok, said = verdict(C, np.zeros(3), ("a", "h", "g"), "Hessian", ident=GN)
    assert ok and np.isinf(crb[1]) and np.isinf(crb[2]), said
    assert crb[0] == pytest.approx(np.sqrt(2.0), rel=1e-6)
    assert "no information on h, g alone" in said
    # a step along the informed combination c still counts (in c's own CRB)
    assert verdict(C, J.T @ np.array([0.0, 0.5]), ("a", "h", "g"), "Hessian",
                   ident=GN)[1] > 0.1


def test_a_combination_informed_only_together_must_still_be_at_its_optimum():
    """C = JᵀJ with J = [[1, 0, 0], [0, 0.6, 0.5]] (parameters a, h, g; the data inform a
    and 0.6h + 0.5g, not h or g alone): a gradient along the informed combination is a
    remaining Newton step in that combination's own CRB — not optimal, though h and g have
    no CRB of their own — and a zero one is optimal."""
    from idbench.driver import optimality
    J = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.5]])
    C = J.T @ J
    crb, opt, pd = optimality(C, J.T @ np.array([0.0, 0.5]))
    assert pd and np.isinf(crb[1]) and np.isinf(crb[2]) and crb[0] == 1.0
    # by hand: c = 0.6h + 0.5g has information 1 (its residual's weight) and gradient 0.5
    # (the residual 0.5), so its Newton step is 0.5 in units of its CRB 1
    assert opt == pytest.approx(0.5, rel=1e-12)
    assert optimality(C, np.zeros(3))[1] == 0.0
