"""Hardening (issue "what a fuzzing campaign of 200 inputs broke"): the bad-input catalogue.

The contract (docs/cli.md, "Exit statuses and errors"): bad input gets ONE line on stderr
naming the file and the field, exit status 2, no traceback, and nothing is written or
overwritten. Every case runs through the command line (``idbench.cli.main``), then a
property test throws generated model files and CSV files at ``identify`` and generated
[simulation] tables at ``simulate``: exit 0 or 2, never 1.
"""
import contextlib
import csv
import io
import json
import math
import os
import shutil
import stat
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idbench import harness
from idbench.cli import main
from idbench.data import Maneuver, check_time, exact_times, read_csv, write_csv
from idbench.errors import EvaluationError, InputError
from idbench.model import Model, load_model, model_from_dict
from idbench.simulate import find_scenario, toml_dumps

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "scalar"
MODEL = EXAMPLE / "model.toml"
DATA = EXAMPLE / "doublet.csv"
SCALAR = Path(find_scenario("scalar-doublet").path)


def snapshot(*paths):
    """What is at each path: (kind, bytes or link target, inode) — to prove nothing was
    written or replaced."""
    out = {}
    for p in map(Path, paths):
        if p.is_symlink():
            out[p] = ("link", os.readlink(p), os.lstat(p).st_ino)
        elif not p.exists():
            out[p] = None
        elif p.is_dir():
            out[p] = ("dir", tuple(sorted(os.listdir(p))), p.stat().st_ino)
        elif p.is_file():
            out[p] = ("file", p.read_bytes(), p.stat().st_ino)
        else:
            out[p] = ("other", p.stat().st_mode, p.stat().st_ino)
    return out


def leftovers(folder):
    """Temporary files a failed or finished write must not leave behind."""
    return [p for p in Path(folder).rglob(".*") if p.name.endswith(".tmp")
            or p.name.startswith(".idbench-probe")]


def bad(capsys, argv, field, watch=(), source=None):
    """exit 2, one line 'idbench: error: … FIELD …', no traceback, and every path in
    ``watch`` as it was."""
    before = snapshot(*watch)
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("idbench: error: "), lines[0]
    assert field in lines[0], lines[0]
    if source is not None:
        assert str(source) in lines[0], lines[0]
    assert snapshot(*watch) == before
    return lines[0]


def good(capsys, argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out, err


@pytest.fixture
def work(tmp_path):
    """A folder with copies of the scalar example's model and data."""
    shutil.copy(MODEL, tmp_path / "m.toml")
    shutil.copy(DATA, tmp_path / "d.csv")
    return tmp_path


@pytest.fixture
def no_device_writes(monkeypatch):
    """A regression must never replace a system device: os.replace onto /dev fails the
    test instead (as root it would succeed)."""
    real = os.replace

    def guarded(src, dst, *a, **k):
        if str(os.path.abspath(dst)).startswith(("/dev/", "/proc/", "/sys/")):
            pytest.fail(f"os.replace onto {dst}")
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "replace", guarded)


# -- 1. where output may go ----------------------------------------------------------------

def test_output_that_is_an_input_of_the_same_command(capsys, work):
    m, d = work / "m.toml", work / "d.csv"
    spelled = work / "sub" / ".." / "d.csv"     # the same file, another spelling
    (work / "sub").mkdir()
    for argv, field in [
            (["identify", m, d, "--output", d], "--output"),
            (["identify", m, d, "--output", spelled], "--output"),
            (["identify", m, d, "--output", m], "--output"),
            (["identify", m, d, "--save-model", m], "--save-model"),
            (["identify", m, d, "--save-model", d], "--save-model"),
            (["identify", m, d, "--output", work / "f.json", "--save-model",
              work / "sub" / ".." / "f.json"], "--save-model")]:
        line = bad(capsys, argv, field, watch=[m, d, work / "f.json"])
        assert "input" in line or "same file" in line
    os.link(d, work / "hard.csv")                       # a hard link is the same file
    bad(capsys, ["identify", m, d, "--output", work / "hard.csv"], "--output", watch=[d])


def test_output_symlink_fifo_directory(capsys, work):
    m, d = work / "m.toml", work / "d.csv"
    (work / "link.json").symlink_to(work / "target.json")           # dangling
    (work / "link2.json").symlink_to(d)                             # to an input
    (work / "old.json").write_text("{}")
    (work / "link3.json").symlink_to(work / "old.json")             # to another file
    os.mkfifo(work / "fifo.json")
    (work / "dir.json").mkdir()
    for name, what in [("link.json", "symbolic link"), ("link2.json", "symbolic link"),
                       ("link3.json", "symbolic link"), ("fifo.json", "FIFO"),
                       ("dir.json", "directory")]:
        for option in ("--output", "--save-model"):
            line = bad(capsys, ["identify", m, d, option, work / name], option,
                       watch=[work / name, work / "old.json", d, work / "target.json"])
            assert what in line, line
    assert not leftovers(work)


def test_output_devices_are_never_replaced(capsys, work, no_device_writes):
    m, d = work / "m.toml", work / "d.csv"
    for dev in ("/dev/null", "/dev/full"):
        if not os.path.exists(dev):
            continue
        before = os.stat(dev)
        bad(capsys, ["identify", m, d, "--output", dev], "device")
        bad(capsys, ["identify", m, d, "--save-model", dev], "device")
        bad(capsys, ["simulate", "scalar-doublet", "--output", dev], "--output")
        bad(capsys, ["bench", "scalar-doublet", "--output", dev], "--output")
        after = os.stat(dev)
        assert stat.S_ISCHR(after.st_mode) and after.st_ino == before.st_ino
    if os.geteuid() == 0:        # a device of our own, where replacing it would be seen
        node = work / "null.json"
        os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        bad(capsys, ["identify", m, d, "--output", node], "device", watch=[node])
        assert stat.S_ISCHR(os.lstat(node).st_mode)


