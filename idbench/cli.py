"""Command line (CONTRACT §3): list, identify, simulate, bench, report."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .errors import InputError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (CONTRACT §3)
        sys.stderr.write(f"idbench: error: option: {message}\n")
        raise SystemExit(2)


def build_parser():
    ap = _Parser(prog="idbench", description="identify linear state-space models; benchmark "
                 "smoothing identification against filter-error ML and augmented smoothing")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="methods and scenarios found, one per line")

    p = sub.add_parser("identify", help="identify a model from CSV data")
    p.add_argument("model")
    p.add_argument("data", nargs="+")
    p.add_argument("--method", default="smoothing-id")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--weight", action="append", type=float, default=[], metavar="W")
    p.add_argument("--output")

    p = sub.add_parser("simulate", help="simulate a scenario: model.toml + one CSV per maneuver")
    p.add_argument("scenario")
    p.add_argument("--seed", type=int)
    p.add_argument("--variant")
    p.add_argument("--output", required=True)

    p = sub.add_parser("bench", help="run benchmark scenarios into a results folder")
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="a shipped scenario's name or a scenario file's path, or a speed "
                        "study: perf, scaling (default: the shipped scenarios with "
                        "[bench] default = true)")
    p.add_argument("--methods")
    p.add_argument("--seeds", type=int, default=None,
                   help="noise realizations per scenario (default: the scenario's bench.seeds, 1)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--output", default="results")
    p.add_argument("--quick", action="store_true", help="fewer repeats and sizes")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="fit the Monte Carlo cells on a dask.distributed scheduler at ADDRESS "
                        "('local': start a LocalCluster of --jobs worker processes)")
    p.add_argument("--resume", action="store_true",
                   help="reuse what an interrupted run of the same command finished")

    p = sub.add_parser("report", help="figures and REPORT.md from a results folder")
    p.add_argument("dir")
    return ap


def cmd_list(args):
    from .method import registry
    from .simulate import list_scenarios
    for name, entry in sorted(registry().items()):
        status = entry.cls.summary if entry.cls else f"unavailable: {entry.reason}"
        print(f"method {name}\t{status}")
    for name in list_scenarios():
        print(f"scenario {name}")
    return 0


def cmd_identify(args):
    import numpy as np

    from .data import Dataset, load_csv
    from .method import get_method
    from .model import load_model
    from .problem import Problem
    if args.output and Path(args.output).is_dir():
        raise InputError("option", "--output", f"{args.output} is a directory")
    model = load_model(args.model)
    dataset = Dataset.of([load_csv(path, model) for path in args.data], args.weight or None)
    method = get_method(args.method)
    options = method.parse_options(args.option)
    problem = Problem(model, dataset)
    start = time.process_time()
    result = method.fit(problem, options)
    cpu = time.process_time() - start
    if not np.isfinite(result.cost) and result.iterations == 0:
        raise InputError(args.model, "parameters", "the cost is not finite at the start values "
                         "(unstable or unobservable model?)")
    out = result.to_json()
    out["cpu_seconds"] = cpu
    text = json.dumps(out, indent=1)
    if args.output:
        from .data import atomic_write
        atomic_write(args.output, text + "\n")
    else:
        print(text)
    return 0


def cmd_simulate(args):
    from .data import atomic_write, write_csv
    from .simulate import find_scenario, model_document, toml_dumps
    if args.seed is not None and args.seed < 0:
        raise InputError("option", "--seed", "must be ≥ 0")
    scenario = find_scenario(args.scenario)
    if args.variant and args.variant not in scenario.variants:
        raise InputError("option", "--variant", f"unknown variant {args.variant!r} "
                         f"(known: {', '.join(scenario.variants)})")
    dataset = scenario.simulate(args.seed)
    model = scenario.model(args.variant)
    out = Path(args.output)
    texts = {"model.toml": toml_dumps(model_document(scenario, args.variant))}
    for man in dataset.maneuvers:
        texts[f"{man.name}.csv"] = None
    atomic_write(out / "model.toml", texts["model.toml"])
    for man in dataset.maneuvers:
        write_csv(out / f"{man.name}.csv", model, man)
    print(f"wrote {out / 'model.toml'} and {len(dataset.maneuvers)} CSV file(s)")
    return 0


def cmd_bench(args):
    from .harness import run_bench
    return run_bench(args)


def cmd_report(args):
    from .report import write_report
    write_report(Path(args.dir))
    return 0


COMMANDS = {"list": cmd_list, "identify": cmd_identify, "simulate": cmd_simulate,
            "bench": cmd_bench, "report": cmd_report}


def main(argv=None):
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2, one line)
        return exc.code
    import warnings

    import numpy as np
    try:  # floating-point warnings are not errors here: non-finite costs are handled
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            return COMMANDS[args.command](args)
    except InputError as exc:
        sys.stderr.write(f"idbench: error: {exc.line()}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("idbench: interrupted\n")
        return 130
    except Exception as exc:  # anything else: one line, exit 1
        sys.stderr.write(f"idbench: internal error: {type(exc).__name__}: {exc}\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
