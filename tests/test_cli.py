"""Command line (docs/cli.md): the JSON of identify, list, simulate, and bad input:
exit 2, one line on stderr naming the file and the field, no traceback, nothing written."""
import json
import shutil
from pathlib import Path

import pytest

from idbench.cli import main
from idbench.method import options_table, shipped_methods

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
    assert doc["method"] == "smoothing-ml" and doc["converged"] is True   # the default
    assert set(doc["parameters"]) == {"a", "h"}
    assert all(set(v) == {"estimate", "crb"} for v in doc["parameters"].values())
    assert doc["passes"]["smoother"] > doc["iterations"]
    target = tmp_path / "fit.json"
    code, out, _ = run(capsys, "identify", EXAMPLE / "model.toml", EXAMPLE / "doublet.csv",
                       "--output", target, "--option", "crb=hessian", "--option", "max_iter=30")
    assert code == 0 and out == f"wrote {target}\n"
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


# -- identify real systems: new keys, new commands, manners -----------------------------

NOISE_DELAY = EXAMPLE.parent / "noise-delay"


def test_version_and_help_list_the_choices(capsys):
    from idbench.method import COMMON_OPTIONS, registry
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.startswith("idbench ") and out.strip().split()[1][0].isdigit()
    code, out, _ = run(capsys, "identify", "--help")
    assert code == 0
    for name, entry in registry().items():
        assert f"{name}: " in out, name
        if entry.cls:
            for key in entry.cls().all_options():
                if key not in COMMON_OPTIONS:
                    assert f"{key} = " in out, (name, key)
    for key in COMMON_OPTIONS:
        assert f"{key} = " in out
    assert "(default " in out and "--save-model" in out
    code, out, _ = run(capsys, "simulate", "--help")
    assert code == 0 and "scalar-doublet" in out and "[simulation]" in out
    code, out, _ = run(capsys, "bench", "--help")
    assert code == 0 and "bo105-3211" in out and "smoothing-id" in out and "perf" in out
    code, out, _ = run(capsys, "validate", "--help")
    assert code == 0 and "--lags" in out and "Ljung" in out


def test_simulate_refuses_a_model_without_simulation(capsys, tmp_path):
    target = tmp_path / "out"
    code, out, err = run(capsys, "simulate", EXAMPLE / "model.toml", "--output", target)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "model.toml: simulation: missing" in lines[0], err
    assert not target.exists()


def test_report_prints_where_it_wrote(capsys, tmp_path):
    root = EXAMPLE.parent.parent / "results"
    shutil.copy(root / "scaling.csv", tmp_path / "scaling.csv")
    code, out, err = run(capsys, "report", tmp_path)
    assert code == 0, err
    assert out == f"wrote {tmp_path / 'REPORT.md'}\n" and (tmp_path / "REPORT.md").is_file()


NEW_MODEL_CASES = [
    ("delay-unknown-input", lambda t: "delay = { v = 2 }\n" + t, "delay.v"),
    ("delay-negative", lambda t: "delay = { u = -1 }\n" + t, "delay.u"),
    ("delay-float", lambda t: "delay = { u = 1.5 }\n" + t, "delay.u"),
    ("delay-not-table", lambda t: "delay = 3\n" + t, "delay"),
    ("detrend", lambda t: t + '[data]\ndetrend = "quadratic"\n', "data.detrend"),
    ("data-key", lambda t: t + '[data]\nfilter = "low"\n', "data.filter"),
    ("keep", lambda t: t + '[data]\ndetrend = "mean"\nkeep = ["y"]\n', "data.keep"),
    ("offset-output", lambda t: t + '[data]\noffsets = { y = "h" }\n', "data.offsets.y"),
    ("offset-undeclared", lambda t: t + '[data]\noffsets = { z = "c" }\n', "data.offsets.z"),
    ("offset-syntax", lambda t: t + '[data]\noffsets = { z = "h +" }\n', "data.offsets.z"),
    ("offset-bool", lambda t: t + '[data]\noffsets = { z = true }\n', "data.offsets.z"),
    ("fit-not-table", lambda t: "fit = 3\n" + t, "fit"),
]