def test_output_folder_checked_before_any_computation(capsys, work, monkeypatch):
    """A parent that is missing, a file, or under /proc: exit 2 at once. The bench case
    used to fail after seven seconds of fits: the campaign is never entered now."""
    m, d = work / "m.toml", work / "d.csv"
    cases = [(work / "nowhere" / "f.json", "no such directory"),
             (m / "f.json", "not a directory"),
             ("/proc/idbench-test.json", "/proc")]
    for target, what in cases:
        assert what in bad(capsys, ["identify", m, d, "--output", target], "--output")
        assert what in bad(capsys, ["identify", m, d, "--save-model", target],
                           "--save-model")

    def no_work(*a, **k):
        pytest.fail("the campaign ran before the output folder was checked")
    monkeypatch.setattr(harness, "run_scenario", no_work)
    for target in ("/proc/idbench-bench", m / "out", m):
        start = time.perf_counter()
        bad(capsys, ["bench", "scalar-doublet", "--seeds", "2", "--quick", "--output",
                     target], "--output", watch=[m])
        assert time.perf_counter() - start < 5
    for target in ("/proc/idbench-sim", m / "out", m):
        bad(capsys, ["simulate", "scalar-doublet", "--output", target], "--output",
            watch=[m])
        bad(capsys, ["validate", m, work / "fit.json", d, "--output", target], "--output",
            watch=[m])
    assert not Path("/proc/idbench-test.json").exists()


def test_output_folders_refuse_what_they_would_replace(capsys, work):
    """simulate, validate, bench, report: a DIR that is a link or a file, a file in it
    that the command would replace that is a link, a directory or the command's input."""
    m, d = work / "m.toml", work / "d.csv"
    scen = work / "scen"
    scen.mkdir()
    shutil.copy(SCALAR, scen / "model.toml")       # simulate DIR/model.toml onto itself
    bad(capsys, ["simulate", scen / "model.toml", "--output", scen], "input",
        watch=[scen / "model.toml", scen / "doublet.csv"])
    out = work / "sim"
    out.mkdir()
    (out / "doublet.csv").mkdir()
    bad(capsys, ["simulate", "scalar-doublet", "--output", out], "directory",
        watch=[out, out / "model.toml"])
    (out / "doublet.csv").rmdir()
    (out / "doublet.csv").symlink_to(d)
    bad(capsys, ["simulate", "scalar-doublet", "--output", out], "symbolic link",
        watch=[out, d])
    (work / "dirlink").symlink_to(out)
    bad(capsys, ["simulate", "scalar-doublet", "--output", work / "dirlink"],
        "symbolic link", watch=[out])
    fit = work / "fit.json"
    fit.write_text('{"parameters": {"a": {"estimate": 0.9}, "h": {"estimate": 0.5}}}')
    val = work / "val"
    val.mkdir()
    (val / "validation.json").mkdir()
    bad(capsys, ["validate", m, fit, d, "--output", val], "directory", watch=[val])
    (val / "validation.json").rmdir()
    shutil.copy(d, val / "validation.csv")          # a data file validate would replace
    bad(capsys, ["validate", m, fit, val / "validation.csv", "--output", val], "input",
        watch=[val / "validation.csv"])
    res = work / "res"
    res.mkdir()
    (res / "runs.csv").symlink_to(d)
    bad(capsys, ["bench", "scalar-doublet", "--quick", "--output", res], "symbolic link",
        watch=[res, d])
    (res / "runs.csv").unlink()
    (res / ".partial").write_text("x")
    bad(capsys, ["bench", "scalar-doublet", "--quick", "--output", res], ".partial",
        watch=[res / ".partial"])
    rep = work / "rep"
    rep.mkdir()
    shutil.copy(ROOT / "results" / "scaling.csv", rep / "scaling.csv")
    (rep / "REPORT.md").mkdir()
    bad(capsys, ["report", rep], "REPORT.md", watch=[rep])


