"""idbench: identify linear state-space models from data; benchmark the methods.

The Python API (idbench.api; imported on first use, so ``import idbench`` stays cheap)::

    import idbench
    model = idbench.load_model("model.toml")
    fit = idbench.identify(model, idbench.load_data(model, ["m1.csv"]), method="smoothing-ml")
    print(fit.summary())
"""
from __future__ import annotations

__all__ = ["load_model", "load_data", "identify", "compare", "FitResult", "__version__"]

_API = {"load_model", "load_data", "identify", "compare"}


def __getattr__(name):
    if name in _API:
        from . import api
        return getattr(api, name)
    if name == "FitResult":
        from .result import FitResult
        return FitResult
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version
        try:
            return version("idbench")
        except PackageNotFoundError:
            return "unknown"
    raise AttributeError(f"module 'idbench' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
