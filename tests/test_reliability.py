"""Reliability (issue 9): ill-posed problems are reported, not passed off as converged;
non-finite trial points make the search back off; interrupted campaigns resume to the same
results; the CSV loader and the model loader fail with a clear error, never a crash."""
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idbench.data import Dataset, load_csv, make_maneuver
from idbench.errors import InputError
from idbench.method import get_method
from idbench.model import model_from_dict
from idbench.optimize import quasi_newton
from idbench.problem import Problem
from idbench.simulate import simulate_outputs

ROOT = Path(__file__).resolve().parent.parent


def gains_model(extra=None):
    doc = {"states": ["x"], "inputs": ["u"], "outputs": ["z"], "noises": ["w"],
           "matrices": {"Phi": [[0.8]], "Gamma_u": [["b"]], "Gamma_w": [[1.0]], "H": [["c"]]},
           "noise": {"Q": [[0.01]], "R": [[0.1]]},
           "initial_state": {"mean": [0.0], "covariance": "diffuse"},
           "parameters": {"b": {"initial": 1.0}, "c": {"initial": 0.5}}}
    if extra:
        doc["matrices"]["D"] = [["d"]]
        doc["parameters"]["d"] = {"initial": 0.0}
    return model_from_dict(doc)


def gains_data(model, inputs=True):
    u = np.sign(np.sin(np.arange(60) / 4.0))[:, None] * (1.0 if inputs else 0.0)
    theta = np.array([1.0, 0.5] + [0.0] * (model.p - 2))
    z = simulate_outputs(model.system(theta), u, np.zeros(1), np.random.default_rng(1))
    return Dataset.of([make_maneuver(u, z)])


def test_cost_without_minimum_is_not_converged_and_names_the_runaways():
    """Input gain b and output gain c both free, diffuse x0: J* → 0 as b → 0, c → ∞."""
    model = gains_model()
    for name in ("smoothing-id", "augmented-smoother"):
        method = get_method(name)
        res = method.fit(Problem(model, gains_data(model)),
                         method.parse_options({"max_iter": "300"}))
        assert not res.converged, name
        assert "run away" in res.message and "b" in res.message and "c" in res.message


def test_a_variance_whose_optimum_is_zero_is_said_to_head_for_its_bound():
    """The scalar model with q and r unknown on 31 samples: for this noise realization the
    likelihood's maximum in q is at 0, which a method cannot reach (Q must stay positive
    definite). With q ≥ 0 declared the answer says q → lower bound 0; without a bound it is a
    parameter running away. Either way: not converged."""
    from test_smoothing_ml import noise_data, scalar_noise_doc
    doc = scalar_noise_doc(31)
    data = noise_data(model_from_dict(doc), 31, 3)
    method = get_method("smoothing-ml")
    free = method.fit(Problem(model_from_dict(doc), data), method.parse_options({}))
    doc["parameters"]["q"]["lower"] = 0.0
    bounded = method.fit(Problem(model_from_dict(doc), data), method.parse_options({}))
    assert not free.converged and not bounded.converged
    assert "run away (q)" in free.message and "bound" not in free.message
    assert "q → lower bound 0" in bounded.message and "run away" not in bounded.message
    assert bounded.estimates[2] < 1e-6 * doc["parameters"]["q"]["initial"]


def test_singular_information_gives_infinite_crb_not_a_crash():
    """b and d multiply inputs that are zero throughout: J does not depend on them. Their
    CRB is null (infinite) and the message names them; c keeps its finite bound."""
    model = gains_model(extra=True)
    data = gains_data(model, inputs=False)
    si = get_method("smoothing-id")
    res = si.fit(Problem(model, data), si.parse_options({"crb": "hessian", "max_iter": "5"}))
    assert np.isinf(res.crb[[0, 2]]).all() and np.isfinite(res.crb[1])
    assert "no information on b, d: CRB null" in res.message
    assert res.to_json()["parameters"]["d"]["crb"] is None
    ml = get_method("filter-error-ml")
    res = ml.fit(Problem(model, data), ml.parse_options({"steady_state": "true",
                                                       "max_iter": "5"}))
    assert not np.all(np.isfinite(res.crb))