@pytest.mark.parametrize("name, mutate, field", NEW_MODEL_CASES,
                         ids=[c[0] for c in NEW_MODEL_CASES])
def test_malformed_new_model_keys(capsys, tmp_path, name, mutate, field):
    model = tmp_path / "bad.toml"
    model.write_text(mutate(GOOD_MODEL))
    line = _expect_bad_input(capsys, tmp_path, ["identify", model, EXAMPLE / "doublet.csv"],
                             field)
    assert str(model) in line


def test_fit_table_is_ignored_and_offset_parameter_counts_as_used(capsys, tmp_path):
    model = tmp_path / "m.toml"
    model.write_text(GOOD_MODEL + '\n[fit]\nmethod = "x"\ncrb = { a = 0.1 }\n')
    code, out, err = run(capsys, "identify", model, EXAMPLE / "doublet.csv")
    assert code == 0, err
    model.write_text(GOOD_MODEL + 'c = { initial = 0.0 }\n[data]\noffsets = { z = "c" }\n')
    code, out, err = run(capsys, "identify", model, EXAMPLE / "doublet.csv")
    assert code == 0, err
    assert set(json.loads(out)["parameters"]) == {"a", "h", "c"}


def test_delay_longer_than_the_record(capsys, tmp_path):
    model = tmp_path / "m.toml"
    model.write_text("delay = { u = 40 }\n" + GOOD_MODEL)
    line = _expect_bad_input(capsys, tmp_path, ["identify", model, EXAMPLE / "doublet.csv"],
                             "delay.u")
    assert "doublet.csv" in line


def test_save_model_errors_write_nothing(capsys, tmp_path):
    args = ["identify", EXAMPLE / "model.toml", EXAMPLE / "doublet.csv"]
    (tmp_path / "dir").mkdir()
    _expect_bad_input(capsys, tmp_path, args + ["--save-model", tmp_path / "dir"], "--save-model")
    _expect_bad_input(capsys, tmp_path, args + ["--save-model", tmp_path / "out.json"],
                      "--save-model")
    copy = tmp_path / "model.toml"
    shutil.copy(EXAMPLE / "model.toml", copy)
    code, _, err = run(capsys, "identify", copy, EXAMPLE / "doublet.csv", "--save-model", copy)
    assert code == 2 and "--save-model" in err and copy.read_text() == GOOD_MODEL
    code, _, err = run(capsys, "identify", copy, EXAMPLE / "doublet.csv", "--output", copy)
    assert code == 2 and "--output" in err and copy.read_text() == GOOD_MODEL
    # a bad model: no fitted file either
    bad = tmp_path / "bad.toml"
    bad.write_text("delay = { v = 1 }\n" + GOOD_MODEL)
    code, _, _ = run(capsys, "identify", bad, EXAMPLE / "doublet.csv",
                     "--save-model", tmp_path / "fitted.toml")
    assert code == 2 and not (tmp_path / "fitted.toml").exists()


