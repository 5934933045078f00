"""The Python API (idbench.load_model, load_data, identify; FitResult's summary, to_frame,
conf_int, simulate, validate, save_model) and the model-file features real data needs:
input delays, [data] detrend and offsets — applied at loading, for every method."""
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import idbench
from idbench.cli import main
from idbench.data import detrend, load_csv, model_inputs, read_csv
from idbench.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
SCALAR = ROOT / "examples" / "scalar"
EXAMPLE = ROOT / "examples" / "noise-delay"
FIT = dict(method="smoothing-ml", max_iter=200, stop="optimal")


def cli_json(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def without_cpu(doc):
    return {k: v for k, v in doc.items()      # timings differ from run to run
            if k not in ("cpu_seconds", "compile_seconds", "compiled_kernels")}


def test_import_is_cheap():
    code = ("import sys, idbench; print(sorted(m for m in ('numpy', 'scipy', 'pandas', "
            "'numba', 'idbench.api', 'idbench.model') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
    assert callable(idbench.identify) and callable(idbench.load_model)
    assert idbench.__version__ and "identify" in dir(idbench)


@pytest.mark.parametrize("argv, kwargs", [
    ([], {}),
    (["--option", "crb=hessian", "--option", "max_iter=30"], dict(crb="hessian", max_iter=30)),
    (["--method", "filter-error-ml", "--option", "steady_state=true"],
     dict(method="filter-error-ml", steady_state=True)),
])
def test_api_and_cli_give_the_same_json(capsys, argv, kwargs):
    cli = cli_json(capsys, "identify", SCALAR / "model.toml", SCALAR / "doublet.csv", *argv)
    fit = idbench.identify(str(SCALAR / "model.toml"), [SCALAR / "doublet.csv"], **kwargs)
    api = json.loads(json.dumps(fit.to_json()))
    assert without_cpu(api) == without_cpu(cli)
    assert cli["cpu_seconds"] >= 0 and api["cpu_seconds"] >= 0


def test_api_and_cli_same_json_with_delay_offsets_noise(capsys):
    data = EXAMPLE / "data" / "id_3211.csv"
    cli = cli_json(capsys, "identify", EXAMPLE / "model.toml", data, "--method", "smoothing-ml",
                   "--option", "max_iter=200", "--option", "stop=optimal")
    model = idbench.load_model(EXAMPLE / "model.toml")
    fit = idbench.identify(model, idbench.load_data(model, [data]), **FIT)
    assert without_cpu(json.loads(json.dumps(fit.to_json()))) == without_cpu(cli)
    # the same record as a DataFrame, named like the file
    frame = pd.read_csv(data)
    fit2 = idbench.identify(model, idbench.load_data(model, [frame], names=["id_3211"]), **FIT)
    assert np.allclose(fit2.estimates, fit.estimates, rtol=1e-12, atol=0)
    assert fit2.to_json()["data"] == cli["data"]


def test_fit_json_has_matrices_poles_and_correlation():
    fit = idbench.identify(EXAMPLE / "model.toml", [EXAMPLE / "data" / "id_3211.csv"], **FIT)
    doc = fit.to_json()
    sys_ = doc["system"]
    assert sys_["inputs"] == ["u", "_offset"]           # the offsets' constant input
    assert np.array(sys_["Phi"]).shape == (2, 2) and np.array(sys_["D"]).shape == (2, 2)
    assert np.allclose(np.array(sys_["D"])[:, 1], fit.estimates[3:5])
    assert np.allclose(sys_["R"], np.diag(fit.estimates[6:8]))
    est = dict(zip(fit.names, fit.estimates))
    wn, zeta = math.sqrt(est["k"]), est["c"] / (2 * math.sqrt(est["k"]))
    for pole in doc["poles"]:
        assert pole["natural_frequency"] == pytest.approx(wn, rel=1e-9)
        assert pole["damping"] == pytest.approx(zeta, rel=1e-9)
        lam = complex(*pole["discrete"])
        s = complex(*pole["continuous"])
        assert abs(lam - np.exp(s * 0.05)) < 1e-12
    corr = np.array(doc["correlation"])                  # from the method's covariance
    assert corr.shape == (fit.estimates.size,) * 2
    np.testing.assert_allclose(corr, corr.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(corr), 1.0, atol=1e-12)
    assert np.all(np.abs(corr) <= 1.0 + 1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(fit.covariance)), fit.crb, rtol=1e-9)
    # with a covariance: its correlation matrix
    cov = np.diag(fit.crb ** 2)
    cov[0, 1] = cov[1, 0] = 0.5 * fit.crb[0] * fit.crb[1]
    with_cov = replace(fit, covariance=cov).attach(fit.model, fit.dataset)
    corr = np.array(with_cov.to_json()["correlation"])
    assert np.allclose(np.diag(corr), 1.0) and corr[0, 1] == pytest.approx(0.5)


def test_discrete_poles():
    fit = idbench.identify(SCALAR / "model.toml", [SCALAR / "doublet.csv"])
    (pole,) = fit.to_json()["poles"]
    a = fit.estimates[0]
    assert pole["discrete"] == [pytest.approx(a), 0.0]
    assert pole["continuous"][0] == pytest.approx(math.log(a))
    assert pole["time_constant"] == pytest.approx(-1 / math.log(a))
    assert pole["damping"] == pytest.approx(1.0)


def test_summary_frame_conf_int():
    fit = idbench.identify(SCALAR / "model.toml", [SCALAR / "doublet.csv"], "smoothing-id",
                           crb="hessian")
    frame = fit.to_frame()
    assert list(frame.index) == ["a", "h"]
    assert list(frame.columns) == ["estimate", "crb", "z", "p_value", "lower", "upper"]
    assert np.allclose(frame["z"], fit.estimates / fit.crb)
    ci = fit.conf_int(0.05)
    assert np.allclose(ci["lower"], fit.estimates - 1.959963984540054 * fit.crb)
    ci90 = fit.conf_int(0.1)
    assert np.all(ci90["upper"] < ci["upper"]) and np.all(ci90["lower"] > ci["lower"])
    text = fit.summary()
    for word in ("smoothing-id", "estimate", "CRB", "P>|z|", "[0.025", "0.975]", "scalar-doublet"):
        assert word in text, word
    row = next(line for line in text.splitlines() if line.startswith("a "))
    assert f"{fit.estimates[0]:.4g}" in row and f"{fit.crb[0]:.4g}" in row
    with pytest.raises(ValueError):
        fit.conf_int(1.5)


def test_simulate_and_validate_methods():
    fit = idbench.identify(EXAMPLE / "model.toml", [EXAMPLE / "data" / "id_3211.csv"], **FIT)
    sims = fit.simulate([EXAMPLE / "data" / "val_sweep.csv"])
    assert len(sims) == 1 and list(sims[0].columns) == ["pos_m", "vel_m"]
    assert sims[0].shape == (600, 2) and sims[0].index[1] == pytest.approx(0.05)
    val = fit.validate([EXAMPLE / "data" / "val_sweep.csv"])
    (man,) = val["maneuvers"]
    assert man["maneuver"] == "val_sweep" and man["white"] is True
    assert all(o["fit_simulation"] > 70 for o in man["outputs"].values())
    assert fit.validate()["maneuvers"][0]["maneuver"] == "id_3211"   # default: its own data


def test_options_are_checked_like_the_command_line():
    with pytest.raises(InputError, match="colour"):
        idbench.identify(SCALAR / "model.toml", [SCALAR / "doublet.csv"], colour="red")
    with pytest.raises(InputError, match="crb"):
        idbench.identify(SCALAR / "model.toml", [SCALAR / "doublet.csv"], crb="guess")
    with pytest.raises(InputError, match="--weight"):
        idbench.identify(SCALAR / "model.toml", [SCALAR / "doublet.csv"], weights=[1, 2])


def test_frames_are_checked_like_files():
    model = idbench.load_model(SCALAR / "model.toml")
    frame = pd.read_csv(SCALAR / "doublet.csv")
    a = idbench.load_data(model, frame, names=["d"]).maneuvers[0]
    b = load_csv(SCALAR / "doublet.csv", model)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.z, b.z)
    assert np.array_equal(a.mask, b.mask)
    with pytest.raises(InputError, match="z: column missing"):
        idbench.load_data(model, frame.drop(columns="z"))
    bad = frame.copy()
    bad.loc[3, "u"] = np.nan
    with pytest.raises(InputError, match="u: row 3"):
        idbench.load_data(model, bad)
    bad = frame.astype({"time": float})
    bad.loc[5, "time"] = 5.5
    with pytest.raises(InputError, match="time"):
        idbench.load_data(model, bad)