def test_non_finite_trial_points_make_the_search_back_off():
    calls = []

    def evaluate(th):  # a quadratic with a wall of NaN beyond x = 1.5
        calls.append(th[0])
        if th[0] > 1.5:
            return np.nan, None
        return float((th[0] - 1.2) ** 2), np.array([2 * (th[0] - 1.2)])

    # H0 = 10 makes the first trial step 24 long: far into the wall
    run = quasi_newton(evaluate, np.array([0.0]), max_iter=50, tol=1e-12, H0=np.array([[10.0]]))
    assert run.converged
    assert run.theta[0] == pytest.approx(1.2, abs=1e-5)
    assert max(calls) > 1.5  # it did hit the wall and came back


def test_max_iter_is_not_convergence():
    from idbench.simulate import find_scenario
    sc = find_scenario("scalar-doublet")
    for name in ("smoothing-id", "filter-error-ml", "augmented-smoother"):
        method = get_method(name)
        res = method.fit(Problem(sc.model("correct-q"), sc.simulate(1)),
                         method.parse_options({"max_iter": "1"}))
        assert not res.converged and res.iterations <= 1, name


def test_nan_estimates_never_converged():
    from idbench.result import FitResult, Iteration
    res = FitResult("x", ("a",), np.array([np.nan]), np.array([1.0]), 1.0, True, 1,
                    (Iteration(0, 1.0, np.array([0.0]), np.array([0.0])),), {}, 1)
    assert not res.converged and "non-finite" in res.message


# The CLI as a terminal's Ctrl-C finds it: a test run started in the background by a shell
# (``cmd &``) hands its children SIGINT ignored, and Python then installs no
# KeyboardInterrupt handler, so an "interrupted" campaign would run to its end. Reset in the
# child's own code (a preexec_fn would fork a process that has JAX's threads).
_CLI = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "runpy.run_module('idbench.cli', run_name='__main__', alter_sys=True)")


def _run(argv, **kw):
    return subprocess.Popen([sys.executable, "-c", _CLI, *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def _estimates(path):
    with open(path / "estimates.csv") as fh:
        return list(csv.reader(fh))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_campaign_leaves_no_partial_file_and_resumes(tmp_path, sig):
    argv = ["bench", "scalar-doublet", "--seeds", "60", "--quick", "--methods",
            "smoothing-id,augmented-smoother"]
    out = tmp_path / "run"
    proc = _run(argv + ["--output", str(out)])
    partial = out / ".partial"
    deadline = time.time() + 120
    while time.time() < deadline and (not partial.exists() or len(os.listdir(partial)) < 20):
        time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert b"Traceback" not in err
    assert not (out / "runs.csv").exists() and not (out / "estimates.csv").exists()
    assert not any(p.name.endswith(".tmp") for p in out.rglob("*"))
    done_before = len(os.listdir(partial))
    assert done_before >= 20
    proc = _run(argv + ["--output", str(out), "--resume"])
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()
    ref = tmp_path / "ref"
    proc = _run(argv + ["--output", str(ref)])
    proc.communicate(timeout=300)
    assert _estimates(out) == _estimates(ref)
    assert not partial.exists()


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="tuz,.0123456789-e\n naN\"", max_size=200))
def test_csv_loader_parses_or_raises_input_error(tmp_path_factory, text):
    from idbench.simulate import find_scenario
    model = find_scenario("scalar-doublet").model("correct-q")
    path = tmp_path_factory.mktemp("csv") / "data.csv"
    path.write_text(text)
    try:
        man = load_csv(path, model)
    except InputError as exc:
        assert str(path) in exc.line()
        return
    assert man.u.shape == (man.N, 1) and np.all(np.isfinite(man.u))
    assert np.all(np.isfinite(man.z))


MORE_MODEL_CASES = [
    ({"initial_state": {"mean": [0.0], "covariance": [[-1.0]]}}, "initial_state.covariance"),
    ({"noise": {"Q": [[0.01, 0.0]], "R": [[0.1]]}}, "noise.Q"),
    ({"matrices": {"A": [["a"]], "H": [["h"]]}}, "matrices.A"),
    ({"parameters": {"a": {"initial": 0.7, "colour": 1}, "h": {"initial": 0.3}}},
     "parameters.a"),
    ({"parameters": {"a": {"initial": 0.7, "upper": 0.5}, "h": {"initial": 0.3}}},
     "parameters.a.initial"),
    ({"parameters": {"a": {"initial": 0.7, "prior_std": 0.1}, "h": {"initial": 0.3}}},
     "parameters.a"),
    ({"matrices": {"Phi": [["(" * 80 + "a" + ")" * 80]], "H": [["h"]]}}, "matrices.Phi"),
    ({"states": "x"}, "states"),
    ({"outputs": ["u"]}, "outputs"),
]


