"""idbench validate: fit % of the simulation and of the one-step prediction, whiteness of
the innovations (autocorrelation band, Ljung–Box), cross-correlation with the inputs; the
files it writes; its input errors; and the worked example examples/noise-delay end to end."""
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

import idbench
from idbench.cli import main
from idbench.simulate import find_scenario, simulate_outputs
from idbench.validate import autocorrelation, cross_correlation, ljung_box

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "noise-delay"
DATA = EXAMPLE / "data"
FIT = dict(method="smoothing-ml", max_iter=200, stop="optimal")

FIRST_ORDER = """
name = "first-order"
time = "continuous"
dt = 0.05
states = ["pos"]
inputs = ["u"]
outputs = ["pos_m", "vel_m"]
noises = ["w"]
delay = { u = 3 }

[matrices]
A = [["-a"]]
B = [["b"]]
B_w = [[1.0]]
H = [[1.0], ["g"]]

[noise]
Q = [["q"]]
R = { diag = ["r1", "r2"] }

[data]
offsets = { pos_m = "c1", vel_m = "c2" }

[parameters]
a  = { initial = 1.0 }
b  = { initial = 1.0 }
g  = { initial = 0.1 }
c1 = { initial = 0.0 }
c2 = { initial = 0.0 }
q  = { initial = 1.0, lower = 1e-8 }
r1 = { initial = 0.01, lower = 1e-10 }
r2 = { initial = 0.01, lower = 1e-10 }
"""


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_statistics_match_statsmodels():
    sm = pytest.importorskip("statsmodels.stats.diagnostic")
    from statsmodels.tsa.stattools import acf, ccf
    rng = np.random.default_rng(3)
    x = rng.standard_normal(400) + 0.3 * np.sin(np.arange(400) / 7)
    present = np.ones(400, bool)
    r = autocorrelation(x, present, 20)
    assert np.allclose(r, acf(x, nlags=20, fft=False), atol=1e-12)
    Q, p = ljung_box(r, 400, 20)
    ref = sm.acorr_ljungbox(x, lags=[20])
    assert Q == pytest.approx(float(ref["lb_stat"].iloc[0]), rel=1e-10)
    assert p == pytest.approx(float(ref["lb_pvalue"].iloc[0]), rel=1e-8)
    u = rng.standard_normal(400)
    c = cross_correlation(x, present, u, 10)
    # statsmodels' ccf(x, u)[k] = corr(x_{t+k}, u_t): our lags 0 … 10
    assert np.allclose(c[10:], ccf(x, u, adjusted=False)[:11], atol=1e-12)
    assert cross_correlation(x, present, np.ones(400), 10) is None


def _no_process_noise(tmp_path):
    text = (EXAMPLE / "generate.toml").read_text()
    text = text.replace('noises = ["w"]\n', "").replace("B_w = [[0.0], [1.0]]\n", "")
    text = text.replace('Q = [["q"]]\n', "").replace(
        'q  = { initial = 0.25, true = 0.25, lower = 1e-8 }\n', "")
    path = tmp_path / "oe.toml"
    path.write_text(text)
    return path


def test_fit_percent_of_the_true_model_is_reproduced(tmp_path):
    """No process noise: at the true θ the simulation's error is the measurement noise, so
    fit % = 100·(1 − ‖v‖/‖y − ȳ‖) with the realized v, within what x̂_0 absorbs."""
    path = _no_process_noise(tmp_path)
    sc = find_scenario(path)
    data = sc.simulate()
    truth = sc.truth
    theta = truth.theta_true
    system = truth.system(theta)
    from idbench.validate import validation
    doc, _ = validation(truth, theta, data)
    for man, entry in zip(data.maneuvers, doc["maneuvers"]):
        clean = simulate_outputs(system, man.u, np.zeros(2), None)
        for i, out in enumerate(truth.outputs):
            y = man.z[:, i]
            expected = 100 * (1 - np.linalg.norm(y - clean[:, i]) / np.linalg.norm(y - y.mean()))
            got = entry["outputs"][out]
            assert got["fit_simulation"] == pytest.approx(expected, abs=0.3), out
            assert got["fit_prediction"] == pytest.approx(expected, abs=0.5), out
            assert got["rms_simulation"] == pytest.approx(
                math.sqrt(truth.R[i, i]), rel=0.12)
            assert got["white"] is True
        assert np.allclose(entry["initial_state"], 0.0, atol=0.02)


