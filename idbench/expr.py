"""Safe arithmetic expressions for matrix entries (docs/model-files.md).

Grammar (no eval, no attribute access, no calls)::

    expr  := term (("+" | "-") term)*
    term  := unary (("*" | "/") unary)*
    unary := ("+" | "-") unary | atom
    atom  := NUMBER | NAME | "(" expr ")"

An :class:`Expr` evaluates to a value and its exact gradient with respect to the
parameters (forward-mode differentiation of the parse tree).
"""
from __future__ import annotations

import math
import re

from .errors import quote

MAX_DEPTH = 64          # nested parentheses and unary signs
MAX_TREE_DEPTH = 200    # depth of the parse tree (a chain a+a+…+a is as deep as it is long)
MAX_LENGTH = 2000
# ASCII only: digits 0-9 (no '_' separators, no other scripts' digits), ASCII spaces
_NUMBER = r"[0-9]+\.?[0-9]*(?:[eE][+-]?[0-9]+)?|\.[0-9]+(?:[eE][+-]?[0-9]+)?"
_TOKEN = re.compile(rf"[ \t\r\n]*(?:({_NUMBER})|([A-Za-z_][A-Za-z_0-9]*)|(.))", re.ASCII | re.S)
_WORD = re.compile(r"[A-Za-z_0-9.]+", re.ASCII)
NOT_NUMBERS = ("nan", "inf", "infinity")   # names that would read as non-finite numbers


class ExprError(ValueError):
    """An expression that does not parse or cannot be evaluated."""


def _tokens(text):
    if len(text) > MAX_LENGTH:
        raise ExprError(f"expression longer than {MAX_LENGTH} characters")
    out = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        number, name, other = m.groups()
        if number is not None:
            tail = _WORD.match(text, m.end())
            if tail:
                word = text[m.start(1):tail.end()]
                raise ExprError(f"malformed number {quote(word, 20)} (digits 0-9 with an "
                                "optional fraction and exponent; a product is written 2*h)")
            value = float(number)
            if not math.isfinite(value):
                raise ExprError(f"number {quote(number, 20)} is not finite")
            out.append(("num", value))
        elif name is not None:
            if name.lower() in NOT_NUMBERS:
                raise ExprError(f"{name!r} is not allowed: every entry must be a finite "
                                "number or an expression in the parameters")
            out.append(("name", name))
        elif other in "+-*/()":
            out.append((other, None))
        else:
            raise ExprError(f"unexpected character {other!r}"
                            + (" (ASCII characters only)" if not other.isascii() else ""))
        pos = m.end()
    return out


class _Parser:
    def __init__(self, tokens):
        self.tokens = tokens
        self.i = 0
        self.depth = 0

    def peek(self):
        return self.tokens[self.i][0] if self.i < len(self.tokens) else None

    def take(self):
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def nest(self):
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise ExprError(f"nesting deeper than {MAX_DEPTH}")

    def expr(self):
        node = self.term()
        while self.peek() in ("+", "-"):
            op = self.take()[0]
            node = (op, node, self.term())
        return node

    def term(self):
        node = self.unary()
        while self.peek() in ("*", "/"):
            op = self.take()[0]
            node = (op, node, self.unary())
        return node

    def unary(self):
        if self.peek() in ("+", "-"):
            op = self.take()[0]
            self.nest()
            node = self.unary()
            self.depth -= 1
            return ("neg", node) if op == "-" else node
        return self.atom()

    def atom(self):
        kind = self.peek()
        if kind is None:
            raise ExprError("expression ends too early")
        tok = self.take()
        if kind == "num":
            return ("num", tok[1])
        if kind == "name":
            return ("name", tok[1])
        if kind == "(":
            self.nest()
            node = self.expr()
            self.depth -= 1
            if self.peek() != ")":
                raise ExprError("missing ')'")
            self.take()
            return node
        raise ExprError(f"unexpected {kind!r}")


def _depth(tree):
    """Depth of a parse tree, iteratively (the tree may be deeper than the recursion limit)."""
    deepest, stack = 0, [(tree, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        stack.extend((child, d + 1) for child in node[1:] if isinstance(child, tuple))
    return deepest


def _names(node, acc):
    kind = node[0]
    if kind == "name":
        acc.add(node[1])
    elif kind == "neg":
        _names(node[1], acc)
    elif kind in "+-*/":
        _names(node[1], acc)
        _names(node[2], acc)
    return acc


class Expr:
    """A parsed expression; ``names`` are the parameter names it uses."""

    def __init__(self, text):
        self.text = str(text)
        tokens = _tokens(self.text)
        if not tokens:
            raise ExprError("empty expression")
        parser = _Parser(tokens)
        self.tree = parser.expr()
        if parser.i != len(tokens):
            raise ExprError(f"unexpected {tokens[parser.i][0]!r} after a complete expression")
        if _depth(self.tree) > MAX_TREE_DEPTH:
            raise ExprError(f"expression deeper than {MAX_TREE_DEPTH} operations")
        self.names = frozenset(_names(self.tree, set()))

    def __repr__(self):
        return f"Expr({quote(self.text)})"

    def evaluate(self, values):
        """Value and gradient ``{name: d value / d name}`` at ``values`` (exact)."""
        return _eval(self.tree, values)


def _eval(node, values):
    kind = node[0]
    if kind == "num":
        return node[1], {}
    if kind == "name":
        return float(values[node[1]]), {node[1]: 1.0}
    if kind == "neg":
        v, g = _eval(node[1], values)
        return -v, {k: -d for k, d in g.items()}
    a, ga = _eval(node[1], values)
    b, gb = _eval(node[2], values)
    if kind == "+":
        return a + b, _combine(ga, 1.0, gb, 1.0)
    if kind == "-":
        return a - b, _combine(ga, 1.0, gb, -1.0)
    if kind == "*":
        return a * b, _combine(ga, b, gb, a)
    if b == 0.0:
        raise ExprError("division by zero")
    return a / b, _combine(ga, 1.0 / b, gb, -a / (b * b))


def _combine(ga, wa, gb, wb):
    out = {k: wa * d for k, d in ga.items()}
    for k, d in gb.items():
        out[k] = out.get(k, 0.0) + wb * d
    return out


def affine_form(expr):
    """(c, {name: coefficient}) if the expression is affine in the parameters, else None
    (products with at most one non-constant factor, divisions by constants)."""
    return _affine(expr.tree)


def _affine(node):
    kind = node[0]
    if kind == "num":
        return node[1], {}
    if kind == "name":
        return 0.0, {node[1]: 1.0}
    if kind == "neg":
        sub = _affine(node[1])
        return None if sub is None else (-sub[0], {k: -v for k, v in sub[1].items()})
    a, b = _affine(node[1]), _affine(node[2])
    if a is None or b is None:
        return None
    if kind in "+-":
        sign = 1.0 if kind == "+" else -1.0
        return a[0] + sign * b[0], _combine(a[1], 1.0, b[1], sign)
    if kind == "*":
        if not a[1]:
            return a[0] * b[0], {k: a[0] * v for k, v in b[1].items()}
        if not b[1]:
            return a[0] * b[0], {k: b[0] * v for k, v in a[1].items()}
        return None
    if b[1] or b[0] == 0.0:
        return None
    return a[0] / b[0], {k: v / b[0] for k, v in a[1].items()}
