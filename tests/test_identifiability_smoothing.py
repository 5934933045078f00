"""smoothing-id on a model whose data inform two parameters only together (H = h·g).

J* depends on h and g only through c = h·g, so no CRB of h or g alone exists. The exact
Hessian of J* off the exact optimum is regular along the flat direction v = (0, h, −g)
(its gradient term: vᵀ∇²J*v = 2·v_h·v_g·∂J*/∂c), so by itself it gave h and g finite CRBs
of several hundred; the variable-projection Gauss–Newton matrix J_redᵀJ_red is singular
there (J_red v = 0), and decides (SmoothingObjective.identifiability, driver.informed).
The oracle for a's CRB is an independent fit: the same model with c = h·g as one parameter,
where a's CRB is the ordinary one."""
import json
from pathlib import Path

import numpy as np
import pytest

from idbench import api
from idbench.cli import main

ROOT = Path(__file__).resolve().parents[1] / "examples" / "scalar"
DATA = ROOT / "doublet.csv"


def scalar_model(tmp_path, name, output, parameters):
    text = (ROOT / "model.toml").read_text().replace('H = [["h"]]', f'H = [["{output}"]]')
    text = text.replace("h = { initial = 0.3, true = 0.5 }", parameters)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def hg_and_c(tmp_path):
    """The model files: H = h·g, and the same with c = h·g as one parameter (the oracle)."""
    hg = scalar_model(tmp_path, "hg", "h*g", "h = { initial = 0.5 }\ng = { initial = 0.6 }")
    c = scalar_model(tmp_path, "c", "c", "c = { initial = 0.3 }")
    return hg, c


@pytest.fixture
def models(tmp_path):
    return hg_and_c(tmp_path)


@pytest.mark.parametrize("optimizer", ["newton", "bfgs"])
def test_smoothing_id_gives_no_crb_to_parameters_informed_only_together(models, capsys,
                                                                         optimizer):
    """Default options (crb=hessian), both optimizers: h and g get crb null and are named
    in the message, the fit stays converged, and a keeps the CRB it has when the data's
    combination c = h·g is one parameter (the marginal over c, not a's CRB with h and g
    held fixed, 12 % smaller here)."""
    hg, c = models
    args = ["identify", str(hg), str(DATA), "--method", "smoothing-id"]
    assert main(args + ["--option", f"optimizer={optimizer}"]) == 0
    doc = json.loads(capsys.readouterr().out)
    crb = {k: v["crb"] for k, v in doc["parameters"].items()}
    assert crb["h"] is None and crb["g"] is None, crb
    assert "no information on h, g alone" in doc["message"] and doc["converged"], doc
    ref = api.identify(c, DATA, method="smoothing-id", optimizer=optimizer)
    assert ref.converged
    # the two fits stop at points ≤ 1e-3 CRB apart: a's CRB agrees to that order
    assert crb["a"] == pytest.approx(float(ref.crb[0]), rel=1e-4)
    est = doc["parameters"]
    assert est["h"]["estimate"] * est["g"]["estimate"] == pytest.approx(
        float(ref.estimates[1]), abs=1e-2 * float(ref.crb[1]))


def test_the_gauss_newton_matrix_sees_the_flat_direction_the_hessian_does_not(models):
    """At smoothing-id's answer: J_redᵀJ_red v = 0 along v = (0, h, −g) to rounding, while
    the exact Hessian there is regular enough along v (its unit-diagonal eigenvalue ratio
    1e-9, above NULL_DIRECTION) that by itself it informs h and g — the reason the Hessian
    cannot decide.
    Newton's answer takes the Gauss–Newton columns from its last sweep: no pass beyond
    the iterations' (no *_hessian pass)."""
    from idbench.driver import Point, informed
    from idbench.methods.smoothing_id import SmoothingObjective
    from idbench.problem import Problem
    from idbench.tangent import problem_hessian
    hg, _ = models
    res = api.identify(hg, DATA, method="smoothing-id")
    assert not any(k.endswith("_hessian") for k in res.passes), res.passes
    model = api.load_model(hg)
    problem = Problem(model, api.load_data(model, [DATA]))
    theta = np.asarray(res.estimates)
    v = np.array([0.0, theta[1], -theta[2]]) / np.hypot(theta[1], theta[2])
    obj = SmoothingObjective(problem, {"steady_state": False})
    GN = obj.identifiability(Point(theta, res.cost))      # no sweep kept: one more pass
    assert problem.passes["tangent"] == 1
    H = problem_hessian(problem, theta).hessian
    assert np.linalg.norm(GN @ v) < 1e-10 * np.linalg.norm(GN)
    assert informed(H).all()
    assert list(informed(GN)) == [True, False, False]
    assert list(informed(H, GN)) == [True, False, False]
