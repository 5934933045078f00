"""No cold CLI starts: `idbench list`, `--help` and `--version` import no engine (numba,
scipy, statsmodels, matplotlib, dask, pandas, jax) — method modules import the engine
inside the functions that run it —, yet list every method with its summary and options;
`identify` imports no plotting, dataframe or cluster library. Structural checks (which
modules a fresh process imported), no timing."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from idbench.method import COMMON_OPTIONS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "scalar"
ENGINE = ("numba", "scipy", "statsmodels", "matplotlib", "dask", "pandas", "jax",
          "idbench.kernels", "idbench.smoother", "idbench.likelihood", "idbench.tangent",
          "idbench.filtering", "idbench.filter_ml", "idbench.adjoint", "idbench.model")
PLOTS_FRAMES_CLUSTERS = ("statsmodels", "matplotlib", "dask", "pandas", "jax")
SCRIPT = """
import json, sys

importers = {}


class Who:
    \"\"\"Records, for every module imported, the module whose code imported it.\"\"\"
    def find_spec(self, name, path=None, target=None):
        f = sys._getframe(1)
        while f is not None and f.f_globals.get("__name__", "").startswith("importlib"):
            f = f.f_back
        importers.setdefault(name, f.f_globals.get("__name__", "?") if f else "?")


sys.meta_path.insert(0, Who())
import idbench.cli
code = idbench.cli.main(sys.argv[2:])
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "modules": sorted(sys.modules), "importers": importers}, f)
"""


def run_cli(tmp_path, *argv):
    """A fresh interpreter runs idbench.cli.main(argv): (exit code, stdout, the modules it
    imported, {module: the module that imported it})."""
    env = {k: v for k, v in os.environ.items() if k != "IDBENCH_METHODS"}
    report = tmp_path / "modules.json"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(report), *map(str, argv)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert report.exists(), proc.stderr[-2000:]
    doc = json.loads(report.read_text())
    return doc["code"], proc.stdout, set(doc["modules"]), doc["importers"]


def chain(importers, name):
    """``name`` <- the module that imported it <- … (as far as the record goes)."""
    out = [name]
    while out[-1] in importers and importers[out[-1]] not in out and len(out) < 12:
        out.append(importers[out[-1]])
    return " <- ".join(out)


def heavy(modules, names):
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def assert_lean(modules, importers, names):
    found = heavy(modules, names)
    first = [m for m in found if importers.get(m) not in found]   # where they came in
    assert not found, "imported: " + "; ".join(chain(importers, m) for m in
                                               (first or found)[:4])


@pytest.mark.parametrize("argv", [["list"], ["--help"], ["--version"], ["identify", "--help"],
                                  ["bench", "--help"], ["simulate", "--help"],
                                  ["validate", "--help"]])
def test_list_and_help_import_no_engine(tmp_path, argv):
    code, out, modules, importers = run_cli(tmp_path, *argv)
    assert code == 0 and out.strip()
    if argv[0] in ("list", "identify", "bench"):     # these load every method module
        assert "idbench.methods.smoothing_id" in modules
    assert_lean(modules, importers, ENGINE)


def shipped_methods():
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    return doc["project"]["entry-points"]["idbench.methods"]


def full_registry(monkeypatch):
    """The registry as a fit sees it, found afresh (no IDBENCH_METHODS, as in run_cli):
    the engine imported first, then every method class."""
    import idbench.filter_ml  # noqa: F401
    import idbench.likelihood  # noqa: F401
    import idbench.smoother  # noqa: F401
    import idbench.tangent  # noqa: F401
    from idbench import method
    monkeypatch.delenv("IDBENCH_METHODS", raising=False)
    monkeypatch.setattr(method, "_REGISTRY", None)
    return method.registry()


def test_lean_list_lists_every_method_with_its_options(tmp_path, monkeypatch):
    reg = full_registry(monkeypatch)
    assert set(shipped_methods()) <= set(reg)
    code, out, modules, importers = run_cli(tmp_path, "list")
    assert code == 0
    assert_lean(modules, importers, ENGINE)
    lines = set(out.splitlines())
    for name, entry in reg.items():
        status = entry.cls.summary if entry.cls else f"unavailable: {entry.reason}"
        assert f"method {name}\t{status}" in lines, name
    listed = {line.split("\t")[0].split(" ", 1)[1] for line in lines if line.startswith("method ")}
    assert listed == set(reg)
    assert {f"scenario {p.stem}" for p in (ROOT / "idbench" / "scenarios").glob("*.toml")} <= lines

    code, out, modules, importers = run_cli(tmp_path, "identify", "--help")
    assert code == 0
    assert_lean(modules, importers, ENGINE)
    sections = option_sections(out)
    for name, entry in reg.items():
        if entry.cls is None:
            continue
        own = {k: o for k, o in entry.cls().all_options().items() if k not in COMMON_OPTIONS}
        assert name in sections and set(sections[name]) == set(own), name
        for key, opt in own.items():
            kind = " | ".join(map(str, opt.choices)) if opt.choices else opt.kind.__name__
            assert sections[name][key].startswith(f"{kind} (default "), (name, key)


def option_sections(help_text):
    """{method: {option: "KIND (default …): doc"}} from identify --help's option list:
    a "  NAME:" header, then "    KEY = …" entries, each continued on deeper lines."""
    out, method, key = {}, None, None
    body = help_text.split("every method takes:", 1)[1]
    for line in body.splitlines():
        if line.startswith("  ") and not line.startswith("   ") and ":" in line:
            method, key = line.strip().split(":", 1)[0], None
            out[method] = {}
        elif line.startswith("    ") and not line.startswith("     ") and " = " in line:
            key, rest = line.strip().split(" = ", 1)
            if method is not None:
                out[method][key] = rest
        elif line.startswith("      ") and method is not None and key is not None:
            out[method][key] += " " + line.strip()
    return out


def test_identify_imports_no_plotting_frames_or_clusters(tmp_path):
    code, out, modules, importers = run_cli(tmp_path, "identify", EXAMPLE / "model.toml",
                                         EXAMPLE / "doublet.csv")
    assert code == 0 and json.loads(out)["converged"] is True
    assert "idbench.smoother" in modules        # the fit ran: the engine was imported
    assert_lean(modules, importers, PLOTS_FRAMES_CLUSTERS)
