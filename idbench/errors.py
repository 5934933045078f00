"""Errors that reach the user as one line (docs/cli.md: exit status 2, no traceback)."""

QUOTE_LIMIT = 80    # characters of a user's text (an expression, a value) a message quotes


def quote(value, limit=QUOTE_LIMIT):
    """``repr`` of a user's value for a message, at most ``limit`` characters of its text
    (longer texts end with "…" and their length)."""
    if isinstance(value, str):
        if len(value) <= limit:
            return repr(value)
        return repr(value[:limit]) + f"… ({len(value)} characters)"
    try:
        text = repr(value)
    except Exception:  # pragma: no cover - a value without a usable repr
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit] + "…"


def one_line(text):
    """``text`` with line breaks and other control characters escaped: a message stays on
    one line whatever the file names and values in it."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in text)


class InputError(Exception):
    """Bad user input: a model file, a data file or an option.

    ``source`` names the file (or ``option``), ``field`` the key, column or option name.
    """

    def __init__(self, source, field, message):
        self.source = str(source)
        self.field = str(field) if field is not None else ""
        self.message = str(message)
        super().__init__(self.line())

    def line(self):
        where = f"{self.source}: {self.field}" if self.field else self.source
        return one_line(f"{where}: {self.message}")


class EvaluationError(FloatingPointError):
    """The model cannot be evaluated at a trial θ (an expression fails, a noise covariance is
    not positive definite): a rejected trial point for the drivers, not an input error —
    the start values are checked when the model is loaded (an :class:`InputError` there)."""

    def __init__(self, source, field, message):
        self.source, self.field, self.message = str(source), str(field), str(message)
        super().__init__(f"{self.source}: {self.field}: {self.message}")
