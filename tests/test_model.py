"""Model evaluation: exact Jacobians (∂X/∂θ) of the discrete matrices, parameter fixing,
and the BO-105 reconstruction against the paper's Table 4 (reference/bo105_modes.csv); the
verdict FitResult adds for a cost with no minimum (its message never also says "optimal")."""
import csv
from pathlib import Path

import numpy as np
import pytest

from idbench.model import DISCRETE, model_from_dict
from idbench.simulate import find_scenario, fix_parameters
from test_gradient import THETA, doc

REFERENCE = Path(__file__).resolve().parent.parent / "idbench" / "reference"


@pytest.mark.parametrize("time", ["discrete", "continuous"])
def test_jacobians_match_central_differences(time):
    model = model_from_dict(doc(time))
    _, jac = model.system(THETA, jacobians=True)
    for key in DISCRETE:
        for i in range(THETA.size):
            e = np.zeros_like(THETA)
            e[i] = 1e-6
            fd = (getattr(model.system(THETA + e), key) - getattr(model.system(THETA - e), key))
            np.testing.assert_allclose(jac[key][i], fd / 2e-6, atol=1e-8, err_msg=(key, i))


def test_fix_parameters_keeps_the_matrices():
    full = model_from_dict(doc("continuous"))
    keep = ["b", "tau"]
    small = model_from_dict(fix_parameters(doc("continuous"), keep))
    assert small.names == ("b", "tau")
    s_full, s_small = full.system(THETA), small.system(small.theta0)
    for key in DISCRETE:
        np.testing.assert_allclose(getattr(s_small, key), getattr(s_full, key), rtol=1e-14)


def _modes(A):
    ev = np.linalg.eigvals(A)
    osc = sorted((abs(e), -e.real / abs(e)) for e in ev if e.imag > 1e-9)
    real = sorted(-e.real for e in ev if abs(e.imag) <= 1e-9)
    return osc, real


@pytest.mark.parametrize("column", ["smoothing", "dlr"])
def test_bo105_truth_reproduces_table4(column):
    """BO105 reconstruction: eigenvalues of the 8 rigid-body states vs Table 4, within the
    tolerances that separate a right reconstruction from a wrong one (≤ 1 % on the Dutch
    roll ω, ζ, phugoid ω and the 8.5, 4.3, 0.70 poles; ≤ 3 % on phugoid ζ; spiral ±0.001)."""
    sc = find_scenario("bo105-3211")
    model = sc.truth
    with open(REFERENCE / "bo105_derivatives.csv") as fh:
        table = {r["derivative"]: float(r[column]) for r in csv.DictReader(fh)}
    with open(REFERENCE / "bo105_modes.csv") as fh:
        modes = {(r["mode"], r["kind"]): float(r[column]) for r in csv.DictReader(fh)}
    theta = np.array([table.get(n, p.true) for n, p in zip(model.names, model.parameters)])
    A = model.evaluate(theta).values["A"][:8, :8]
    (phug_w, phug_z), (dr_w, dr_z) = _modes(A)[0]
    spiral, heave, pitch, roll = _modes(A)[1]
    assert dr_w == pytest.approx(modes[("dutch_roll", "omega_rad_s")], rel=0.01)
    assert dr_z == pytest.approx(modes[("dutch_roll", "zeta")], rel=0.01)
    assert phug_w == pytest.approx(modes[("phugoid", "omega_rad_s")], rel=0.01)
    assert phug_z == pytest.approx(modes[("phugoid", "zeta")], rel=0.03)
    assert roll == pytest.approx(modes[("roll_subsidence", "real_pole_1_s")], rel=0.01)
    assert pitch == pytest.approx(modes[("pitch_subsidence", "real_pole_1_s")], rel=0.01)
    assert heave == pytest.approx(modes[("pitch_heave", "real_pole_1_s")], rel=0.01)
    assert spiral == pytest.approx(modes[("spiral", "real_pole_1_s")], abs=0.001)
    assert model.p == 58 and model.n == 12 and len(model.outputs) == 11


def test_a_replaced_model_does_not_reuse_the_old_evaluation():
    """dataclasses.replace must not carry the derived cache over (it once returned the old Q)."""
    from dataclasses import replace
    model = find_scenario("scalar-doublet").model("correct-q")
    theta = model.theta0
    assert model.system(theta).Q[0, 0] == 0.01           # evaluated, so the cache is filled
    other = replace(model, Q=np.array([[0.1]]))
    assert other.system(theta).Q[0, 0] == 0.1
    assert model.system(theta).Q[0, 0] == 0.01


def _result(message, start, end, bounds=()):
    from idbench.result import FitResult, Iteration
    names = ("b", "c")
    trace = tuple(Iteration(i, 1.0, np.array(t, float), np.zeros(2))
                  for i, t in enumerate((start, end)))
    return FitResult("m", names, np.array(end, float), np.ones(2), 1.0, True, 1, trace, {}, 1,
                     message=message, bounds=bounds)