def test_writes_are_atomic_with_umask_permissions(capsys, work):
    """A temporary file in the same folder, then a rename: an existing file is replaced
    (a new inode), never written in place; permissions 0666 & ~umask; nothing left."""
    m, d = work / "m.toml", work / "d.csv"
    target = work / "fit.json"
    target.write_text("old")
    inode = target.stat().st_ino
    old = os.umask(0o027)
    try:
        good(capsys, ["identify", m, d, "--option", "max_iter=2", "--output", target,
                      "--save-model", work / "fitted.toml"])
    finally:
        os.umask(old)
    assert json.loads(target.read_text())["method"] == "smoothing-ml"
    assert target.stat().st_ino != inode
    for p in (target, work / "fitted.toml"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o640, oct(p.stat().st_mode)
    good(capsys, ["simulate", "scalar-doublet", "--output", work / "new" / "deeper"])
    assert (work / "new" / "deeper" / "doublet.csv").is_file()
    assert not leftovers(work)


# -- 2. what used to end as "internal error" ----------------------------------------------

def test_deep_toml_nesting(capsys, work):
    for text in ("x = " + "[" * 50_000, "x = " + "{a = " * 50_000, "x = " + "[" * 40 +
                 "]" * 40):
        path = work / "deep.toml"
        path.write_text(text + "\n" + MODEL.read_text())
        bad(capsys, ["identify", path, work / "d.csv", "--output", work / "o.json"],
            "nesting", watch=[work / "o.json"], source=path)
        bad(capsys, ["simulate", path, "--output", work / "s"], "nesting",
            watch=[work / "s"], source=path)
        bad(capsys, ["bench", path, "--output", work / "b"], "nesting",
            watch=[work / "b"], source=path)
    (work / "fit.json").write_text("[" * 100_000)
    bad(capsys, ["validate", work / "m.toml", work / "fit.json", work / "d.csv"], "JSON",
        source=work / "fit.json")


HUGE = "1" + "0" * 309      # an integer ≥ 10^309: no float holds it


@pytest.mark.parametrize("old, new, field", [
    ("R = [[0.1]]", f"R = [[{HUGE}]]", "noise.R"),
    ("Gamma_u = [[1.0]]", f"Gamma_u = [[{HUGE}]]", "matrices.Gamma_u[0][0]"),
    ("a = { initial = 0.7", f"a = {{ initial = {HUGE}", "parameters.a.initial"),
    ("a = { initial = 0.7", f"a = {{ upper = {HUGE}, initial = 0.7", "parameters.a.upper"),
    ("a = { initial = 0.7", f"a = {{ lower = -{HUGE}, initial = 0.7", "parameters.a.lower"),
    ("dt = 1.0", f"dt = {HUGE}", "dt"),
    ("mean = [0.0]", f"mean = [{HUGE}]", "initial_state.mean"),
])
def test_integer_beyond_the_float_range(capsys, work, old, new, field):
    path = work / "big.toml"
    text = MODEL.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    bad(capsys, ["identify", path, work / "d.csv", "--output", work / "o.json"], field,
        watch=[work / "o.json"], source=path)


def test_bench_option_limits(capsys, tmp_path, monkeypatch):
    def no_work(*a, **k):
        pytest.fail("the campaign ran before the options were checked")
    monkeypatch.setattr(harness, "run_scenario", no_work)
    out = tmp_path / "out"
    base = ["bench", "scalar-doublet", "--quick", "--output", out]
    start = time.perf_counter()
    assert "at most" in bad(capsys, base + ["--seeds", "100000000"], "--seeds", watch=[out])
    assert time.perf_counter() - start < 5
    bad(capsys, base + ["--jobs", "100000"], "--jobs", watch=[out])
    bad(capsys, base + ["--jobs", "0"], "--jobs", watch=[out])
    bad(capsys, base + ["--seeds", "1_0"], "--seeds", watch=[out])
    monkeypatch.setattr(harness, "physical_memory", lambda: 2e9)   # a 2 GB machine
    line = bad(capsys, base + ["--seeds", "100000"], "--seeds", watch=[out])
    assert "GB" in line and "memory" in line
    for address in ("not a url", "tcp://host", "host:99999", "http://h:1", "h:"):
        bad(capsys, base + ["--dask", address], "--dask", watch=[out])
    assert not out.exists()


def test_dask_address_forms():
    pytest.importorskip("distributed")
    for ok in ("local", "tcp://127.0.0.1:8786", "tls://sched.example.org:8786",
               "localhost:8786", "[::1]:8786"):
        harness.check_dask(ok)
    for no in ("", "tcp://:8786", "tcp://h:0", "h:65536", "h 1:80", "tcp://h:80/x"):
        with pytest.raises(InputError, match="--dask"):
            harness.check_dask(no)


SIM_CASES = [
    ("samples = 31", 'samples = "abc"', "simulation.samples"),
    ("samples = 31", "samples = -5", "simulation.samples"),
    ("samples = 31", "samples = 0", "simulation.samples"),
    ("samples = 31", "samples = 1.5", "simulation.samples"),
    ("samples = 31", "samples = 100000000", "simulation.samples"),
    ("seed = 1\n", 'seed = "one"\n', "simulation.seed"),
    ("seed = 1\n", "seed = -1\n", "simulation.seed"),
    ("amplitude = 1.0", 'amplitude = "x"', "simulation.maneuvers[0].inputs.u.amplitude"),
    ("amplitude = 1.0", "amplitude = nan", "simulation.maneuvers[0].inputs.u.amplitude"),
    ("unmeasured = [0]", "unmeasured = [1000]", "simulation.unmeasured[0]"),
    ("unmeasured = [0]", "unmeasured = [-1]", "simulation.unmeasured[0]"),
    ("unmeasured = [0]", 'unmeasured = ["0"]', "simulation.unmeasured[0]"),
    ("unmeasured = [0]", "unmeasured = 0", "simulation.unmeasured"),
    ("initial_state = [0.0]\n", "initial_state = [0.0, 1.0]\n", "simulation.initial_state"),
    ("initial_state = [0.0]\n", 'initial_state = ["x"]\n', "simulation.initial_state[0]"),
    ("width = 10", "width = 0", "simulation.maneuvers[0].inputs.u.width"),
    ("width = 10", 'width = "wide"', "simulation.maneuvers[0].inputs.u.width"),
    ("width = 10", "widht = 10", "simulation.maneuvers[0].inputs.u.widht"),
    ('design = "doublet"', 'design = "wiggle"', "simulation.maneuvers[0].inputs.u.design"),
    ('name = "doublet"', 'name = "../evil"', "simulation.maneuvers[0].name"),
    ('name = "doublet"', 'name = ""', "simulation.maneuvers[0].name"),
    ('name = "doublet"', "name = 3", "simulation.maneuvers[0].name"),
    ("inputs = { u =", "inputs = { v =", "simulation.maneuvers[0].inputs.v"),
    ('name = "doublet"', 'name = "doublet"\nweight = -1', "simulation.maneuvers[0].weight"),
    ("samples = 31", "sample = 31", "simulation.sample"),
]


@pytest.mark.parametrize("old, new, field", SIM_CASES,
                         ids=[f"{c[2]}={c[1][:20]}" for c in SIM_CASES])
def test_scenario_fields_checked_before_anything_runs(capsys, tmp_path, old, new, field):
    text = SCALAR.read_text()
    assert old in text, old
    path = tmp_path / "sc.toml"
    path.write_text(text.replace(old, new, 1))
    out = tmp_path / "out"
    bad(capsys, ["simulate", path, "--output", out], field, watch=[out], source=path)
    bad(capsys, ["bench", path, "--quick", "--output", out], field, watch=[out], source=path)


def test_two_maneuvers_with_one_file_name(capsys, tmp_path):
    text = SCALAR.read_text()
    block = text[text.index("[[simulation.maneuvers]]"):text.index("[variants.correct-q]")]
    path = tmp_path / "sc.toml"
    path.write_text(text.replace(block, block + block))
    bad(capsys, ["simulate", path, "--output", tmp_path / "o"], "simulation.maneuvers[1].name",
        watch=[tmp_path / "o"])


# -- 3. simulate writes what identify reads --------------------------------------------------

def _scenario_with_dt(tmp_path, dt, samples=200, outputs=None):
    text = SCALAR.read_text().replace("dt = 1.0", f"dt = {dt!r}").replace(
        "samples = 31", f"samples = {samples}")
    if outputs:
        text = text.replace('outputs = ["z"]', f"outputs = [{json.dumps(outputs)}]")
    path = tmp_path / "sc.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("dt", [1 / 30, 1 / 50, 0.001])
def test_simulate_identify_round_trip(capsys, tmp_path, dt):
    path = _scenario_with_dt(tmp_path, dt)
    good(capsys, ["simulate", path, "--output", tmp_path / "sim"])
    csv_path = tmp_path / "sim" / "doublet.csv"
    with open(csv_path) as fh:
        rows = list(csv.reader(fh))
    t = np.array([float(r[0]) for r in rows[1:]])
    assert np.max(np.abs(t - np.arange(t.size) * dt)) <= 1e-12 * max(t.size * dt, 1.0)
    out, _ = good(capsys, ["identify", tmp_path / "sim" / "model.toml", csv_path,
                           "--option", "max_iter=1"])
    assert set(json.loads(out)["parameters"]) == {"a", "h"}
    man = read_csv(csv_path, load_model(tmp_path / "sim" / "model.toml"))   # exactly
    sim = find_scenario(str(path)).simulate(None, raw=True).maneuvers[0]
    assert np.array_equal(man.u, sim.u) and np.array_equal(man.mask, sim.mask)
    assert np.array_equal(man.z[man.mask], sim.z[sim.mask])


def test_names_that_need_quoting_round_trip(capsys, tmp_path):
    path = _scenario_with_dt(tmp_path, 0.02, outputs='z, "the" one')
    good(capsys, ["simulate", path, "--output", tmp_path / "sim"])
    head = (tmp_path / "sim" / "doublet.csv").read_text().splitlines()[0]
    assert head == 'time,u,"z, ""the"" one"'
    good(capsys, ["identify", tmp_path / "sim" / "model.toml",
                  tmp_path / "sim" / "doublet.csv", "--option", "max_iter=1"])


def test_two_million_samples_at_one_kilohertz(tmp_path):
    """The time column t_k = k·dt written exactly and read back within tolerance for
    N = 2·10⁶ (writer and reader only)."""
    model = model_from_dict({"dt": 0.001, "states": ["x"], "outputs": ["z"],
                             "matrices": {"Phi": [["a"]], "H": [[1.0]]},
                             "noise": {"R": [[0.1]]}, "parameters": {"a": {"initial": 0.5}}})
    N = 2_000_000
    z = np.sin(np.arange(N) * 1e-3)[:, None]
    z[::1000] = np.nan
    path = tmp_path / "long.csv"
    present = np.isfinite(z)
    write_csv(path, model, Maneuver(np.zeros((N, 0)), np.where(present, z, 0.0), present))
    man = read_csv(path, model)
    assert man.N == N and np.array_equal(man.mask[:, 0], np.isfinite(z[:, 0]))
    assert np.array_equal(man.z[man.mask], z[np.isfinite(z)])
    with open(path) as fh:
        last = fh.read().rsplit("\n", 2)[-2]
    assert last.split(",")[0] == "1999.999"


def test_time_tolerance_rounded_stamps_and_drift(capsys, tmp_path):
    """|Δt − dt| ≤ 0.05·dt per step and |t_k − t_0 − k·dt| ≤ 0.5·dt: millisecond-rounded
    30 Hz and 50 Hz stamps pass; a missing sample, a wrong rate or a drifting clock not."""
    for hz in (30, 50):
        t = np.round(np.arange(20_000) / hz, 3)
        check_time("f.csv", t, 1 / hz)
        check_time("f.csv", t + 1234.567, 1 / hz)
    dt = 1 / 30
    with pytest.raises(InputError, match="time: step"):
        check_time("f.csv", np.delete(np.arange(100) * dt, 50), dt)     # a sample missing
    with pytest.raises(InputError, match="drift"):
        check_time("f.csv", np.arange(200) * dt * 1.02, dt)              # 2 % fast clock
    with pytest.raises(InputError, match="time: step"):
        check_time("f.csv", np.arange(10) * 1 / 25, dt)                  # 25 Hz, not 30
    assert exact_times(0.0, 0.05, 4) == ["0", "0.05", "0.1", "0.15"]
    assert exact_times(0.0, 1 / 30, 3)[-1] == "0.06666666666666666"
    # through the command line: a CSV of millisecond-rounded 50 Hz stamps identifies
    model = tmp_path / "m.toml"
    model.write_text(MODEL.read_text().replace("dt = 1.0", "dt = 0.02"))
    rows = DATA.read_text().splitlines()
    lines = [rows[0]] + [f"{round(k * 0.02, 3)}," + r.split(",", 1)[1]
                         for k, r in enumerate(rows[1:])]
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    good(capsys, ["identify", model, tmp_path / "d.csv", "--option", "max_iter=1"])
    lines[20] = "0.4," + lines[20].split(",", 1)[1]                     # a repeated stamp
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    bad(capsys, ["identify", model, tmp_path / "d.csv"], "time", source=tmp_path / "d.csv")


# -- 5. expressions and numbers --------------------------------------------------------------

def _scalar_doc(**edits):
    """The scalar scenario's model document with its H entry and a's table replaced."""
    doc = json.loads(json.dumps(find_scenario("scalar-doublet").doc))
    for key in ("simulation", "variants", "bench"):
        doc.pop(key)
    for k, v in edits.items():
        if k == "H":
            doc["matrices"]["H"] = [[v]]
        else:
            doc["parameters"][k] = v
    return doc


@pytest.mark.parametrize("method", ["smoothing-id", "output-error", "smoothing-ml",
                                    "filter-error-ml", "statsmodels-ml"])
def test_expression_singular_on_a_bound_is_a_rejected_trial_point(capsys, tmp_path,
                                                                  monkeypatch, method):
    """h + 0.001·a/(0.85 − a) with upper = 0.85 on a: the searches try a = 0.85, where the
    entry divides by zero; that trial point is rejected and the fit goes on (exit 0)."""
    doc = _scalar_doc(H="h + 0.001*a/(0.85 - a)",
                      a={"initial": 0.7, "true": 0.9, "upper": 0.85})
    path = tmp_path / "m.toml"
    path.write_text(toml_dumps(doc))
    rejected = []
    real = Model.evaluate

    def counting(self, theta):
        try:
            return real(self, theta)
        except EvaluationError:
            rejected.append(float(theta[0]))
            raise
    monkeypatch.setattr(Model, "evaluate", counting)
    out, _ = good(capsys, ["identify", path, DATA, "--method", method])
    fit = json.loads(out)
    a = fit["parameters"]["a"]["estimate"]
    assert a is not None and math.isfinite(a) and a <= 0.85
    assert rejected and all(r == pytest.approx(0.85) for r in rejected)


def test_long_expression_is_quoted_short(capsys, work):
    for body in ("h+" + "@" * 100_000, "h+" + "1" * 1900, "(" * 70 + "h" + ")" * 70,
                 "h*" + "x" * 100_000):
        path = work / "long.toml"
        path.write_text(toml_dumps(_scalar_doc(H=body)))
        line = bad(capsys, ["identify", path, work / "d.csv"], "matrices.H[0][0]",
                   source=path)
        assert body[:81] not in line and len(line) < 400, line


@pytest.mark.parametrize("entry, what", [
    ("h*1_0", "malformed number"), ("h*\u0661", "ASCII"), ("2h", "malformed number"),
    ("h*\u00a02", "ASCII"), ("nan", "'nan'"), ("-NaN*h", "'NaN'"), ("h*inf", "'inf'"),
    ("h*1e400", "not finite"),
])
def test_expression_numbers_are_ascii_and_finite(capsys, work, entry, what):
    path = work / "e.toml"
    path.write_text(toml_dumps(_scalar_doc(H=entry)))
    assert what in bad(capsys, ["identify", path, work / "d.csv", "--output",
                                work / "o.json"], "matrices.H[0][0]", watch=[work / "o.json"])


@pytest.mark.parametrize("old, new, field", [
    ("R = [[0.1]]", "R = [[nan]]", "noise.R"),
    ("R = [[0.1]]", "R = [[-nan]]", "noise.R"),
    ("R = [[0.1]]", "R = [[+nan]]", "noise.R"),
    ("R = [[0.1]]", 'R = [["nan"]]', "noise.R[0][0]"),
    ("Gamma_u = [[1.0]]", "Gamma_u = [[nan]]", "matrices.Gamma_u[0][0]"),
    ("a = { initial = 0.7", "a = { initial = nan", "parameters.a.initial"),
    ("a = { initial = 0.7", "a = { lower = nan, initial = 0.7", "parameters.a.lower"),
    ("a = { initial = 0.7", "a = { upper = -nan, initial = 0.7", "parameters.a.upper"),
    ("mean = [0.0]", "mean = [nan]", "initial_state.mean"),
    ("dt = 1.0", "dt = nan", "dt"),
])
def test_nan_in_model_files_is_refused(capsys, work, old, new, field):
    text = MODEL.read_text()
    assert old in text
    path = work / "n.toml"
    path.write_text(text.replace(old, new, 1))
    bad(capsys, ["identify", path, work / "d.csv", "--output", work / "o.json"], field,
        watch=[work / "o.json"], source=path)


# a misspelled key or word: the message names it (the field is the key itself) and, when
# one is near, the word that was meant (audit_user item 9)
MISSPELLED = [
    ('covariance = [[0.0]]', 'covariance = "difuse"', "initial_state.covariance",
     "got 'difuse'; did you mean 'diffuse'?"),
    ('covariance = [[0.0]]', 'covariance = "none"', "initial_state.covariance",
     'must be "diffuse", { diag = [...] } or a 1x1 matrix'),
    ("R = [[0.1]]", "r = [[0.1]]", "noise.r", "unknown key (known: Q, R); did you mean 'R'?"),
    ("R = [[0.1]]", "R = [[0.1]]\nS = [[0.1]]", "noise.S", "unknown key (known: Q, R)"),
    ("R = [[0.1]]", "R = { dig = [0.1] }", "noise.R.dig", "unknown key; did you mean 'diag'?"),
    ('covariance = [[0.0]]', 'covariance = { diag = [1.0], scale = 2 }',
     "initial_state.covariance.scale", "unknown key"),
    ("mean = [0.0]", "maen = [0.0]", "initial_state.maen",
     "unknown key (known: covariance, mean); did you mean 'mean'?"),
    ("a = { initial = 0.7", "a = { intial = 0.7", "parameters.a.intial",
     "unknown key (known: initial, lower, prior_mean, prior_std, true, upper); did you mean "
     "'initial'?"),
    ("a = { initial = 0.7", "a = { prior_sd = 1.0, initial = 0.7", "parameters.a.prior_sd",
     "did you mean 'prior_std'?"),
    ("a = { initial = 0.7, true = 0.9 }", "a = { true = 0.9 }", "parameters.a.initial",
     "missing (the start value"),
    ('Phi = [["a"]]', 'Phi = [["aa"]]', "matrices.Phi[0][0]",
     "parameter 'aa' is not declared; did you mean 'a'?"),
    ('H = [["h"]]', 'Hh = [["h"]]', "matrices.Hh", "did you mean 'H'?"),
    ('name = "scalar-doublet"', 'nmae = "scalar-doublet"', "nmae",
     "unknown key; did you mean 'name'?"),
    ('states = ["x"]', 'states = ["x"]\ndelay = { uu = 1 }', "delay.uu",
     "not an input of the model; did you mean 'u'?"),
]


@pytest.mark.parametrize("old, new, field, words", MISSPELLED,
                         ids=[c[2] for c in MISSPELLED])
def test_misspelled_keys_and_words_are_named(capsys, work, old, new, field, words):
    text = MODEL.read_text()
    assert old in text
    path = work / "typo.toml"
    path.write_text(text.replace(old, new, 1))
    line = bad(capsys, ["identify", path, work / "d.csv", "--output", work / "o.json"], field,
               watch=[work / "o.json"], source=path)
    assert f"{path}: {field}: " in line and words in line, line
    if "did you mean" not in words:
        assert "did you mean" not in line, line


@pytest.mark.parametrize("sep, what", [(";", "semicolons"), ("\t", "tabs")])
def test_a_csv_file_not_separated_by_commas_is_said_so(capsys, work, sep, what):
    """A file written with another separator: one column whose name holds them all; the
    message says the file is not comma-separated (it was "z: column missing")."""
    path = work / "semi.csv"
    path.write_text(DATA.read_text().replace(",", sep))
    line = bad(capsys, ["identify", work / "m.toml", path, "--output", work / "o.json"],
               "header", watch=[work / "o.json"], source=path)
    assert "header: not comma-separated: the header 'time" in line, line
    assert f"one column with {what} in it" in line and "column missing" not in line, line


def _with_cell(row, col, value):
    lines = DATA.read_text().splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("spelling", ["nan", "NaN", "NAN", "-nan", "+nan", "-NaN", " nan "])
def test_nan_is_one_rule_for_every_spelling(capsys, work, spelling):
    """Missing in an output cell, refused in an input or time cell."""
    d = work / "d.csv"
    d.write_text(_with_cell(5, 2, spelling))
    man = read_csv(d, load_model(MODEL))
    assert not man.mask[4, 0] and man.mask[5, 0]
    good(capsys, ["identify", work / "m.toml", d, "--option", "max_iter=1"])
    d.write_text(_with_cell(5, 1, spelling))
    bad(capsys, ["identify", work / "m.toml", d, "--output", work / "o.json"], "u",
        watch=[work / "o.json"], source=d)
    d.write_text(_with_cell(5, 0, spelling))
    bad(capsys, ["identify", work / "m.toml", d], "time", source=d)


@pytest.mark.parametrize("cell, what", [
    ("1_0", "ASCII"), ("\u0661\u0662", "ASCII"), ("\u06f3", "ASCII"), ("1\u00a0", "ASCII"),
    ("inf", "not finite"), ("-Infinity", "not finite"), ("0x10", "not a number"),
    ("1e300", "too large"), ("--1", "not a number"),
])
@pytest.mark.parametrize("col, field", [(1, "u"), (2, "z")])
def test_csv_numbers_are_ascii_finite_and_bounded(capsys, work, cell, what, col, field):
    d = work / "d.csv"
    d.write_text(_with_cell(5, col, cell))
    line = bad(capsys, ["identify", work / "m.toml", d, "--output", work / "o.json"],
               f"{field}: row 6", watch=[work / "o.json"], source=d)
    assert what in line


def test_overflow_in_the_data_is_blamed_on_the_data_file(capsys, work):
    """1e300 in a cell: the data file and its column, not the model's parameters — at
    load time; a value the loader accepts but that still overflows the cost (a tiny R)
    is found by the start-value check and blamed on the file too."""
    d = work / "d.csv"
    d.write_text(_with_cell(5, 2, "1e300"))
    line = bad(capsys, ["identify", work / "m.toml", d], "z", source=d)
    assert "parameters" not in line
    tiny = work / "tiny.toml"
    tiny.write_text(MODEL.read_text().replace("R = [[0.1]]", "R = [[1e-300]]"))
    d.write_text(_with_cell(5, 2, "1e90"))
    line = bad(capsys, ["identify", tiny, d, "--method", "smoothing-id", "--output",
                        work / "o.json"], "z",
               watch=[work / "o.json"], source=d)
    assert "overflows" in line and "parameters" not in line
    unstable = work / "unstable.toml"        # the model's fault stays the model's
    unstable.write_text(MODEL.read_text().replace('Phi = [["a"]]', 'Phi = [["a*1e200"]]'))
    bad(capsys, ["identify", unstable, DATA], "parameters", source=unstable)


def test_control_characters_never_break_the_one_line(capsys, tmp_path):
    odd = tmp_path / "a\nb.csv"
    bad(capsys, ["identify", MODEL, odd], "b.csv")
    text = MODEL.read_text().replace('outputs = ["z"]', 'outputs = ["z\\nq"]')
    (tmp_path / "m.toml").write_text(text)
    bad(capsys, ["identify", tmp_path / "m.toml", DATA], "outputs")


NO_NOISE_DIFFUSE = """time = "discrete"
dt = 0.02
states = ["x0", "x1"]
outputs = ["y", "z"]

[matrices]
Phi = [["a - 1", 0.0], ["-1/b", "a*b"]]
H = [["b", 0.0], [1.0, "a"]]

[noise]
R = { diag = [0.1, 0.1] }

[parameters]
a = { initial = 0.0 }
b = { initial = 1.0 }
"""


def _two_output_data(path, inputs=False):
    k = np.arange(40)
    head = "time,u,y,z" if inputs else "time,y,z"
    rows = [head] + [f"{t}," + (f"{np.sign(np.sin(i / 4)):.1f}," if inputs else "")
                     + f"{np.sin(0.3 * i):.6f},{np.cos(0.2 * i):.6f}"
                     for i, t in zip(k.tolist(), exact_times(0.0, 1.0 if inputs else 0.02,
                                                             40))]
    path.write_text("\n".join(rows) + "\n")


def test_cost_without_gradient_at_the_start_is_an_input_error(capsys, tmp_path):
    """smoothing-ml's quasi-Newton driver met an infinite start cost without a gradient
    (TypeError, exit 1): the start-value check now says so (exit 2, the model's
    parameters)."""
    model = tmp_path / "m.toml"
    model.write_text(NO_NOISE_DIFFUSE)
    _two_output_data(tmp_path / "d.csv")
    bad(capsys, ["identify", model, tmp_path / "d.csv", "--method", "smoothing-ml",
                 "--option", "max_iter=2", "--output", tmp_path / "o.json"], "parameters",
        watch=[tmp_path / "o.json"], source=model)


CURVATURE_OVERFLOW = """time = "discrete"
states = ["x0", "x1"]
inputs = ["u"]
outputs = ["y", "z"]
noises = ["w"]

[matrices]
Phi = [["0.5*a", "(a + b)/2"], [1.0, -1]]
H = [["b", "a"], [-1, 0.0]]
Gamma_u = [["a+1"], [2]]
Gamma_w = [["-1/b"], ["a+1"]]

[noise]
R = { diag = [0.1, 1e-300] }
Q = [[1.0]]

[parameters]
a = { initial = 0.9, lower = -1.0, upper = 0.95 }
b = { initial = 0.001 }
"""


def test_finite_cost_with_overflowing_curvature(capsys, tmp_path):
    """A finite cost (4e270) whose curvature overflows: the driver says it cannot step."""
    model = tmp_path / "m.toml"
    model.write_text(CURVATURE_OVERFLOW)
    _two_output_data(tmp_path / "d.csv", inputs=True)
    code = main(["identify", str(model), str(tmp_path / "d.csv"), "--option", "max_iter=2"])
    err = capsys.readouterr().err
    assert code in (0, 2) and "internal error" not in err, err


# -- 6. large problems ------------------------------------------------------------------

def _many_parameters(n):
    states = [f"x{i}" for i in range(n)]
    return {"states": states, "inputs": ["u"], "outputs": ["z"],
            "matrices": {"Phi": [[f"0.001*p{i}_{j}" for j in range(n)] for i in range(n)],
                         "Gamma_u": [[1.0] for _ in range(n)], "H": [[1.0] * n]},
            "noise": {"R": [[0.1]]},
            "parameters": {f"p{i}_{j}": {"initial": 0.1} for i in range(n) for j in range(n)}}


def test_ten_thousand_parameters_refused_in_under_a_second(capsys, tmp_path):
    path = tmp_path / "p10k.toml"
    path.write_text(toml_dumps(_many_parameters(100)))
    start = time.perf_counter()
    line = bad(capsys, ["identify", path, DATA, "--output", tmp_path / "o.json"],
               "parameters", watch=[tmp_path / "o.json"], source=path)
    assert time.perf_counter() - start < 1.0
    assert "10000 parameters: at most 2000" in line
    doc = _many_parameters(1)
    doc["states"] = [f"x{i}" for i in range(300)]
    path.write_text(toml_dumps(doc))
    bad(capsys, ["identify", path, DATA], "states", source=path)


# -- 7. property tests ------------------------------------------------------------------

SIGNALS = ["z", "y", "z,1", 'q"t', "alpha m", "é"]       # valid output names (csv-quoted)
BAD_CELLS = ["", " ", "nan", "-nan", "+NaN", "inf", "1_0", "\u0661", "1e300", "1e90", "abc",
             " 2 ", "0x1", "1e", "--1", "1,5", "\x00", "-Infinity", "1e-320"]
GOOD_ENTRIES = [0.0, 1.0, -0.5, 0.25, 2, -1, "a", "-a", "a*b", "b/a", "a+1", "0.5*b - a",
                "1/(a-0.5)", "(a + b)/2", "-1/b"]
BAD_ENTRIES = [math.nan, math.inf, 10 ** 400, True, "nan", "2a", "a**2", "(a", "b*\u0661",
               "1_0*a", "c", "", "a" * 3000, [1.0]]


def _corruptions(doc, rnd):
    """Ways to spoil a valid model document, one each."""
    n = len(doc["states"])
    key = "Phi" if doc["time"] == "discrete" else "A"
    pick = rnd.choice
    return [
        lambda d: d.update(time="sampled"),
        lambda d: d.update(dt=pick([0.0, -1.0, math.nan, 10 ** 400, "1"])),
        lambda d: d.update(states=d["states"] + d["states"][:1]),
        lambda d: d.update(outputs=d["outputs"] + [pick(["", " z", "time", "u\n", 3,
                                                         d["outputs"][0]])]),
        lambda d: d["matrices"][key][0].__setitem__(0, pick(BAD_ENTRIES)),
        lambda d: d["matrices"]["H"][0].__setitem__(0, pick(BAD_ENTRIES)),
        lambda d: d["matrices"][key].append([0.0] * n),
        lambda d: d["noise"].pop("R"),
        lambda d: d["noise"].update(R={"diag": [pick([-0.1, 0.0, math.nan, "r"])]
                                       * len(d["outputs"])}),
        lambda d: d["parameters"]["a"].update(initial=pick([math.nan, math.inf, "x",
                                                             10 ** 400])),
        lambda d: d["parameters"]["a"].update(lower=2.0),
        lambda d: d["parameters"].update(nan={"initial": 0.0}),
        lambda d: d["parameters"].update(c={"initial": 0.0}),
        lambda d: d.update(colour=1),
        lambda d: d.update(initial_state={"mean": [0.0] * (n + 1)}),
        lambda d: d.update(initial_state={"mean": [0.0] * n,
                                          "covariance": [[-1.0] * n] * n}),
        lambda d: d.update(delay={"u": pick([-1, 1.5, 10 ** 6, 2])}),
        lambda d: d.update(data={"detrend": pick(["mean", "linear", "quadratic"])}),
    ]


@st.composite
def model_docs(draw):
    """A valid model document (1–2 states, 0–1 inputs, 1–2 outputs, 0–1 noises, discrete or
    continuous, entries numbers or expressions in a and b), then, one time in two, one
    corruption from :func:`_corruptions`. Choices come from a hypothesis-controlled
    Random (uniform; its seed reproduces a failure)."""
    rnd = draw(st.randoms(use_true_random=True))
    pick = rnd.choice
    n = rnd.randint(1, 2)
    inputs = pick([[], ["u"], ["u v"]])
    outputs = rnd.sample(SIGNALS, rnd.randint(1, 2))
    noises = pick([[], ["w"]])
    m, nu, q = len(outputs), len(inputs), len(noises)
    time_ = pick(["discrete", "continuous"])

    def mat(r, c):
        return [[pick(GOOD_ENTRIES) for _ in range(c)] for _ in range(r)]
    a, b, c = ("Phi", "Gamma_u", "Gamma_w") if time_ == "discrete" else ("A", "B", "B_w")
    doc = {"time": time_, "dt": pick([1.0, 0.02, 1 / 30]),
           "states": [f"x{i}" for i in range(n)], "inputs": inputs, "outputs": outputs,
           "noises": noises, "matrices": {a: mat(n, n), "H": mat(m, n)}}
    doc["matrices"][a][0][0] = pick(["a", "0.5*a", "-a", "a - 1"])
    doc["matrices"]["H"][0][0] = pick(["b", "b*b", "1 + b"])
    if nu:
        doc["matrices"][b] = mat(n, nu)
    if q:
        doc["matrices"][c] = mat(n, q)
    doc["noise"] = {"R": {"diag": [pick([0.1, 0.1, 1.0, 1e-6, 1e300]) for _ in range(m)]}}
    if q:
        doc["noise"]["Q"] = [[pick([0.01, 1.0])]]
    doc["parameters"] = {"a": {"initial": pick([0.5, 0.9, -0.3, 0.0])},
                         "b": {"initial": pick([1.0, 0.3, -2.0, 1e-3])}}
    if rnd.random() < 0.3:
        doc["parameters"]["a"].update(lower=-1.0, upper=pick([0.95, 1.0]))
    if rnd.random() < 0.5:
        doc["initial_state"] = {"mean": [0.0] * n, "covariance": pick(
            ["diffuse", [[0.0] * n for _ in range(n)],
             [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]])}
    if rnd.random() < 0.4:
        pick(_corruptions(doc, rnd))(doc)
    return doc


@st.composite
def csv_texts(draw, doc):
    """Columns as the model names them (any order, a ``time`` column consistent with dt
    or not, an extra column), 0–60 rows of plain numbers with missing, malformed, huge
    and non-ASCII cells mixed in, a ragged row now and then; sometimes a broken file."""
    rnd = draw(st.randoms(use_true_random=True))
    names = [x for x in list(doc.get("inputs", [])) + list(doc.get("outputs", []))
             if isinstance(x, str)]
    cols = list(dict.fromkeys(names))
    if rnd.random() < 0.7:
        cols = ["time"] + [x for x in cols if x != "time"]
    rnd.shuffle(cols)
    if rnd.random() < 0.1:
        cols.append(rnd.choice(["extra", "u", "z", ""]))
    if rnd.random() < 0.05 and cols:
        cols.pop()                                              # a column missing
    dt = doc["dt"] if isinstance(doc.get("dt"), float) else 1.0
    bad_cell = rnd.choice([0.0, 0.003, 0.03])                  # how spoilt the cells are
    rows = []
    for k in range(rnd.randint(0, 60)):
        row = [rnd.choice(BAD_CELLS) if rnd.random() < bad_cell else
               repr(round(rnd.gauss(0, 1), rnd.randint(1, 17))) for _ in cols]
        if "time" in cols:
            row[cols.index("time")] = repr(k * dt) if rnd.random() > 0.01 else "0.5"
        if rnd.random() < 0.15 and row:                      # a missing measurement
            row[rnd.randrange(len(row))] = rnd.choice(["", "nan", "-nan", "NaN"])
        if rnd.random() < 0.005:
            row = row[:-1]                                       # a ragged row
        rows.append(row)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    writer.writerows(rows)
    text = buf.getvalue()
    if rnd.random() < 0.05:
        text = rnd.choice(["", "\n\n", "\ufeff" + text, text.replace(",", ";"),
                           text[: len(text) // 2], text.replace("\n", "\r\n")])
    return text


METHODS = ["smoothing-id", "smoothing-id", "smoothing-ml", "output-error", "filter-error-ml",
           "augmented-smoother"]


def _run(argv):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main([str(a) for a in argv])
    return code, err.getvalue()


def _contract(code, err, target, folder):
    assert code in (0, 2), err
    assert "Traceback" not in err and "internal error" not in err, err
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and err.startswith("idbench: error: "), err
        assert not Path(target).exists()
    assert not leftovers(folder)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.data())
def test_property_identify_exits_0_or_2(data):
    """Generated model files (shapes, names, entries, start values, noise) and CSV files
    (columns, numbers, missing and malformed cells, ragged rows): identify exits 0 or 2,
    never 1, never a traceback; on exit 2 nothing written."""
    doc = data.draw(model_docs())
    text = toml_dumps(doc)
    rnd = data.draw(st.randoms(use_true_random=True))
    if rnd.random() < 0.05:
        lines = text.splitlines()
        del lines[rnd.randrange(len(lines))]                       # a line lost
        text = "\n".join(lines) + "\n"
    csv_text = data.draw(csv_texts(doc))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "m.toml").write_text(text)
        (tmp / "d.csv").write_text(csv_text)
        target = tmp / "fit.json"
        method = rnd.choice(METHODS)
        code, err = _run(["identify", tmp / "m.toml", tmp / "d.csv", "--method", method,
                          "--option", "max_iter=2", "--output", target])
        _contract(code, err, target, tmp)
        if code == 0:
            assert json.loads(target.read_text())["method"] == method


BAD_VALUES = [0, -3, 10 ** 8, 1.5, "abc", True, [], [0], [1000], [0.0, 1.0], ["x"], {},
              math.nan, math.inf, 10 ** 400, "../x", ""]
DESIGNS = {"doublet": {"width": 5}, "3211": {"width": 2}, "step": {}, "pulse": {"width": 3},
           "sweep": {"f0": 0.01, "f1": 0.2}, "random-steps": {"width": 4, "seed": 2},
           "values": {"values": [1.0, -1.0, 0.5]}, "zero": {}}


@st.composite
def simulation_tables(draw):
    """A valid [simulation] table (seed, samples, initial state, unmeasured samples, 0–2
    maneuvers with names, weights and an input design with its own keys), then, one time
    in two, one key set to a bad value (wrong type, out of range, wrong length, a path as
    a name, an unknown key or design)."""
    rnd = draw(st.randoms(use_true_random=True))
    N = rnd.randint(1, 80)
    sim = {"seed": rnd.randint(0, 5), "samples": N, "initial_state": [rnd.uniform(-1, 1)]}
    if rnd.random() < 0.3:
        sim["unmeasured"] = sorted(rnd.sample(range(N), min(N, rnd.randint(0, 3))))
    mans = []
    for j in range(rnd.randint(0, 2)):
        kind = rnd.choice(list(DESIGNS))
        design = {"design": kind, "amplitude": rnd.uniform(-2, 2),
                  "start": rnd.randint(0, N + 5), **DESIGNS[kind]}
        man = {"name": f"m{j}", "inputs": {"u": design}}
        if rnd.random() < 0.5:
            man["samples"] = rnd.randint(1, 80)
        if rnd.random() < 0.3:
            man["weight"] = rnd.uniform(0.1, 2)
        mans.append(man)
    if mans:
        sim["maneuvers"] = mans
    if rnd.random() < 0.5:                  # one spoilt field
        where = rnd.choice(["sim", "man", "design"] if mans else ["sim"])
        value = rnd.choice(BAD_VALUES)
        if where == "sim":
            sim[rnd.choice(["seed", "samples", "initial_state", "unmeasured", "bogus"])] = value
        elif where == "man":
            man = rnd.choice(mans)
            man[rnd.choice(["name", "samples", "initial_state", "unmeasured", "weight",
                            "inputs", "colour"])] = value
        else:
            design = rnd.choice(mans)["inputs"]["u"]
            design[rnd.choice(["design", "amplitude", "width", "start", "seed", "f0",
                               "values", "colour"])] = value
    return sim


def toml_dumps_deep(doc):
    """TOML of a scenario document with [[simulation.maneuvers]] (toml_dumps writes one
    level of tables)."""
    from idbench.simulate import _key, _value
    sim = dict(doc.pop("simulation"))
    mans = sim.pop("maneuvers", None)
    lines = [toml_dumps({k: v for k, v in doc.items() if k not in ("variants", "bench")}),
             "[simulation]"]
    lines += [f"{_key(k)} = {_value(v)}" for k, v in sim.items()]
    for man in mans or []:
        lines.append("[[simulation.maneuvers]]")
        lines += [f"{_key(k)} = {_value(v)}" for k, v in man.items()]
    return "\n".join(lines) + "\n"


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(simulation_tables())
def test_property_simulate_exits_0_or_2(sim):
    """Generated [simulation] tables (types, ranges, lengths, names, designs): simulate
    exits 0 or 2, never 1; on exit 2 nothing written."""
    doc = json.loads(json.dumps(find_scenario("scalar-doublet").doc))
    doc["simulation"] = sim
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "sc.toml").write_text(toml_dumps_deep(doc))
        target = tmp / "out"
        code, err = _run(["simulate", tmp / "sc.toml", "--output", target])
        _contract(code, err, target, tmp)
        if code == 0:
            assert (target / "model.toml").is_file()


def test_closed_stdout_is_not_an_internal_error():
    """`idbench identify … | head`: the reader went away; exit 141 quietly (no 'internal
    error: BrokenPipeError')."""
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "idbench.cli", "identify", str(MODEL),
                             str(DATA), "--option", "max_iter=1"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                      # nobody reads: the first write fails
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 141, err
    assert "internal error" not in err and "Traceback" not in err, err
