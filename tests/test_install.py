"""A non-editable install ships the methods, the scenarios and the paper's reference numbers.

The wheel is built from the checkout and installed into a fresh virtual environment; the
dependencies (numpy, scipy, …) come from the test's own environment through a path file,
so that nothing is downloaded, but idbench itself is only the wheel's copy. Then, from a
folder outside the source tree, `idbench list` must show every shipped method and scenario
and a three-seed bench of the scalar scenario must run.
"""
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_METHODS = ("smoothing-id", "filter-error-ml", "augmented-smoother", "output-error",
                   "equation-error", "em", "statsmodels-ml")
SHIPPED_SCENARIOS = ("scalar-doublet", "scalar-multi", "bo105-3211")


def _run(argv, cwd, env=None):
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    build = _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w",
                  str(tmp / "dist"), str(ROOT)], cwd=tmp)
    assert build.returncode == 0, build.stderr
    wheel, = (tmp / "dist").glob("idbench-*.whl")
    venv = tmp / "venv"
    assert _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp).returncode == 0
    py = venv / "bin" / "python"
    inst = _run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                 str(wheel)], cwd=tmp)
    assert inst.returncode == 0, inst.stderr
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp).stdout.strip())
    (site / "zz_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "IDBENCH_METHODS")}
    return venv, work, env


def test_the_wheel_is_what_runs(installed):
    venv, work, env = installed
    out = _run([str(venv / "bin" / "python"), "-c", "import idbench; print(idbench.__file__)"],
               cwd=work, env=env)
    assert out.returncode == 0, out.stderr
    assert str(venv) in out.stdout and str(ROOT) not in out.stdout


def test_list_shows_every_shipped_method_and_scenario(installed):
    venv, work, env = installed
    out = _run([str(venv / "bin" / "idbench"), "list"], cwd=work, env=env)
    assert out.returncode == 0, out.stderr
    for name in SHIPPED_METHODS:
        assert f"method {name}\t" in out.stdout
    for name in SHIPPED_SCENARIOS:
        assert f"scenario {name}" in out.stdout


def test_a_three_seed_bench_runs_outside_the_source_tree(installed):
    venv, work, env = installed
    out = _run([str(venv / "bin" / "idbench"), "bench", "scalar-doublet", "--seeds", "3",
                "--output", "res"], cwd=work, env=env)
    assert out.returncode == 0, out.stderr
    runs = (work / "res" / "runs.csv").read_text().splitlines()
    assert runs[0].startswith("scenario,variant,method,seed")
    seeds = {line.split(",")[3] for line in runs[1:]}
    assert len(seeds) == 3 and len(runs) - 1 == 3 * 2 * 6    # seeds × variants × methods
