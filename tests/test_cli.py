"""Command line (CONTRACT §3): the JSON of identify, list, simulate, and bad input:
exit 2, one line on stderr naming the file and the field, no traceback, nothing written."""
import json
import shutil
from pathlib import Path

import pytest

from idbench.cli import main

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "scalar"
GOOD_MODEL = (EXAMPLE / "model.toml").read_text()
GOOD_DATA = (EXAMPLE / "doublet.csv").read_text()


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_identify_prints_contract_json(capsys, tmp_path):
    code, out, err = run(capsys, "identify", EXAMPLE / "model.toml", EXAMPLE / "doublet.csv")
    assert code == 0, err
    doc = json.loads(out)
    assert set(doc) >= {"method", "converged", "iterations", "cost", "parameters",
                        "initial_states", "cpu_seconds", "passes", "message"}
    assert doc["method"] == "smoothing-id" and doc["converged"] is True
    assert set(doc["parameters"]) == {"a", "h"}
    assert all(set(v) == {"estimate", "crb"} for v in doc["parameters"].values())
    assert doc["passes"]["smoother"] > doc["iterations"]
    target = tmp_path / "fit.json"
    code, out, _ = run(capsys, "identify", EXAMPLE / "model.toml", EXAMPLE / "doublet.csv",
                       "--output", target, "--option", "crb=hessian", "--option", "max_iter=30")
    assert code == 0 and out == ""
    assert json.loads(target.read_text())["parameters"]["a"]["crb"] > 0


def test_list_and_simulate(capsys, tmp_path):
    code, out, _ = run(capsys, "list")
    assert code == 0
    assert "method smoothing-id" in out and "scenario scalar-doublet" in out
    code, _, _ = run(capsys, "simulate", "scalar-doublet", "--seed", "4", "--output", tmp_path)
    assert code == 0
    code, out, _ = run(capsys, "identify", tmp_path / "model.toml", tmp_path / "doublet.csv")
    assert code == 0 and json.loads(out)["converged"]


def _swap(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


def _cell(text, row, col, value):
    lines = text.splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


MODEL_CASES = [
    ("toml-syntax", lambda t: t + "\n[[[broken\n", "TOML"),
    ("unknown-key", lambda t: "colour = 3\n" + t, "colour"),
    ("wrong-shape", lambda t: _swap(t, 'Phi = [["a"]]', 'Phi = [["a", 1.0]]'), "matrices.Phi"),
    ("undeclared", lambda t: _swap(t, 'H = [["h"]]', 'H = [["h*k"]]'), "matrices.H[0][0]"),
    ("unused", lambda t: t + 'k = { initial = 1.0 }\n', "parameters.k"),
    ("R-not-pd", lambda t: _swap(t, "R = [[0.1]]", "R = [[-0.1]]"), "noise.R"),
    ("no-dt", lambda t: _swap(_swap(t, 'time = "discrete"', 'time = "continuous"'),
                              "dt = 1.0\n", ""), "dt"),
    ("code", lambda t: _swap(t, 'H = [["h"]]', "H = [[\"__import__('os')\"]]"),
     "matrices.H[0][0]"),
    ("div-zero", lambda t: _swap(t, 'H = [["h"]]', 'H = [["1/(h-0.3)"]]'), "matrices.H"),
    ("nan-entry", lambda t: _swap(t, "Gamma_u = [[1.0]]", "Gamma_u = [[nan]]"),
     "matrices.Gamma_u"),
    ("bad-time", lambda t: _swap(t, 'time = "discrete"', 'time = "sampled"'), "time"),
]

DATA_CASES = [
    ("missing-column", lambda t: t.replace("time,u,z", "time,u,y", 1), "z"),
    ("nan-input", lambda t: _swap(t, "\n3,1.0,", "\n3,nan,"), "u"),
    ("text-output", lambda t: _swap(t, "\n3,1.0,", "\n3,1.0,abc"), "z"),
    ("inf-output", lambda t: _cell(t, 4, 2, "inf"), "z"),
    ("empty", lambda t: "", "empty"),
    ("header-only", lambda t: "time,u,z\n", "no data rows"),
    ("ragged", lambda t: _swap(t, "\n3,1.0,", "\n3,1.0,1.0,"), "row"),
    ("time-step", lambda t: _swap(t, "\n3,1.0,", "\n3.5,1.0,"), "time"),
]


def _expect_bad_input(capsys, tmp_path, argv, field):
    target = tmp_path / "out.json"
    code, out, err = run(capsys, *argv, "--output", target)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert field in lines[0], lines[0]
    assert not target.exists()
    return lines[0]


@pytest.mark.parametrize("name, mutate, field", MODEL_CASES, ids=[c[0] for c in MODEL_CASES])
def test_malformed_model_file(capsys, tmp_path, name, mutate, field):
    model = tmp_path / "bad.toml"
    model.write_text(mutate(GOOD_MODEL))
    line = _expect_bad_input(capsys, tmp_path, ["identify", model, EXAMPLE / "doublet.csv"],
                             field)
    assert str(model) in line


@pytest.mark.parametrize("name, mutate, field", DATA_CASES, ids=[c[0] for c in DATA_CASES])
def test_malformed_data_file(capsys, tmp_path, name, mutate, field):
    data = tmp_path / "bad.csv"
    data.write_text(mutate(GOOD_DATA))
    line = _expect_bad_input(capsys, tmp_path, ["identify", EXAMPLE / "model.toml", data], field)
    assert str(data) in line


OPTION_CASES = [
    (["--method", "no-such-method"], "--method"),
    (["--option", "colour=red"], "colour"),
    (["--option", "max_iter=many"], "max_iter"),
    (["--option", "crb=guess"], "crb"),
    (["--option", "steady_state=maybe"], "steady_state"),
    (["--option", "noequals"], "noequals"),
    (["--weight", "1", "--weight", "2"], "--weight"),
    (["--weight", "-1"], "--weight"),
    (["--unknown-flag"], "unknown-flag"),
]


@pytest.mark.parametrize("extra, field", OPTION_CASES, ids=[c[1] for c in OPTION_CASES])
def test_bad_options(capsys, tmp_path, extra, field):
    _expect_bad_input(capsys, tmp_path, ["identify", EXAMPLE / "model.toml",
                                         EXAMPLE / "doublet.csv", *extra], field)


def test_missing_files(capsys, tmp_path):
    _expect_bad_input(capsys, tmp_path, ["identify", tmp_path / "none.toml",
                                         EXAMPLE / "doublet.csv"], "none.toml")
    _expect_bad_input(capsys, tmp_path, ["identify", EXAMPLE / "model.toml",
                                         tmp_path / "none.csv"], "none.csv")


def test_missing_measurements_are_allowed(capsys, tmp_path):
    data = tmp_path / "gaps.csv"
    lines = GOOD_DATA.splitlines()
    for k in (5, 9, 17):
        cells = lines[k].split(",")
        lines[k] = ",".join(cells[:-1] + [""])
    data.write_text("\n".join(lines) + "\n")
    shutil.copy(EXAMPLE / "model.toml", tmp_path / "m.toml")
    code, out, err = run(capsys, "identify", tmp_path / "m.toml", data)
    assert code == 0, err
    assert json.loads(out)["converged"]