# -- delays, detrending, offsets --------------------------------------------------------

def _model(tmp_path, extra, name="m.toml"):
    text = (SCALAR / "model.toml").read_text()
    path = tmp_path / name
    path.write_text(extra + "\n" + text if not extra.startswith("[") else text + "\n" + extra)
    return idbench.load_model(path)


def test_delay_shifts_the_input_with_the_first_value(tmp_path):
    model = _model(tmp_path, "delay = { u = 2 }")
    assert model.delay == {"u": 2}
    u = np.arange(1.0, 6.0).reshape(-1, 1)
    assert model_inputs(model, u)[:, 0].tolist() == [1.0, 1.0, 1.0, 2.0, 3.0]
    man = load_csv(SCALAR / "doublet.csv", model)
    raw = read_csv(SCALAR / "doublet.csv", model)
    assert np.array_equal(man.u[2:], raw.u[:-2]) and np.all(man.u[:2] == raw.u[0])


def test_detrend_mean_and_linear(tmp_path):
    for how in ("mean", "linear"):
        model = _model(tmp_path, f'[data]\ndetrend = "{how}"', f"{how}.toml")
        raw = read_csv(SCALAR / "doublet.csv", model)
        man = load_csv(SCALAR / "doublet.csv", model)
        present = man.mask[:, 0]
        assert abs(man.z[present, 0].mean()) < 1e-12 and abs(man.u[:, 0].mean()) < 1e-12
        t = np.arange(man.N) * model.dt
        rem = man.removed
        assert rem["z"]["offset"] + rem["z"]["slope"] * t[present] == pytest.approx(
            raw.z[present, 0] - man.z[present, 0])
        if how == "linear":
            assert abs(np.polyfit(t[present], man.z[present, 0], 1)[0]) < 1e-12
        else:
            assert rem["z"]["slope"] == 0.0
            assert rem["z"]["offset"] == pytest.approx(raw.z[present, 0].mean())
        fit = idbench.identify(model, [SCALAR / "doublet.csv"])
        doc = fit.to_json()
        assert doc["data"]["detrend"] == how
        assert doc["data"]["removed"][0]["z"]["offset"] == pytest.approx(rem["z"]["offset"])
    keep = _model(tmp_path, '[data]\ndetrend = "mean"\nkeep = ["u"]', "keep.toml")
    man = load_csv(SCALAR / "doublet.csv", keep)
    assert set(man.removed) == {"z"} and man.u[0, 0] == 1.0
    u, z, removed = detrend(keep, man.u, man.z, man.mask, 1.0)
    assert removed["z"]["offset"] == pytest.approx(0.0, abs=1e-12)


def test_delay_and_offsets_recovered_on_generated_data():
    """examples/noise-delay: data generated with delay 3 and sensor offsets c1 = 0.3,
    c2 = −0.1 (and unknown q, r1, r2); the likelihood picks d = 3 among 0 … 6 and the
    estimates lie within 3 CRB of the truth."""
    sys.path.insert(0, str(EXAMPLE))
    try:
        from delay_scan import scan
    finally:
        sys.path.remove(str(EXAMPLE))
    fits = scan()
    assert min(fits, key=lambda d: fits[d].cost) == 3
    best = fits[3]
    assert best.converged
    truth = idbench.load_model(EXAMPLE / "generate.toml")
    z = (best.estimates - truth.theta_true) / best.crb
    assert np.all(np.abs(z) < 3), dict(zip(best.names, z))
    assert best.names[3:5] == ("c1", "c2")
    assert abs(best.estimates[3] - 0.3) < 0.02 and abs(best.estimates[4] + 0.1) < 0.01
