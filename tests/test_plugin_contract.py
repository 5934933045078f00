"""The plug-in contract (docs/plugins.md): one test over every discovered, available method,
and discovery itself (methods/*.py by path, IDBENCH_METHODS folders, entry points of the
group idbench.methods, template_/_ files skipped, unavailable methods)."""
import importlib.util
import math
import os
import sys
import textwrap
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import idbench.method as idm
from idbench.cli import main
from idbench.errors import InputError
from idbench.method import Method, get_method, registry
from idbench.problem import Problem
from idbench.result import FitResult
from idbench.simulate import find_scenario

ROOT = Path(__file__).resolve().parent.parent
AVAILABLE = sorted(name for name, entry in registry().items() if entry.cls is not None)


@pytest.fixture(autouse=True)
def one_blas_thread():
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        yield


def scalar_problem():
    sc = find_scenario("scalar-doublet")
    return Problem(sc.model("correct-q"), sc.simulate(1))


def check_contract(method, name):
    """The FitResult and evaluate() requirements of docs/plugins.md §1 on the scalar case."""
    options = method.parse_options({})
    problem = scalar_problem()
    model = problem.model
    res = method.fit(problem, options)
    assert isinstance(res, FitResult)
    assert res.method == name and tuple(res.names) == model.names
    assert res.estimates.shape == (model.p,) and np.all(np.isfinite(res.estimates))
    assert res.crb.shape == (model.p,) and np.all(np.isfinite(res.crb)) and np.all(res.crb > 0)
    assert math.isfinite(res.cost)
    assert res.trace and res.trace[0].iteration == 0
    np.testing.assert_array_equal(res.trace[0].theta, model.theta0)
    assert [it.iteration for it in res.trace] == list(range(len(res.trace)))
    assert res.passes and sum(res.passes.values()) > 0
    assert res.passes == dict(problem.passes)
    assert isinstance(res.gradient_passes, int) and res.gradient_passes >= 1
    # a sanity bound, not a statistical test: (a, h) = (0.9, 0.5) within 0.1
    assert np.all(np.abs(res.estimates - [0.9, 0.5]) < 0.1)
    fresh = scalar_problem()
    J, g = method.evaluate(fresh, model.theta0, options)
    assert math.isfinite(J)
    assert np.shape(g) == (model.p,) and np.all(np.isfinite(g))
    assert sum(fresh.passes.values()) > 0           # evaluate counts its passes too
    return res


@pytest.mark.parametrize("name", AVAILABLE)
def test_every_available_method_meets_the_contract_on_the_scalar_scenario(name):
    method = get_method(name)
    if name in SHIPPED:  # every shipped method applies to the scalar scenario: no way out
        check_contract(method, name)
        return
    try:
        check_contract(method, name)
    except InputError as exc:   # a third-party method may not fit the scalar model
        pytest.skip(f"{name} does not apply to the scalar scenario: {exc.line()}")


SHIPPED = {"smoothing-id", "filter-error-ml", "augmented-smoother", "output-error",
           "equation-error", "em", "statsmodels-ml"}


def test_the_expected_methods_are_discovered():
    for name in ("smoothing-id", "augmented-smoother", "output-error", "equation-error", "em"):
        assert name in AVAILABLE
    for name in ("output-error", "equation-error", "em"):      # shipped: idbench's own entry points
        assert registry()[name].origin.startswith("entry point idbench.methods.")


# -- discovery ---------------------------------------------------------------------------------

@pytest.fixture
def fresh_registry():
    """Discovery from scratch; afterwards the registry and the loaded plug-in modules are
    put back, so that other tests see the same classes as before."""
    saved = idm._REGISTRY
    mods = {k: v for k, v in sys.modules.items() if k.startswith("_idbench_plugin_")}
    idm._REGISTRY = None
    yield
    idm._REGISTRY = saved
    for k in [k for k in sys.modules if k.startswith("_idbench_plugin_")]:
        del sys.modules[k]
    sys.modules.update(mods)


