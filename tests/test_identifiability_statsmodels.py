"""statsmodels-ml on a model whose data inform two parameters only together (H = h·g).

Its central-difference Hessian is not singular along the flat direction v = (0, h, −g)
(unit-diagonal eigenvalue ratio 3e-8: truncation and rounding of the differences, J's
gradient term), so by itself it gave h and g CRBs of about 70; the outer product of the
per-sample scores at the same steps is singular there sample by sample and decides
(StatsmodelsObjective.information, driver.informed). The oracle for a's CRB: the same
method on the model with c = h·g as one parameter."""
import json

import numpy as np
import pytest

from idbench import api
from idbench.cli import main

pytest.importorskip("statsmodels")

from test_identifiability_smoothing import DATA, hg_and_c  # noqa: E402


@pytest.fixture
def models(tmp_path):
    return hg_and_c(tmp_path)


def test_statsmodels_ml_gives_no_crb_to_parameters_informed_only_together(models, capsys):
    hg, c = models
    assert main(["identify", str(hg), str(DATA), "--method", "statsmodels-ml"]) == 0
    doc = json.loads(capsys.readouterr().out)
    crb = {k: v["crb"] for k, v in doc["parameters"].items()}
    assert crb["h"] is None and crb["g"] is None, crb
    assert "no information on h, g alone" in doc["message"] and doc["converged"], doc
    ref = api.identify(c, DATA, method="statsmodels-ml")
    assert ref.converged
    assert crb["a"] == pytest.approx(float(ref.crb[0]), rel=1e-4)


def test_the_score_products_see_the_flat_direction_the_difference_hessian_does_not(models):
    """At the answer: the information of the per-sample scores is singular along
    v = (0, h, −g) to rounding while the difference Hessian informs h and g by itself;
    on the identifiable model (c alone) the information informs every parameter."""
    from idbench.driver import informed
    from idbench.methods.statsmodels_ml import StatsmodelsObjective, differences
    from idbench.problem import Problem
    hg, c = models
    for path, expect in ((hg, [True, False, False]), (c, [True, True])):
        res = api.identify(path, DATA, method="statsmodels-ml")
        model = api.load_model(path)
        obj = StatsmodelsObjective(Problem(model, api.load_data(model, [DATA])), {})
        theta = np.asarray(res.estimates)
        _, H, steps = differences(obj.cost, theta)
        info = obj.information(theta, steps)
        assert informed(H).all()
        assert list(informed(H, info)) == expect
        if len(expect) == 3:
            v = np.array([0.0, theta[1], -theta[2]]) / np.hypot(theta[1], theta[2])
            assert np.linalg.norm(info @ v) < 1e-8 * np.linalg.norm(info)
