"""Errors that reach the user as one line (docs/cli.md: exit status 2, no traceback)."""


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
        return f"{where}: {self.message}"


class EvaluationError(FloatingPointError):
    """The model cannot be evaluated at a trial θ (an expression fails, a noise covariance is
    not positive definite): a rejected trial point for the drivers, not an input error —
    the start values are checked when the model is loaded (an :class:`InputError` there)."""

    def __init__(self, source, field, message):
        self.source, self.field, self.message = str(source), str(field), str(message)
        super().__init__(f"{self.source}: {self.field}: {self.message}")