def test_true_model_is_white_and_wrong_order_is_not(tmp_path):
    true = idbench.identify(EXAMPLE / "model.toml", [DATA / "id_3211.csv"], **FIT)
    (path := tmp_path / "first.toml").write_text(FIRST_ORDER)
    wrong = idbench.identify(path, [DATA / "id_3211.csv"], **FIT)
    for data in ("id_3211.csv", "val_sweep.csv"):
        good = true.validate([DATA / data])["maneuvers"][0]
        bad = wrong.validate([DATA / data])["maneuvers"][0]
        assert good["white"] is True, data
        assert bad["white"] is False, data
        for out in ("pos_m", "vel_m"):
            assert good["outputs"][out]["ljung_box"]["p_value"] >= 0.01
            assert bad["outputs"][out]["ljung_box"]["p_value"] < 1e-6
            assert bad["outputs"][out]["outside_band"] > good["outputs"][out]["outside_band"]
            assert good["outputs"][out]["fit_simulation"] > bad["outputs"][out]["fit_simulation"]
    # predicting with process noise beats simulating
    val = true.validate([DATA / "val_sweep.csv"])["maneuvers"][0]["outputs"]
    assert all(v["fit_prediction"] > v["fit_simulation"] for v in val.values())


def test_wrong_delay_shows_in_the_cross_correlation():
    from dataclasses import replace
    model = idbench.load_model(EXAMPLE / "model.toml")
    fit = idbench.identify(replace(model, delay={"u": 0}), [DATA / "id_3211.csv"], **FIT)
    good = idbench.identify(model, [DATA / "id_3211.csv"], **FIT)
    bad_x = fit.validate()["maneuvers"][0]["outputs"]["vel_m"]["cross_correlation"]["u"]
    good_x = good.validate()["maneuvers"][0]["outputs"]["vel_m"]["cross_correlation"]["u"]
    assert bad_x["max_abs"] > 2 * good_x["max_abs"]
    assert bad_x["lag"] > 0                      # the residual follows the input