PLUGIN = '''
import numpy as np
from idbench.method import Method
from idbench.result import FitResult, Iteration


class PluginMethod(Method):
    name = "{name}"
    summary = "a test plug-in"
    requires = {requires!r}

    def evaluate(self, problem, theta, options):
        problem.passes["none"] += 1
        return problem.prior_term(np.asarray(theta, dtype=float))

    def fit(self, problem, options):
        th = problem.model.theta0
        J, g = self.evaluate(problem, th, options)
        return FitResult(self.name, problem.model.names, th, np.full(th.size, np.inf), J,
                         True, 0, (Iteration(0, J, th, g),), dict(problem.passes), 1)
'''


def write_plugin(folder, stem, name, requires=()):
    path = Path(folder) / f"{stem}.py"
    path.write_text(textwrap.dedent(PLUGIN.format(name=name, requires=tuple(requires))))
    return path


def load_template(stem):
    """The one Method class of a template file, loaded by path (discovery skips it)."""
    path = ROOT / "idbench" / "methods" / f"{stem}.py"
    assert path.exists()
    found = registry()
    assert not any(e.origin.endswith(f"{stem}.py") for e in found.values())
    spec = importlib.util.spec_from_file_location(f"_{stem}_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)          # valid Python, importable on its own
    classes = [c for c in vars(module).values()
               if isinstance(c, type) and issubclass(c, Method) and c is not Method]
    assert len(classes) == 1
    assert classes[0].name not in found
    return classes[0]


def test_template_is_skipped_by_discovery_but_is_a_working_method(fresh_registry):
    cls = load_template("template_method")
    check_contract(cls(), cls.name)


def test_gauss_newton_template_is_a_working_method_that_agrees_with_output_error(
        fresh_registry):
    """template_gauss_newton.py (the toy output-error objective on the gauss-newton driver)
    meets the contract and finds the shipped output-error method's minimum of the same cost:
    estimates within 1e-3 CRB, CRBs (the same information matrix) within 1e-6."""
    cls = load_template("template_gauss_newton")
    assert cls.driver == "gauss-newton"
    assert len((ROOT / "idbench" / "methods" / "template_gauss_newton.py").read_text()
               .splitlines()) < 120
    res = check_contract(cls(), cls.name)
    oe = get_method("output-error")
    ref = oe.fit(scalar_problem(), oe.parse_options({"crb": "model"}))   # the same R assumed
    assert res.converged and ref.converged
    assert np.all(np.abs(res.estimates - ref.estimates) < 1e-3 * ref.crb)
    np.testing.assert_allclose(res.crb, ref.crb, rtol=1e-6)
    assert res.cost == pytest.approx(ref.cost, rel=1e-9)
    assert set(res.passes) == {"simulation", "sensitivity", "simulation_check",
                               "sensitivity_check"}    # the plug-in gradient check apart


def test_a_method_file_in_an_IDBENCH_METHODS_folder_is_found(tmp_path, monkeypatch,
                                                              fresh_registry):
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    path = write_plugin(one, "extra_method", "extra-method")
    write_plugin(two, "second", "second-method")
    # skipped by name (they would fail to load if they were not)
    (one / "_private.py").write_text("raise ImportError('must not be loaded')\n")
    (one / "template_mine.py").write_text("raise ImportError('must not be loaded')\n")
    monkeypatch.setenv("IDBENCH_METHODS", os.pathsep.join([str(one), str(two)]))
    found = registry()
    assert found["extra-method"].origin == str(path) and found["extra-method"].cls
    assert "second-method" in found
    assert "_private" not in found and "template_mine" not in found
    assert "smoothing-id" in found                     # the shipped methods are still there
    res = get_method("extra-method").fit(scalar_problem(), {})
    assert isinstance(res, FitResult) and res.method == "extra-method"


def test_a_method_with_a_missing_requirement_is_listed_unavailable(tmp_path, monkeypatch,
                                                                  capsys, fresh_registry):
    write_plugin(tmp_path, "needs_missing", "needs-missing",
                 requires=("idbench_no_such_module_xyz",))
    (tmp_path / "broken_import.py").write_text("import idbench_no_such_module_abc\n")
    monkeypatch.setenv("IDBENCH_METHODS", str(tmp_path))
    entry = registry()["needs-missing"]
    assert entry.cls is None and "idbench_no_such_module_xyz" in entry.reason
    with pytest.raises(InputError) as exc:
        get_method("needs-missing")
    assert "unavailable" in exc.value.message and "idbench_no_such_module_xyz" in exc.value.message
    broken = registry()["broken_import"]
    assert broken.cls is None and "import failed" in broken.reason
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "method needs-missing\tunavailable: needs the Python module" in out
    assert "method output-error\t" in out


def test_entry_points_of_the_idbench_methods_group_are_loaded(tmp_path, monkeypatch,
                                                              fresh_registry):
    write_plugin(tmp_path, "idbench_ep_demo_pkg", "ep-demo")
    monkeypatch.syspath_prepend(str(tmp_path))
    points = [metadata.EntryPoint("ep-demo", "idbench_ep_demo_pkg:PluginMethod",
                                  "idbench.methods"),
              metadata.EntryPoint("ep-broken", "idbench_ep_missing_xyz:Nope", "idbench.methods"),
              metadata.EntryPoint("other", "idbench_ep_missing_xyz:Nope", "other.group")]
    real = metadata.entry_points

    def entry_points(**kw):
        if "group" in kw:
            return [p for p in points if p.group == kw["group"]]
        return real(**kw)

    monkeypatch.setattr(idm.metadata, "entry_points", entry_points)
    found = registry()
    assert found["ep-demo"].cls is not None
    assert found["ep-demo"].origin == "entry point idbench_ep_demo_pkg:PluginMethod"
    assert found["ep-broken"].cls is None and "load failed" in found["ep-broken"].reason
    assert "other" not in found
    assert isinstance(get_method("ep-demo"), Method)


def test_the_documented_entry_point_group_is_the_one_discovery_reads():
    text = (ROOT / "docs" / "plugins.md").read_text()
    assert '[project.entry-points."idbench.methods"]' in text
    assert 'group="idbench.methods"' in Path(idm.__file__).read_text()


def test_bench_runs_a_plug_in_file_given_in_methods(tmp_path, fresh_registry):
    """bench --methods NAME,PATH.py fits the plug-in beside the shipped method on the same
    data (it once passed the check and was then dropped without a word)."""
    import csv
    path = write_plugin(tmp_path, "mine", "mine-method")
    out = tmp_path / "out"
    assert main(["bench", "scalar-doublet", "--quick", "--seeds", "2", "--methods",
                 f"smoothing-id,{path}", "--output", str(out)]) == 0
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == {"smoothing-id", str(path)}
    assert sum(r["method"] == str(path) for r in rows) == 4      # 2 variants × 2 seeds


def test_every_line_of_a_figure_has_its_own_colour():
    """report.method_colors: the shipped methods keep theirs in every figure; labels and
    plug-ins get spare colours no other method of the figure has (fig. 2 once drew
    filter-error-ml and smoothing-ml both blue)."""
    from idbench.report import COLORS, method_colors
    methods = list(COLORS) + ["smoothing-id/newton", "filter-error-ml/adjoint", "/x/mine.py"]
    colors = method_colors(methods)
    assert len(set(colors.values())) == len(methods)
    assert all(colors[m] == c for m, c in COLORS.items())
    assert method_colors(["smoothing-ml", "filter-error-ml"]) == {
        "smoothing-ml": COLORS["smoothing-ml"], "filter-error-ml": COLORS["filter-error-ml"]}


FAILING = '''
from idbench.driver import Objective, ObjectiveError
from idbench.method import Method


class Failing(Objective):
    curvature = "none"

    def evaluate(self, x, curvature=True):
        raise ObjectiveError("my model cannot be evaluated here")

    trial = evaluate


class FailingMethod(Method):
    name = "failing-method"
    summary = "raises ObjectiveError everywhere"
    driver = "quasi-newton"

    def objective(self, problem, options):
        return Failing(problem, options)
'''


def test_a_plug_in_that_cannot_evaluate_its_start_is_said_with_its_own_reason(
        tmp_path, capsys, fresh_registry):
    """ObjectiveError at the start values: identify names the method and its message (exit
    2, one line); bench fits it as converged=False beside the others instead of crashing
    (the quasi-Newton driver once polished a point without a gradient: TypeError)."""
    import csv
    path = tmp_path / "failing.py"
    path.write_text(FAILING)
    scalar = ROOT / "examples" / "scalar"
    code = main(["identify", str(scalar / "model.toml"), str(scalar / "doublet.csv"),
                 "--method", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "failing-method says: my model cannot be evaluated here" in err
    out = tmp_path / "out"
    assert main(["bench", "scalar-doublet", "--quick", "--seeds", "2", "--methods",
                 f"smoothing-id,{path}", "--output", str(out)]) == 0
    with open(out / "runs.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == str(path)]
    assert len(rows) == 4 and all(r["converged"] == "False" for r in rows)


@pytest.mark.parametrize("scale, converged", [(1.0, True), (2.0, False), (1.01, False)])
def test_a_plug_in_gradient_that_disagrees_with_its_cost_is_not_converged(
        tmp_path, fresh_registry, scale, converged):
    """The driver checks a plug-in's gradient once against central differences of its own
    cost (driver.gradient_check): the template copied unchanged passes; its gradient scaled
    by 2 (or by 1.01) stops at the right θ̂ or a wrong one, but is never "optimal". The
    check's passes are counted apart (KIND_check)."""
    src = (ROOT / "idbench" / "methods" / "template_method.py").read_text()
    line = "        return Point(x, float(J), grad, data=tuple(x0s))"
    assert line in src
    src = src.replace(line, line.replace("grad,", f"{scale!r} * grad,"))
    src = src.replace('name = "template"', 'name = "scaled-gradient"')
    path = tmp_path / "scaled.py"
    path.write_text(src)
    meth = get_method(str(path))
    res = meth.fit(scalar_problem(), meth.parse_options({"crb": "hessian"}))
    assert res.converged is converged, res.message
    assert res.message.startswith("the gradient disagrees") is (not converged)
    assert res.passes.get("smoother_check", 0) == 5       # 1 evaluation + 2 × 2 trials


def test_a_folder_plug_in_that_shadows_a_shipped_method_is_said(tmp_path, monkeypatch,
                                                                  capsys, fresh_registry):
    """A later source replaces an earlier one of the same name (documented); replacing one
    of idbench's own methods is said on stderr, so that nobody benchmarks someone else's
    code under the paper's name without knowing."""
    path = write_plugin(tmp_path, "shadow", "smoothing-id")
    monkeypatch.setenv("IDBENCH_METHODS", str(tmp_path))
    assert registry()["smoothing-id"].origin == str(path)
    err = capsys.readouterr().err
    assert f"plug-in {path} replaces idbench's own method 'smoothing-id'" in err


def test_the_gradient_check_passes_a_correct_plug_in_started_at_its_optimum(
        tmp_path, fresh_registry):
    """At the optimum ∇J·d is rounding on both sides of the check: a correct plug-in
    restarted from its own estimates stays converged (it once read 'relative error 0.16')."""
    import idbench
    src = (ROOT / "idbench" / "methods" / "template_method.py").read_text()
    path = tmp_path / "mine.py"
    path.write_text(src.replace('name = "template"', 'name = "mine"'))
    scalar = ROOT / "examples" / "scalar"
    first = idbench.identify(scalar / "model.toml", [scalar / "doublet.csv"], str(path))
    assert first.converged, first.message
    text = (scalar / "model.toml").read_text()
    text = text.replace("a = { initial = 0.7,", f"a = {{ initial = {float(first.estimates[0])!r},")
    text = text.replace("h = { initial = 0.3,", f"h = {{ initial = {float(first.estimates[1])!r},")
    model = tmp_path / "at_optimum.toml"
    model.write_text(text)
    again = idbench.identify(model, [scalar / "doublet.csv"], str(path))
    assert again.converged, again.message
    assert not again.message.startswith("the gradient disagrees")