@pytest.mark.parametrize("change, field", MORE_MODEL_CASES, ids=[c[1] for c in MORE_MODEL_CASES])
def test_more_malformed_models(tmp_path, capsys, change, field):
    """Through the command line: exit 2, one line naming the file and field, no traceback,
    nothing written."""
    from idbench.cli import main
    from idbench.simulate import toml_dumps
    doc = {"states": ["x"], "inputs": ["u"], "outputs": ["z"], "noises": ["w"],
           "matrices": {"Phi": [["a"]], "Gamma_u": [[1.0]], "Gamma_w": [[1.0]],
                        "H": [["h"]]},
           "noise": {"Q": [[0.01]], "R": [[0.1]]},
           "parameters": {"a": {"initial": 0.7}, "h": {"initial": 0.3}}}
    doc.update(change)
    model = tmp_path / "m.toml"
    model.write_text(toml_dumps(doc))
    out = tmp_path / "fit.json"
    code = main(["identify", str(model), str(ROOT / "examples" / "scalar" / "doublet.csv"),
                 "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert f"{model}: {field}" in err, err
    assert not out.exists()


EXAMPLE = ROOT / "examples" / "scalar"


def _bad(capsys, argv, field, target=None):
    from idbench.cli import main
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert field in lines[0], lines[0]
    if target is not None:
        assert not Path(target).exists() or Path(target).is_dir()


def test_review_cases_exit_2_with_one_line(tmp_path, capsys):
    model_text = (EXAMPLE / "model.toml").read_text()
    data = EXAMPLE / "doublet.csv"
    out = tmp_path / "fit.json"
    cases = {
        "binary.toml": (b"\xff\xfe\x00garbage\x9c", "not UTF-8"),
        "long.toml": (model_text.replace('H = [["h"]]', 'H = [["' + "+".join(["h"] * 400)
                                         + '"]]').encode(), "matrices.H[0][0]"),
        "noparams.toml": (model_text.split("[parameters]")[0].replace('"a"', "0.9").replace(
            '"h"', "0.5").encode(), "parameters"),
        "inf.toml": (model_text.replace("Gamma_u = [[1.0]]", 'Gamma_u = [["a*1e200*1e200"]]')
                     .encode(), "matrices.Gamma_u[0][0]"),
        "time.toml": (model_text.replace('outputs = ["z"]', 'outputs = ["time"]').encode(),
                      "outputs"),
    }
    for name, (content, field) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        _bad(capsys, ["identify", path, data, "--output", out], field, out)
    _bad(capsys, ["identify", EXAMPLE / "model.toml", data, "--option", "max_iter=3",
                  "--option", "max_iter=5"], "max_iter")
    _bad(capsys, ["identify", EXAMPLE / "model.toml", data, "--output", tmp_path], "--output")
    _bad(capsys, ["simulate", "scalar-doublet", "--seed", "-1", "--output", tmp_path / "s"],
         "--seed")
    _bad(capsys, ["report", tmp_path / "nothing"], "runs.csv")
    assert not (tmp_path / "nothing").exists()


def test_bom_and_empty_cells_keep_their_meaning(tmp_path, capsys):
    text = (EXAMPLE / "doublet.csv").read_text()
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.replace("\n3,", "\n3.5,", 1).encode())
    _bad(capsys, ["identify", EXAMPLE / "model.toml", bom], "time")  # time column still read
    doc = {"states": ["x"], "outputs": ["z"], "noises": ["w"],
           "matrices": {"Phi": [["a"]], "Gamma_w": [[1.0]], "H": [[1.0]]},
           "noise": {"Q": [[0.1]], "R": [[0.1]]}, "parameters": {"a": {"initial": 0.5}}}
    model = model_from_dict(doc)
    gap = tmp_path / "gap.csv"
    gap.write_text("z,other\n0.1,1\n,\n0.3,3\n\n")
    man = load_csv(gap, model)
    assert man.N == 3 and not man.mask[1, 0]


def test_no_floating_point_warnings_on_stderr(tmp_path, capsys):
    from idbench.cli import main
    model = tmp_path / "huge.toml"
    model.write_text((EXAMPLE / "model.toml").read_text().replace("Gamma_u = [[1.0]]",
                                                                   "Gamma_u = [[1e300]]"))
    main(["identify", str(model), str(EXAMPLE / "doublet.csv")])
    err = capsys.readouterr().err
    assert "Warning" not in err and len(err.strip().splitlines()) <= 1