def test_no_minimum_verdict_does_not_also_say_optimal():
    """A run whose parameters run away, or that heads for a bound it cannot reach, is not
    converged; the method's own "optimal: remaining Newton step …" becomes what it measured
    at the last iterate (it read "no minimum: …; optimal: remaining Newton step 3.4e-04 CRB");
    a "not optimal: …" stays as it is."""
    said = "J unchanged in four significant digits; optimal: remaining Newton step 3.4e-04 CRB"
    away = _result(said + "; no information on b: CRB null", [1.0, 0.5], [1e-6, 1e5])
    assert not away.converged
    assert away.message == (
        "no minimum: parameters run away (b, c); J unchanged in four significant digits; "
        "remaining Newton step 3.4e-04 CRB at the last iterate: small because the cost "
        "flattens out along them, not an optimum; no information on b: CRB null")
    bound = _result("optimal: remaining Newton step 2.0e-04 CRB", [1.0, 0.5], [1e-7, 0.5],
                    bounds=(np.array([0.0, -np.inf]), np.array([np.inf, np.inf])))
    assert not bound.converged and bound.message.startswith(
        "no minimum inside the bounds: b → lower bound 0 (")
    assert bound.message.endswith("; remaining Newton step 2.0e-04 CRB at the last iterate: "
                                  "the optimum is on the bound, not here")
    kept = _result("not optimal: remaining Newton step 29 CRB", [1.0, 0.5], [1e4, 0.5])
    assert kept.message == "no minimum: parameters run away (b); not optimal: remaining " \
        "Newton step 29 CRB"
    assert _result("", [1.0, 0.5], [1e4, 0.5]).message == "no minimum: parameters run away (b)"
    for res in (away, bound):
        assert "; optimal" not in res.message and not res.message.startswith("optimal")


GAINS = """time = "discrete"
states = ["x"]
inputs = ["u"]
outputs = ["z"]
noises = ["w"]

[matrices]
Phi = [[0.8]]
Gamma_u = [["b"]]
Gamma_w = [[1.0]]
H = [["c"]]

[noise]
Q = [[0.01]]
R = [[0.1]]

[parameters]
b = { initial = 1.0 }
c = { initial = 0.5 }
"""


def test_run_away_message_through_the_command_line(tmp_path, capsys):
    """Input gain and output gain free together with a diffuse x_0: J* → 0 as b → 0, c → ∞
    (the small remaining Newton step at the end is the flat cost, not an optimum)."""
    import json

    from idbench.cli import main
    from idbench.simulate import simulate_outputs
    model = model_from_dict(__import__("tomllib").loads(GAINS))
    u = np.sign(np.sin(np.arange(60) / 4.0))[:, None]
    z = simulate_outputs(model.system(np.array([1.0, 0.5])), u, np.zeros(1),
                         np.random.default_rng(1))
    (tmp_path / "m.toml").write_text(GAINS)
    (tmp_path / "d.csv").write_text("time,u,z\n" + "".join(
        f"{k},{float(u[k, 0])!r},{float(z[k, 0])!r}\n" for k in range(60)))
    code = main(["identify", str(tmp_path / "m.toml"), str(tmp_path / "d.csv"), "--method",
                 "smoothing-id", "--option", "max_iter=300"])
    out, err = capsys.readouterr()
    assert code == 0, err
    doc = json.loads(out)
    assert not doc["converged"]
    msg = doc["message"]
    assert msg.startswith("no minimum: parameters run away (b, c); "), msg
    assert "CRB at the last iterate: small because the cost flattens out along them, " \
        "not an optimum" in msg, msg
    assert "; optimal" not in msg, msg


def test_simulate_outputs_follows_the_state_equation_sample_by_sample():
    """z_k = H x_k + D u_k + v_k, x_{k+1} = Φx_k + Γu u_k + Γw w_k: the compiled recursion
    against the equations written out per sample, with the same draws (w from Q's, v from
    R's Cholesky factor, in that order), on a MIMO system with feedthrough and without noise."""
    from types import SimpleNamespace

    from idbench.simulate import simulate_outputs
    rng = np.random.default_rng(7)
    n, nu, q, m, N = 3, 2, 2, 2, 200
    Phi = rng.standard_normal((n, n))
    Phi *= 0.9 / max(abs(np.linalg.eigvals(Phi)))
    Q, R = np.diag([0.3, 0.1]), np.array([[0.2, 0.05], [0.05, 0.1]])
    sys_ = SimpleNamespace(Phi=Phi, Gamma_u=rng.standard_normal((n, nu)),
                           Gamma_w=rng.standard_normal((n, q)),
                           H=rng.standard_normal((m, n)), D=rng.standard_normal((m, nu)),
                           Q=Q, R=R)
    u, x0 = rng.standard_normal((N, nu)), rng.standard_normal(n)
    draws = np.random.default_rng(3)
    w = draws.standard_normal((N, q)) @ np.linalg.cholesky(Q).T
    v = draws.standard_normal((N, m)) @ np.linalg.cholesky(R).T
    for noisy in (True, False):
        x, expect = x0.copy(), np.empty((N, m))
        for k in range(N):
            expect[k] = sys_.H @ x + sys_.D @ u[k] + (v[k] if noisy else 0.0)
            x = Phi @ x + sys_.Gamma_u @ u[k] + (sys_.Gamma_w @ w[k] if noisy else 0.0)
        got = simulate_outputs(sys_, u, x0, np.random.default_rng(3) if noisy else None)
        np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-12)


def test_make_bo105_writes_the_shipped_scenario_exactly():
    """tools/make_bo105.py is the BO-105 scenario's source (from the paper's Tables 2–3):
    the shipped file must be what it writes, or a regeneration silently reverts edits."""
    import importlib.util
    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("make_bo105", root / "tools" / "make_bo105.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    path = root / "idbench" / "scenarios" / "bo105-3211.toml"
    shipped = path.read_text()
    assert tool.scenario_text() == shipped
    # --check compares and writes nothing; a differing file is exit 1 (here: a patched text)
    before = path.stat().st_mtime_ns
    assert tool.main(["--check"]) == 0
    tool.scenario_text = lambda: shipped + "# edited\n"
    assert tool.main(["--check"]) == 1
    with pytest.raises(SystemExit):
        tool.main(["--help"])
    assert path.stat().st_mtime_ns == before and path.read_text() == shipped