def test_validate_writes_json_csv_and_figures(capsys, tmp_path):
    fit = tmp_path / "fit.json"
    code, _, err = run(capsys, "identify", EXAMPLE / "model.toml", DATA / "id_3211.csv",
                       "--method", "smoothing-ml", "--option", "max_iter=200", "--output", fit)
    assert code == 0, err
    code, out, err = run(capsys, "validate", EXAMPLE / "model.toml", fit, DATA / "val_sweep.csv",
                         DATA / "id_3211.csv", "--lags", "15")
    assert code == 0, err
    doc = json.loads(out)
    assert [m["file"] for m in doc["maneuvers"]] == [str(DATA / "val_sweep.csv"),
                                                     str(DATA / "id_3211.csv")]
    assert doc["lags"] == 15 and len(doc["maneuvers"][0]["outputs"]["pos_m"]
                                     ["autocorrelation"]) == 15
    band = doc["maneuvers"][0]["outputs"]["pos_m"]["band"]
    assert band == pytest.approx(2.5758293035489004 / math.sqrt(600))
    target = tmp_path / "val"
    code, out, err = run(capsys, "validate", EXAMPLE / "model.toml", fit, DATA / "val_sweep.csv",
                         "--output", target)
    assert code == 0, err
    assert out == f"wrote {target}: validation.json, validation.csv and 1 figure(s)\n"
    names = sorted(p.name for p in target.iterdir())
    assert names == ["val_sweep.png", "val_sweep_correlation.csv", "val_sweep_signals.csv",
                     "validation.csv", "validation.json"]
    assert (target / "val_sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (target / "validation.csv").read_text().splitlines()
    assert rows[0].startswith("maneuver,file,output,samples,fit_simulation,fit_prediction")
    assert len(rows) == 3
    signals = (target / "val_sweep_signals.csv").read_text().splitlines()
    assert signals[0].split(",")[:4] == ["time", "pos_m", "pos_m_simulated", "pos_m_predicted"]
    assert len(signals) == 601
    saved = json.loads((target / "validation.json").read_text())
    assert saved["maneuvers"][0]["figure"] == "val_sweep.png"


def _bad(capsys, tmp_path, argv, field):
    target = tmp_path / "out"
    code, out, err = run(capsys, *argv, "--output", target)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert field in lines[0], lines[0]
    assert not target.exists()
    return lines[0]


FIT_CASES = [
    ("not-json", "{", ""),
    ("no-parameters", '{"method": "x"}', "parameters"),
    ("missing", '{"parameters": {"a": {"estimate": 0.9}}}', "parameters.h"),
    ("unknown", '{"parameters": {"a": {"estimate": 0.9}, "h": {"estimate": 0.5}, '
                '"k": {"estimate": 1}}}', "parameters.k"),
    ("not-number", '{"parameters": {"a": {"estimate": "big"}, "h": {"estimate": 0.5}}}',
     "parameters.a.estimate"),
    ("null", '{"parameters": {"a": {"estimate": null}, "h": {"estimate": 0.5}}}',
     "parameters.a.estimate"),
]


@pytest.mark.parametrize("name, text, field", FIT_CASES, ids=[c[0] for c in FIT_CASES])
def test_bad_fit_file(capsys, tmp_path, name, text, field):
    scalar = ROOT / "examples" / "scalar"
    fit = tmp_path / "fit.json"
    fit.write_text(text)
    line = _bad(capsys, tmp_path, ["validate", scalar / "model.toml", fit,
                                   scalar / "doublet.csv"], field)
    assert str(fit) in line


def test_validate_input_errors(capsys, tmp_path):
    scalar = ROOT / "examples" / "scalar"
    fit = tmp_path / "fit.json"
    fit.write_text('{"parameters": {"a": {"estimate": 0.9}, "h": {"estimate": 0.5}}}')
    _bad(capsys, tmp_path, ["validate", scalar / "model.toml", tmp_path / "none.json",
                            scalar / "doublet.csv"], "none.json")
    _bad(capsys, tmp_path, ["validate", scalar / "model.toml", fit, tmp_path / "none.csv"],
         "none.csv")
    _bad(capsys, tmp_path, ["validate", scalar / "model.toml", fit, scalar / "doublet.csv",
                            "--lags", "0"], "--lags")
    (tmp_path / "file").write_text("x")
    code, _, err = run(capsys, "validate", scalar / "model.toml", fit, scalar / "doublet.csv",
                       "--output", tmp_path / "file")
    assert code == 2 and "--output" in err and (tmp_path / "file").read_text() == "x"


def test_example_end_to_end(capsys, tmp_path):
    """examples/noise-delay as its README runs it: generate the data (identical to the
    committed CSVs), identify with the noise parameters, validate on the second maneuver
    (the committed fit.json and validation.csv are what these commands give)."""
    ex = tmp_path / "noise-delay"
    shutil.copytree(EXAMPLE, ex, ignore=shutil.ignore_patterns("__pycache__"))
    code, out, err = run(capsys, "simulate", ex / "generate.toml", "--output", ex / "new")
    assert code == 0, err
    for name in ("id_3211.csv", "val_sweep.csv", "model.toml"):
        assert (ex / "new" / name).read_text() == (DATA / name).read_text(), name
    code, out, err = run(capsys, "identify", ex / "model.toml", ex / "new" / "id_3211.csv",
                         "--method", "smoothing-ml", "--option", "max_iter=200",
                         "--option", "stop=optimal", "--output", ex / "fit.json",
                         "--save-model", ex / "fitted.toml")
    assert code == 0, err
    assert out == f"wrote {ex / 'fit.json'} and {ex / 'fitted.toml'}\n"
    got = json.loads((ex / "fit.json").read_text())
    ref = json.loads((EXAMPLE / "fit.json").read_text())
    assert got["converged"] and ref["converged"]
    for name, par in ref["parameters"].items():
        assert got["parameters"][name]["estimate"] == pytest.approx(
            par["estimate"], abs=0.01 * par["crb"]), name
        assert got["parameters"][name]["crb"] == pytest.approx(par["crb"], rel=0.01), name
    truth = idbench.load_model(EXAMPLE / "generate.toml")
    for name, true in zip(truth.names, truth.theta_true):
        par = got["parameters"][name]
        assert abs(par["estimate"] - true) < 3 * par["crb"], name
    code, out, err = run(capsys, "validate", ex / "fitted.toml", ex / "fit.json",
                         ex / "new" / "val_sweep.csv", "--output", ex / "validation")
    assert code == 0, err
    rows = (ex / "validation" / "validation.csv").read_text().splitlines()
    refs = (EXAMPLE / "validation" / "validation.csv").read_text().splitlines()
    assert rows[0] == refs[0] and len(rows) == len(refs) == 3
    for row, r in zip(rows[1:], refs[1:]):
        a, b = row.split(","), r.split(",")
        assert a[2] == b[2]
        assert float(a[4]) == pytest.approx(float(b[4]), abs=0.05)     # fit % simulated
        assert float(a[5]) == pytest.approx(float(b[5]), abs=0.05)     # fit % predicted
        assert a[-1] == b[-1] == "True"                                 # white
    assert (ex / "validation" / "val_sweep.png").stat().st_size > 10000
    for name in ("val_sweep.png", "validation.json", "val_sweep_signals.csv"):
        assert (EXAMPLE / "validation" / name).is_file(), name


def test_lags_above_n_minus_2_is_an_input_error(capsys, tmp_path):
    """--lags at most N − 2 (docs/cli.md): more, for any file, is an input error naming the
    file and the limit, before anything is written — it was accepted, the JSON said
    "lags": 400 and Ljung–Box used 298. The doublet has 31 rows, z measured in 30."""
    scalar = ROOT / "examples" / "scalar"
    short = scalar / "doublet.csv"
    fit = tmp_path / "fit.json"
    fit.write_text('{"parameters": {"a": {"estimate": 0.9}, "h": {"estimate": 0.5}}}')
    rows = short.read_text().splitlines()[1:]
    long = tmp_path / "long.csv"                 # 124 rows: the doublet four times
    long.write_text("time,u,z\n" + "".join(
        f"{31 * k + i},{r.split(',', 1)[1]}\n" for k in range(4) for i, r in enumerate(rows)))
    line = _bad(capsys, tmp_path, ["validate", scalar / "model.toml", fit, short,
                                   "--lags", "29"], "--lags")
    assert line == (f"idbench: error: {short}: --lags: 29 is more than N − 2 = 28 lags "
                    "(output 'z' has N = 30 measured samples here)")
    line = _bad(capsys, tmp_path, ["validate", scalar / "model.toml", fit, long, short,
                                   "--lags", "29"], "--lags")
    assert f"{short}: --lags: 29" in line                      # the short file is named
    for files in ([short], [long, short]):
        code, out, err = run(capsys, "validate", scalar / "model.toml", fit, *files,
                             "--lags", "28")
        assert code == 0, err
        doc = json.loads(out)
        assert doc["lags"] == 28
        assert [m["outputs"]["z"]["ljung_box"]["lags"] for m in doc["maneuvers"]] == \
            [28] * len(files)


def test_default_lags_are_cut_on_a_short_record_by_the_api():
    """FitResult.validate() and compare's validation (lags not given): 20, or N − 2 on a
    shorter record, and the JSON's lags says what was used; lags given: the CLI's rule."""
    from idbench.data import Dataset, make_maneuver
    from idbench.errors import InputError
    from idbench.validate import validation
    model = idbench.load_model(ROOT / "examples" / "scalar" / "model.toml")
    theta = np.array([0.9, 0.5])
    u = np.sign(np.sin(np.arange(15) / 3.0))[:, None]
    z = simulate_outputs(model.system(theta), u, np.zeros(1), np.random.default_rng(0))
    data = Dataset.of([make_maneuver(u, z, "short")])
    doc, _ = validation(model, theta, data)
    assert doc["lags"] == 13
    assert doc["maneuvers"][0]["outputs"]["z"]["ljung_box"]["lags"] == 13
    with pytest.raises(InputError, match=r"short: --lags: 20 is more than N − 2 = 13"):
        validation(model, theta, data, lags=20)
