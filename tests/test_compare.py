"""idbench compare: methods side by side on the user's own data (idbench/comparison.py)."""
import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import idbench
from idbench.cli import main

sys.path.insert(0, str(Path(__file__).parent))
from oracles import dense_loglik  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCALAR = ROOT / "examples" / "scalar"
NOISE = ROOT / "examples" / "noise-delay"


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_compare_scalar_nll_is_the_dense_likelihood_at_each_estimate(tmp_path, capsys):
    """compare.csv's nll of every method equals the joint Gaussian likelihood of the
    measurements at that method's estimates (tests/oracles.py, a dense N × N covariance);
    the two methods that maximize it (smoothing-ml, exact filter-error-ml) agree on the
    optimum, the paper's J* minimizer (smoothing-id) does not, and says so by a positive
    ΔNLL."""
    out = tmp_path / "cmp"
    code, text, _ = run(["compare", str(SCALAR / "model.toml"), str(SCALAR / "doublet.csv"),
                         "--methods", "smoothing-id,smoothing-ml,filter-error-ml,"
                         "smoothing-id/bfgs", "--option", "smoothing-id/bfgs:optimizer=bfgs",
                         "--repeats", "1", "--output", str(out)], capsys)
    assert code == 0 and text.startswith(f"wrote {out}")
    with open(out / "compare.csv") as fh:
        rows = {r["label"]: r for r in csv.DictReader(fh)}
    assert list(rows) == ["smoothing-id", "smoothing-ml", "filter-error-ml",
                          "smoothing-id/bfgs"]
    with open(out / "compare_parameters.csv") as fh:
        est = {}
        for r in csv.DictReader(fh):
            est.setdefault(r["label"], {})[r["parameter"]] = float(r["estimate"])
    model = idbench.load_model(SCALAR / "model.toml")
    man = idbench.load_data(model, [SCALAR / "doublet.csv"]).maneuvers[0]
    z = np.where(man.mask, man.z, np.nan)
    for label, r in rows.items():
        theta = np.array([est[label][n] for n in model.names])
        oracle = dense_loglik(model.system(theta), man.u, z, model.x0, model.P0)
        assert float(r["nll"]) == pytest.approx(oracle, rel=1e-9, abs=1e-9), label
        assert r["converged"] == "True" and float(r["cpu_s"]) > 0
    assert abs(float(rows["filter-error-ml"]["delta_nll"])) < 1e-7
    assert float(rows["filter-error-ml"]["shift_crb"]) < 1e-3
    assert float(rows["smoothing-id"]["delta_nll"]) > 1e-4      # J*'s minimizer is not ML's
    doc = json.loads((out / "compare.json").read_text())
    assert doc["reference"] in ("smoothing-ml", "filter-error-ml")
    md = (out / "compare.md").read_text()
    assert "| smoothing-id/bfgs | yes |" in md and "± " in md


def test_compare_refused_method_gets_a_row_and_validation_fit(tmp_path, capsys):
    """A method that refuses the model (smoothing-id with noise parameters; the exact
    filter with a diffuse P0) is a row that says why; the others run; --validate adds the
    fit % of each fitted model on other data, the mean of what `idbench validate` reports
    per output for the same estimates."""
    code, text, _ = run(["compare", str(NOISE / "model.toml"),
                         str(NOISE / "data" / "id_3211.csv"), "--methods",
                         "smoothing-id,smoothing-ml,filter-error-ml", "--option",
                         "smoothing-ml:max_iter=200", "--repeats", "0", "--validate",
                         str(NOISE / "data" / "val_sweep.csv")], capsys)
    assert code == 0
    lines = {ln.split(" | ")[0].strip("| "): ln for ln in text.splitlines()
             if ln.startswith("| ")}
    assert "| refused |" in lines["smoothing-id"] and "| refused |" in lines["filter-error-ml"]
    assert "smoothing-id: refused: " in text and "parameters.q" in text
    doc = idbench.compare(NOISE / "model.toml", [NOISE / "data" / "id_3211.csv"],
                          ["smoothing-ml"], options={"smoothing-ml": {"max_iter": 200}},
                          repeats=0, validate=[NOISE / "data" / "val_sweep.csv"])
    row = doc["methods"][0]
    theta = [doc["parameters"][n]["smoothing-ml"]["estimate"] for n in doc["parameters"]]
    model = idbench.load_model(NOISE / "model.toml")
    from idbench.validate import validation
    val, _ = validation(model, theta, idbench.load_data(model, [NOISE / "data" / "val_sweep.csv"]))
    fits = [o["fit_prediction"] for o in val["maneuvers"][0]["outputs"].values()]
    assert row["fit_prediction"] == pytest.approx(np.mean(fits), rel=1e-12)
    assert row["converged"] and f"{row['fit_prediction']:.1f}" in lines["smoothing-ml"]


@pytest.mark.parametrize("argv, field", [
    (["--methods", "smoothing-id,nosuch"], "--method"),
    (["--methods", "smoothing-id,smoothing-id"], "--methods"),
    (["--option", "smoothing-ml:max_iter=3"], "--option"),         # not in --methods
    (["--option", "max_iter=3"], "--option"),                      # no LABEL:
    (["--option", "smoothing-id:nosuch=1"], "nosuch"),
    (["--repeats", "-1"], "--repeats"),
])
def test_compare_bad_options_are_one_line_and_write_nothing(tmp_path, capsys, argv, field):
    out = tmp_path / "out"
    code, text, err = run(["compare", str(SCALAR / "model.toml"), str(SCALAR / "doublet.csv"),
                           "--methods", "smoothing-id", *argv, "--output", str(out)]
                          if "--methods" not in argv else
                          ["compare", str(SCALAR / "model.toml"), str(SCALAR / "doublet.csv"),
                           *argv, "--output", str(out)], capsys)
    assert code == 2 and text == ""
    assert len(err.strip().splitlines()) == 1 and field in err, err
    assert not out.exists()


def test_compare_every_method_refused_is_an_input_error(tmp_path, capsys):
    code, text, err = run(["compare", str(NOISE / "model.toml"),
                           str(NOISE / "data" / "id_3211.csv"), "--methods", "smoothing-id",
                           "--output", str(tmp_path / "out")], capsys)
    assert code == 2 and "parameters.q" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