def test_save_model_simulate_identify_round_trip(capsys, tmp_path):
    """identify a scenario file with --save-model; simulate the fitted file (its
    [simulation] and true values kept: the same data); identify the written model.toml:
    the same estimates (the fit starts at them)."""
    gen = NOISE_DELAY / "generate.toml"
    data = NOISE_DELAY / "data" / "id_3211.csv"
    opts = ["--method", "smoothing-ml", "--option", "max_iter=200", "--option", "stop=optimal"]
    fitted = tmp_path / "fitted.toml"
    code, out, err = run(capsys, "identify", gen, data, *opts, "--save-model", fitted)
    assert code == 0, err
    first = json.loads(out)
    assert err == f"wrote {fitted}\n"
    import tomllib
    doc = tomllib.loads(fitted.read_text())
    assert doc["fit"]["method"] == "smoothing-ml" and "variants" not in doc
    for name, par in first["parameters"].items():
        assert doc["parameters"][name]["initial"] == par["estimate"]
        assert doc["fit"]["crb"][name] == pytest.approx(par["crb"])
    assert doc["delay"] == {"u": 3} and doc["data"]["offsets"] == {"pos_m": "c1", "vel_m": "c2"}
    code, _, err = run(capsys, "simulate", fitted, "--output", tmp_path / "sim")
    assert code == 0, err
    assert (tmp_path / "sim" / "id_3211.csv").read_text() == data.read_text()
    assert "[fit]" not in (tmp_path / "sim" / "model.toml").read_text()
    code, out, err = run(capsys, "identify", tmp_path / "sim" / "model.toml",
                         tmp_path / "sim" / "id_3211.csv", *opts)
    assert code == 0, err
    again = json.loads(out)
    for name, par in first["parameters"].items():
        assert again["parameters"][name]["estimate"] == pytest.approx(
            par["estimate"], abs=1e-3 * par["crb"]), name
    # the fitted file also validates, and identify from it changes nothing
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(first))
    code, out, err = run(capsys, "validate", fitted, fit, NOISE_DELAY / "data" / "val_sweep.csv")
    assert code == 0, err
    assert json.loads(out)["maneuvers"][0]["white"] is True


def test_a_second_run_compiles_nothing_and_compilation_is_reported_apart():
    """numba kernels are cached on disk: the second `identify` of the same method compiles
    no kernel; the time numba spends (loading its cache) is compile_seconds, not
    cpu_seconds."""
    import subprocess
    import sys
    argv = [sys.executable, "-m", "idbench.cli", "identify", str(EXAMPLE / "model.toml"),
            str(EXAMPLE / "doublet.csv")]
    runs = [json.loads(subprocess.run(argv, capture_output=True, text=True, check=True,
                                      timeout=600).stdout) for _ in range(2)]
    assert runs[1]["compiled_kernels"] == 0
    for out in runs:
        assert out["compile_seconds"] >= 0.0 and out["cpu_seconds"] >= 0.0


def test_readme_quick_start_shows_the_real_output(capsys):
    """README's quick-start JSON is what the command prints (its first lines; numbers to
    1e-9 relative, so that the last digits of the machine may differ)."""
    import re
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    shown = [line for line in block.strip("\n").splitlines() if line.strip() != "…"]
    assert main(["identify", str(EXAMPLE / "model.toml"), str(EXAMPLE / "doublet.csv")]) == 0
    printed = capsys.readouterr().out.splitlines()[:len(shown)]
    number = re.compile(r"-?\d+\.\d+(?:e-?\d+)?")
    for want, got in zip(shown, printed):
        assert number.sub("#", want) == number.sub("#", got), (want, got)
        for a, b in zip(number.findall(want), number.findall(got)):
            assert float(a) == pytest.approx(float(b), rel=1e-9), (want, got)


def test_the_documented_method_options_are_the_declared_ones():
    """docs/cli.md's options table is the one generated from the methods' declarations
    (names, defaults, choices, meanings): an option added or changed without the docs
    fails here (regenerate with tools/options_table.py --write)."""
    import importlib.util
    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("options_table",
                                                  root / "tools" / "options_table.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    text = (root / "docs" / "cli.md").read_text(encoding="utf-8")
    assert sorted(tool.METHODS) == sorted(shipped_methods())     # every shipped method listed
    assert tool.documented(text) == options_table(tool.METHODS)


@pytest.mark.parametrize("extra, field, hint", [
    (["--option", "max_iters=3"], "max_iters", "; did you mean 'max_iter'?"),
    (["--method", "smoothing-di"], "--method", "; did you mean 'smoothing-id'?"),
])
def test_a_misspelled_option_or_method_is_named_with_the_nearest_known(capsys, tmp_path,
                                                                       extra, field, hint):
    out_file = tmp_path / "fit.json"
    code, out, err = run(capsys, "identify", str(EXAMPLE / "model.toml"),
                         str(EXAMPLE / "doublet.csv"), *extra, "--output", str(out_file))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and f"option: {field}: unknown" in err, err
    assert err.rstrip().endswith(hint), err
    assert not out_file.exists()
