"""filter-error-ml with innovation_covariance=estimated on a model whose Q and R are all
free noise parameters: the estimated R̄ absorbs their common scale (only Q/R is
identifiable), refused before the fit (docs/methods.md §3) — exit 2, one line naming the
model file and ``noise``, nothing written; InputError from Python.
"""
from pathlib import Path

import numpy as np
import pytest

from idbench.cli import main
from idbench.data import Dataset, read_csv
from idbench.errors import InputError
from idbench.filter_ml import Setup, filter_pass, settings
from idbench.method import get_method
from idbench.model import load_model
from idbench.problem import Problem
from test_hardening import bad

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "scalar"


# -- estimated innovation covariance with Q and R all free -------------------------------------

def _model(tmp_path, Q="0.01", R="0.1", extra="", name="model.toml"):
    """examples/scalar/model.toml with Q, R replaced (numbers or parameter names) and
    parameter lines added."""
    text = (EXAMPLE / "model.toml").read_text()
    assert "Q = [[0.01]]" in text and "R = [[0.1]]" in text
    text = text.replace("Q = [[0.01]]", f"Q = [[{Q}]]").replace("R = [[0.1]]", f"R = [[{R}]]")
    path = tmp_path / name
    path.write_text(text + extra)
    return path


QR = dict(Q='"q"', R='"r"', extra="q = { initial = 0.05 }\nr = { initial = 0.3 }\n")


@pytest.mark.parametrize("steady, q", [("true", '"q"'), ("false", '"q"'), ("true", '"2*q"')])
def test_estimated_innovation_covariance_with_q_and_r_free_is_refused(capsys, tmp_path,
                                                                        steady, q):
    model = _model(tmp_path, **dict(QR, Q=q))
    out = tmp_path / "fit.json"
    line = bad(capsys, ["identify", model, EXAMPLE / "doublet.csv", "--method",
                        "filter-error-ml", "--option", "innovation_covariance=estimated",
                        "--option", f"steady_state={steady}", "--output", out],
               ": noise: ", watch=[out], source=model)
    assert "only the ratio of Q to R is identifiable" in line, line
    assert "(q, r)" in line and "innovation_covariance=riccati" in line, line


def _cost(problem, steady, theta):
    st = settings(dict(steady_state=steady, innovation_covariance="estimated"))
    return filter_pass(problem, Setup(problem, st), np.asarray(theta, float)).cost


@pytest.mark.parametrize("steady, P0", [(True, "[[0.0]]"), (False, "[[0.0]]"),
                                        (False, "[[0.5]]")])
def test_refused_exactly_when_a_common_scale_leaves_the_cost_unchanged(tmp_path, steady, P0):
    """The rule against the cost itself: J(θ, R̄(θ)) at (q, r) and at (cq, cr) from the
    filter (no objective built). Steady, or time varying from P_0 = 0: the same cost and
    an InputError; a proper P_0 breaks the invariance (its transient) and the fit runs."""
    path = _model(tmp_path, **QR)
    path.write_text(path.read_text().replace("covariance = [[0.0]]", f"covariance = {P0}"))
    model = load_model(path)
    data = Dataset.of([read_csv(EXAMPLE / "doublet.csv", model)])
    problem = Problem(model, data)
    theta = np.array([0.8, 0.4, 0.05, 0.3])
    costs = [_cost(problem, steady, theta * [1, 1, c, c]) for c in (1.0, 7.0, 0.01)]
    invariant = np.ptp(costs) <= 1e-12 * abs(costs[0])
    assert invariant == (P0 == "[[0.0]]"), costs
    method = get_method("filter-error-ml")
    opts = method.parse_options({"innovation_covariance": "estimated",
                                 "steady_state": str(steady).lower()})
    if invariant:
        with pytest.raises(InputError, match="only the ratio of Q to R"):
            method.objective(problem, opts)
    else:
        method.objective(problem, opts)          # not refused


@pytest.mark.parametrize("kind", ["r-only", "q-fixed-by-a-prior", "q-in-matrices"])
def test_estimated_innovation_covariance_with_a_fixed_scale_runs(capsys, tmp_path, kind):
    """Q a number (only R estimated), a prior on q, or q also in Γw (ΓwQΓwᵀ = q³, so
    (q, r) → (cq, cr) is no common scale): the scale is fixed, the fit runs."""
    model = {
        "r-only": lambda: _model(tmp_path, R='"r"', extra="r = { initial = 0.3 }\n"),
        "q-fixed-by-a-prior": lambda: _model(
            tmp_path, Q='"q"', R='"r"', extra="q = { initial = 0.05, prior_mean = 0.01, "
            "prior_std = 0.005 }\nr = { initial = 0.3 }\n"),
        "q-in-matrices": lambda: _model(tmp_path, **QR),
    }[kind]()
    if kind == "q-in-matrices":
        text = model.read_text()
        assert "Gamma_w = [[1.0]]" in text
        model.write_text(text.replace("Gamma_w = [[1.0]]", 'Gamma_w = [["q"]]'))
    out = tmp_path / "fit.json"
    code = main(["identify", str(model), str(EXAMPLE / "doublet.csv"), "--method",
                 "filter-error-ml", "--option", "innovation_covariance=estimated",
                 "--output", str(out)])
    assert code == 0, capsys.readouterr().err
    assert out.exists()
