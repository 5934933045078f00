"""The safe expression parser (docs/model-files.md): values, exact derivatives, refusals,
fuzzing."""
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idbench.expr import MAX_DEPTH, Expr, ExprError

VALUES = {"a": 1.5, "b": -0.25, "tau": 0.8, "Z_q": 2.0}


@pytest.mark.parametrize("text, value", [
    ("a", 1.5), ("-a", -1.5), ("a*b + 3", 1.5 * -0.25 + 3), ("-1/tau", -1.25),
    ("Z_q + 40.0", 42.0), ("(a - b) / (a + b)", 1.75 / 1.25), ("2e-1 * a", 0.3),
    ("a - b - 1", 0.75), ("a / b / 2", -3.0), ("--a", 1.5), (".5", 0.5), ("3", 3.0),
])
def test_values(text, value):
    assert Expr(text).evaluate(VALUES)[0] == pytest.approx(value, rel=1e-15)


@pytest.mark.parametrize("text", ["a*b/tau", "(a - b)/(a + b)", "-1/tau + a*a*b", "a/(b*tau)"])
def test_derivatives_match_central_differences(text):
    ex = Expr(text)
    _, grad = ex.evaluate(VALUES)
    for name in ex.names:
        h = 1e-6
        up, dn = dict(VALUES), dict(VALUES)
        up[name] += h
        dn[name] -= h
        fd = (ex.evaluate(up)[0] - ex.evaluate(dn)[0]) / (2 * h)
        assert grad[name] == pytest.approx(fd, rel=1e-7)


@pytest.mark.parametrize("text", [
    "__import__('os')", "a.real", "a**2", "a(1)", "os.system", "a b", "", "(a", "a)",
    "a +", "1e999", "[a]", "lambda: 1", "a;b", "a = 1",
])
def test_refuses_anything_but_arithmetic(text):
    with pytest.raises(ExprError):
        Expr(text)


def test_deep_nesting_is_refused_not_a_crash():
    with pytest.raises(ExprError):
        Expr("(" * (MAX_DEPTH + 1) + "a" + ")" * (MAX_DEPTH + 1))
    with pytest.raises(ExprError):
        Expr("-" * 10000 + "a")
    assert Expr("(" * 10 + "a" + ")" * 10).evaluate(VALUES)[0] == 1.5


def test_division_by_zero_is_an_expression_error():
    with pytest.raises(ExprError):
        Expr("1/(a - 1.5)").evaluate(VALUES)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="ab()+-*/. 0123456789e_x", max_size=60))
def test_fuzz_parse_or_clear_error(text):
    try:
        ex = Expr(text)
    except ExprError:
        return
    try:
        value, grad = ex.evaluate({"a": 0.7, "b": 1.3, "e": 2.0, "x": 0.1, "_": 1.0,
                                   "ab": 1.0, "ba": 1.0, "ex": 1.0, "xe": 1.0,
                                   **{n: 1.0 for n in ex.names}})
    except (ExprError, OverflowError):
        return
    assert isinstance(value, float)
    assert set(grad) <= ex.names


@pytest.mark.parametrize("text, affine", [
    ("a", True), ("-a/4 + 2", True), ("3*(a - b)", True), ("(a + 1)/2", True),
    ("a*b", False), ("-1/tau", False), ("a/(1+b)", False), ("2*3*a", True),
])
def test_affine_form_agrees_with_evaluation(text, affine):
    from idbench.expr import affine_form
    ex = Expr(text)
    form = affine_form(ex)
    assert (form is not None) == affine
    if form is not None:
        value, grad = ex.evaluate(VALUES)
        assert form[0] + sum(c * VALUES[k] for k, c in form[1].items()) == pytest.approx(value)
        assert {k: v for k, v in grad.items() if v} == pytest.approx(form[1])
