"""Choose the input delay of examples/noise-delay by the likelihood: identify the model with
each delay d = 0 … 6 samples on the identification record and print the negative
log-likelihood (smoothing-ml's cost; the same data for every d, so the costs compare).

    .venv/bin/python examples/noise-delay/delay_scan.py
"""
from dataclasses import replace
from pathlib import Path

import idbench

HERE = Path(__file__).resolve().parent


def scan(delays=range(7), data=HERE / "data" / "id_3211.csv"):
    """{d: the fit with delay d} for the model file's structure."""
    model = idbench.load_model(HERE / "model.toml")
    return {d: idbench.identify(replace(model, delay={"u": d}), [data], method="smoothing-ml",
                                max_iter=200, stop="optimal") for d in delays}


if __name__ == "__main__":
    fits = scan()
    best = min(fits, key=lambda d: fits[d].cost)
    print("delay  NLL        converged")
    for d, fit in fits.items():
        print(f"{d:>5}  {fit.cost:9.2f}  {fit.converged}" + ("  <- smallest" if d == best else ""))
