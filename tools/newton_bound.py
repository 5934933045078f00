"""Why smoothing identification cannot finish BO-105 in 0.3× filter-error-ml's CPU time
while it reports an exact CRB: the parts of a fit, measured side by side.

On the bench scenario bo105-3211 (variant and seed as given; 58 parameters, four 300-sample
maneuvers) with the bench's options (idbench.harness.method_options), interleaved repeats,
one BLAS thread, process CPU seconds (idbench.timing), medians:

* the whole fits of filter-error-ml (the paper's ML: steady filter, sensitivities,
  Gauss–Newton), filter-error-ml/adjoint, smoothing-id/newton and smoothing-id (the
  paper's BFGS from the tangent pass's curvature);
* at smoothing-id/newton's answer: one gradient (one smoothing pass per maneuver) and one
  exact Hessian of J* (tangent pass with the model matrices' second derivatives:
  ``tangent.problem_hessian``) — what any optimizer of J* must pay once for the CRB
  sqrt(diag ∇²J*⁻¹) and the optimality test at its answer.

The Hessian alone, divided by ML's total, is a lower bound of smoothing-id's total / ML's
for any optimizer that reports that CRB.

    .venv/bin/python tools/newton_bound.py [--variant x0-fixed] [--seed 105] [--repeats 7]
        [--out results/newton_bound.md]
"""
import argparse
from pathlib import Path

import numpy as np

from idbench import timing
from idbench.harness import method_options
from idbench.method import get_method
from idbench.methods.smoothing_id import cost_and_gradient
from idbench.problem import Problem
from idbench.simulate import find_scenario
from idbench.tangent import problem_hessian

def exact_hessian(problem, theta):
    """∇²J* with the model matrices' second derivatives, the exact columns only."""
    return problem_hessian(problem, theta, gauss_newton=False).hessian


FITS = ("filter-error-ml", "filter-error-ml/adjoint", "smoothing-id/newton", "smoothing-id")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", default="x0-fixed")
    ap.add_argument("--seed", type=int, default=105)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default="results/newton_bound.md")
    args = ap.parse_args()
    sc = find_scenario("bo105-3211")
    model, data = sc.model(args.variant), sc.simulate(args.seed)
    methods = {m: get_method(m) for m in FITS}
    opts = {m: method_options(sc, methods[m], args.variant, label=m) for m in FITS}
    jobs = {m: (methods[m].fit, (lambda m=m: (Problem(model, data), opts[m]))) for m in FITS}
    with timing.one_thread():
        fits = timing.warm_up(jobs)
        theta = np.asarray(fits["smoothing-id/newton"].estimates, dtype=float)
        jobs["one gradient"] = (cost_and_gradient, lambda: (Problem(model, data), theta))
        jobs["one exact Hessian"] = (exact_hessian, lambda: (Problem(model, data), theta))
        timing.warm_up({k: jobs[k] for k in ("one gradient", "one exact Hessian")})
        samples = timing.interleaved(jobs, args.repeats)
    med = {k: timing.quartiles(v)[0] for k, v in samples.items()}
    ml = med["filter-error-ml"]
    lines = [f"# What a BO-105 fit costs (variant {args.variant}, seed {args.seed})", "",
             "From tools/newton_bound.py: medians of "
             f"{args.repeats} interleaved repeats, process CPU, one BLAS thread.", "",
             "| part | iterations | CPU s | / filter-error-ml total |", "|---|---|---|---|"]
    for k in jobs:
        its = fits[k].iterations if k in fits else ""
        lines.append(f"| {k} | {its} | {med[k]:.4f} | {med[k] / ml:.2f} |")
    bound = med["one exact Hessian"] / ml
    lines += ["", f"One exact Hessian of J* at the answer costs {bound:.2f}×"
              " filter-error-ml's whole fit: smoothing-id's total cannot go below that ratio "
              "while it reports the exact-Hessian CRB (goal of issue 14: 0.3×).", ""]
    Path(args.out).write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
