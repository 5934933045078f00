"""Command line (docs/cli.md): list, identify, validate, simulate, bench, report."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import InputError, one_line, quote


class _Parser(argparse.ArgumentParser):
    """One line on error, exit 2 (docs/cli.md); an epilog computed only when help is shown
    (``lazy_epilog``: the method list imports the methods); a raw description wrapped."""
    lazy_epilog = None

    def __init__(self, *args, **kwargs):
        if kwargs.get("formatter_class") is argparse.RawDescriptionHelpFormatter and \
                kwargs.get("description"):
            kwargs["description"] = _wrap(kwargs["description"], "", 88)
        super().__init__(*args, **kwargs)

    def error(self, message):
        sys.stderr.write(f"idbench: error: option: {message}\n")
        raise SystemExit(2)

    def format_help(self):
        if self.lazy_epilog is not None:
            self.epilog = self.lazy_epilog()
        return super().format_help()


class _Version(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked
    (importlib.metadata costs every other command 20–40 ms)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        import idbench
        sys.stdout.write(f"idbench {idbench.__version__}\n")
        parser.exit()


def _wrap(text, indent, width=100):
    import textwrap
    return textwrap.fill(text, width=width, initial_indent=indent,
                         subsequent_indent=indent + "  " if indent else "")


def _option_line(key, opt):
    kind = " | ".join(map(str, opt.choices)) if opt.choices else opt.kind.__name__
    default = "unset" if opt.default is None else str(opt.default).lower() \
        if isinstance(opt.default, bool) else str(opt.default) or '""'
    return _wrap(f"{key} = {kind} (default {default}): {opt.doc}", "    ")


def methods_text(options=True):
    """The methods found (idbench.method.registry) with their one-line summaries and, with
    ``options``, each method's options: values, default, meaning."""
    from .method import COMMON_OPTIONS, registry
    reg = sorted(registry().items())
    lines = ["methods (--method NAME, default smoothing-ml; or a plug-in file PATH.py):"]
    for name, entry in reg:
        summary = entry.cls.summary if entry.cls else f"unavailable: {entry.reason}"
        lines.append(_wrap(f"{name}: {summary}", "  "))
    if not options:
        return "\n".join(lines)
    lines += ["", "options (--option KEY=VALUE, repeatable); every method takes:"]
    lines += [_option_line(k, o) for k, o in COMMON_OPTIONS.items()]
    for name, entry in reg:
        if entry.cls is None:
            continue
        own = {k: o for k, o in entry.cls().all_options().items() if k not in COMMON_OPTIONS}
        lines.append(f"  {name}:" + ("" if own else " no other options"))
        lines += [_option_line(k, o) for k, o in own.items()]
    return "\n".join(lines)


def _scenarios_text():
    from .simulate import list_scenarios
    return "shipped scenarios: " + ", ".join(list_scenarios())


def _bench_text():
    return (_scenarios_text() + "\nspeed studies: perf, scaling, consistency\n\n"
            + methods_text(options=False))


def build_parser():
    raw = argparse.RawDescriptionHelpFormatter
    ap = _Parser(prog="idbench", description="identify linear state-space models; benchmark "
                 "smoothing identification against filter-error ML and augmented smoothing")
    ap.add_argument("--version", action=_Version, help="show the version and exit")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="methods and scenarios found, one per line",
                   description="Print 'method NAME<TAB>SUMMARY' (or 'unavailable: REASON') "
                   "for every method found, then 'scenario NAME' for every shipped scenario.")

    p = sub.add_parser("identify", help="identify a model from CSV data", formatter_class=raw,
                       description="Identify the model's parameters from one or more data "
                       "files (one maneuver each); print one JSON object (docs/cli.md).")
    p.lazy_epilog = methods_text
    p.add_argument("model", help="the model file (TOML; a scenario file works too)")
    p.add_argument("data", nargs="+", help="one CSV file per maneuver")
    p.add_argument("--method", default="smoothing-ml",
                   help="a method below, or a plug-in file PATH.py (default smoothing-ml)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a method option (repeatable; each key once), below")
    p.add_argument("--weight", action="append", type=_strict_float, default=[], metavar="W",
                   help="maneuver weight, once per data file in order (default 1 each)")
    p.add_argument("--output", metavar="FILE.json",
                   help="write the JSON there instead of stdout")
    p.add_argument("--save-model", metavar="FITTED.toml",
                   help="also write the model file with the estimates as the parameters' "
                        "initial values and a [fit] table (method, CRBs)")

    p = sub.add_parser("compare", help="methods side by side on your data", formatter_class=raw,
                       description="Identify the model from the data files with several "
                       "methods; for each: converged, iterations, CPU (median of interleaved "
                       "fits), the exact negative log-likelihood at its estimates (one "
                       "yardstick for all), its distance from the best converged answer in "
                       "CRBs, and with --validate the fit % on other data (docs/cli.md).")
    p.lazy_epilog = methods_text
    p.add_argument("model", help="the model file (TOML)")
    p.add_argument("data", nargs="+", help="one CSV file per maneuver")
    p.add_argument("--methods", metavar="A,B", help="comma-separated methods: names, "
                   "NAME/LABEL (the same method again with its own options) or plug-in "
                   "files PATH.py (default " + ",".join(_default_compared()) + ")")
    p.add_argument("--option", action="append", default=[], metavar="LABEL:KEY=VALUE",
                   help="an option of one compared method (repeatable)")
    p.add_argument("--weight", action="append", type=_strict_float, default=[], metavar="W",
                   help="maneuver weight, once per data file in order (default 1 each)")
    p.add_argument("--repeats", type=_strict_int, default=3,
                   help="timed fits per method after the first (default 3; 0: the first "
                        "fit's CPU)")
    p.add_argument("--validate", action="append", default=[], metavar="VAL.csv",
                   help="a data file not used for the fit (repeatable): fit % of each "
                        "method's model on it")
    p.add_argument("--output", metavar="DIR", help="write compare.json, compare.csv, "
                   "compare_parameters.csv and compare.md there (default: the tables on "
                   "stdout)")

    p = sub.add_parser("validate", help="validate a fitted model on data: fit %%, whiteness, "
                       "figures", formatter_class=raw,
                       description="For each data file: the simulation from the least-squares "
                       "x0 and the one-step Kalman prediction at the fit's estimates, fit % "
                       "per output, the innovations' autocorrelation (99 % band ±2.576/√N), "
                       "the Ljung–Box test and the cross-correlation with the inputs. JSON on "
                       "stdout, or with --output DIR: validation.json, validation.csv, "
                       "STEM_signals.csv, STEM_correlation.csv and STEM.png per file.")
    p.add_argument("model", help="the model file (as given to identify, or FITTED.toml)")
    p.add_argument("fit", help="the JSON identify --output wrote (parameters → estimate)")
    p.add_argument("data", nargs="+", help="one CSV file per maneuver")
    p.add_argument("--lags", type=_strict_int, default=20,
                   help="autocorrelation lags and Ljung–Box degrees of freedom (default 20; "
                        "at most N − 2)")
    p.add_argument("--output", metavar="DIR", help="write the files there (created if missing)")

    p = sub.add_parser("simulate", help="simulate a scenario: model.toml + one CSV per maneuver",
                       formatter_class=raw,
                       description="Simulate a scenario or model file with a [simulation] "
                       "table; write DIR/model.toml and one DIR/MANEUVER.csv per maneuver.")
    p.lazy_epilog = _scenarios_text
    p.add_argument("scenario", help="a shipped scenario's name or a file's path (its "
                   "[simulation] table is required)")
    p.add_argument("--seed", type=_strict_int,
                   help="noise seed ≥ 0 (default: simulation.seed)")
    p.add_argument("--variant", help="write this variant's model file")
    p.add_argument("--output", required=True, metavar="DIR", help="created if missing")

    p = sub.add_parser("bench", help="run benchmark scenarios into a results folder",
                       formatter_class=raw, description="Run every (variant, method, seed) "
                       "cell of the scenarios on identical data; write the result files and "
                       "REPORT.md into --output.")
    p.lazy_epilog = _bench_text
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="a shipped scenario's name or a scenario file's path, or a speed "
                        "study: perf, scaling (default: the shipped scenarios with "
                        "[bench] default = true)")
    p.add_argument("--methods", metavar="A,B", help="comma-separated method names (default: "
                   "the scenario's bench.methods)")
    p.add_argument("--seeds", type=_strict_int, default=None,
                   help="noise realizations per scenario (default: the scenario's bench.seeds, 1)")
    p.add_argument("--jobs", type=_strict_int, default=1,
                   help="worker processes (default 1)")
    p.add_argument("--output", default="results", metavar="DIR",
                   help="result folder (default results)")
    p.add_argument("--quick", action="store_true", help="fewer repeats and sizes")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="fit the Monte Carlo cells on a dask.distributed scheduler at ADDRESS "
                        "('local': start a LocalCluster of --jobs worker processes)")
    p.add_argument("--resume", action="store_true",
                   help="reuse what an interrupted run of the same command finished")

    p = sub.add_parser("report", help="figures and REPORT.md from a results folder",
                       description="Rebuild REPORT.md and the figures from the CSV files of "
                       "a results folder (runs no method).")
    p.add_argument("dir", help="a folder bench wrote")
    return ap


def _strict_int(text):
    """An integer option: ASCII digits with an optional sign (no '1_0', no other scripts'
    digits)."""
    import re
    if not re.fullmatch(r"[+-]?[0-9]+", text.strip(), re.ASCII):
        raise argparse.ArgumentTypeError(f"invalid int value: {quote(text)}")
    return int(text)


def _strict_float(text):
    """A number option: ASCII digits, an optional fraction and exponent (no '1_0', no
    other scripts' digits; nan and inf are refused by the option's own range check)."""
    from .data import _plain
    try:
        if not _plain(text):
            raise ValueError
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {quote(text)}") from None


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
    from .api import load_data, run_method
    from .data import atomic_write
    from .io import check_output_file
    from .model import load_model
    inputs = [args.model, *args.data]
    if args.output is not None:
        check_output_file(args.output, "--output", inputs)
    if args.save_model is not None:
        check_output_file(args.save_model, "--save-model", inputs)
    if args.output is not None and args.save_model is not None and \
            Path(args.output).resolve() == Path(args.save_model).resolve():
        raise InputError("option", "--save-model", "the same file as --output")
    model = load_model(args.model)
    dataset = load_data(model, args.data, args.weight or None)
    result = run_method(model, dataset, args.method, args.option, sources=args.data)
    text = json.dumps(result.to_json(), indent=1)
    if args.save_model:
        result.save_model(args.save_model)
    if args.output:
        atomic_write(args.output, text + "\n")
        print(f"wrote {args.output}" + (f" and {args.save_model}" if args.save_model else ""))
    else:
        print(text)
        if args.save_model:
            print(f"wrote {args.save_model}", file=sys.stderr)
    return 0


def _default_compared():
    from .comparison import DEFAULT_METHODS
    return DEFAULT_METHODS


def cmd_compare(args):
    from .api import load_data
    from .comparison import OUTPUT_FILES, compare, entries, markdown, write
    from .io import check_output_dir
    from .model import load_model
    if args.repeats < 0:
        raise InputError("option", "--repeats", "must be ≥ 0")
    inputs = [args.model, *args.data, *args.validate]
    out = check_output_dir(args.output, "--output", files=OUTPUT_FILES, inputs=inputs) \
        if args.output is not None else None
    compared = entries(args.methods, args.option)
    model = load_model(args.model)
    dataset = load_data(model, args.data, args.weight or None)
    val = load_data(model, args.validate) if args.validate else None
    doc = compare(model, dataset, compared, args.repeats, val, sources=args.data)
    if out is None:
        print(markdown(doc), end="")
        return 0
    write(out, doc)
    print(f"wrote {out}: " + ", ".join(OUTPUT_FILES))
    return 0


def cmd_validate(args):
    from .api import load_data
    from .io import check_output_dir
    from .model import load_model
    from .validate import output_files, read_fit, validation, write_validation
    if args.lags < 1:
        raise InputError("option", "--lags", "must be ≥ 1")
    out = None
    if args.output is not None:
        out = check_output_dir(args.output, "--output", files=output_files(args.data),
                               inputs=[args.model, args.fit, *args.data])
    model = load_model(args.model)
    theta = read_fit(args.fit, model)
    dataset = load_data(model, args.data)
    doc, series = validation(model, theta, dataset, args.lags, files=args.data,
                             source=args.fit)
    doc = {"model": args.model, "fit": args.fit, **doc}
    if out is None:
        print(json.dumps(doc, indent=1))
        return 0
    write_validation(out, model, doc, series)
    print(f"wrote {out}: validation.json, validation.csv and {len(series)} figure(s)")
    return 0


def cmd_simulate(args):
    from .data import atomic_write, write_csv
    from .io import check_output_dir
    from .scenario import check_simulation
    from .simulate import find_scenario, model_document, toml_dumps
    if args.seed is not None and args.seed < 0:
        raise InputError("option", "--seed", "must be ≥ 0")
    scenario = find_scenario(args.scenario)
    if "simulation" not in scenario.doc:
        raise InputError(args.scenario, "simulation", "missing: nothing to simulate (add a "
                         "[simulation] table: seed, samples, [[simulation.maneuvers]])")
    if args.variant and args.variant not in scenario.variants:
        raise InputError("option", "--variant", f"unknown variant {quote(args.variant)} "
                         f"(known: {', '.join(scenario.variants)})")
    check_simulation(scenario)
    mans = scenario.doc["simulation"].get("maneuvers") or [{"name": "maneuver"}]
    files = ["model.toml"] + [f"{m.get('name', f'maneuver{j + 1}')}.csv"
                              for j, m in enumerate(mans)]
    out = check_output_dir(args.output, "--output", files=files, inputs=[scenario.path])
    model = scenario.model(args.variant)
    dataset = scenario.simulate(args.seed, raw=True)
    text = toml_dumps(model_document(scenario, args.variant))
    atomic_write(out / "model.toml", text)
    for man in dataset.maneuvers:
        write_csv(out / f"{man.name}.csv", model, man)
    print(f"wrote {out / 'model.toml'} and {len(dataset.maneuvers)} CSV file(s)")
    return 0


def cmd_bench(args):
    from .harness import run_bench
    return run_bench(args)


def cmd_report(args):
    from .io import check_output_dir
    from .report import write_report
    folder = Path(args.dir)
    if folder.exists() or folder.is_symlink():   # a missing folder: "no results here"
        check_output_dir(folder, "DIR", files=["REPORT.md"], patterns=("*.png",))
    write_report(folder)
    print(f"wrote {Path(args.dir) / 'REPORT.md'}")
    return 0


COMMANDS = {"list": cmd_list, "identify": cmd_identify, "compare": cmd_compare,
            "validate": cmd_validate,
            "simulate": cmd_simulate, "bench": cmd_bench, "report": cmd_report}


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
    except BrokenPipeError:     # stdout closed by the reader (`idbench … | head`): quietly
        import os
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except Exception as exc:  # anything else: one line, exit 1
        text = one_line(f"{type(exc).__name__}: {exc}")
        sys.stderr.write(f"idbench: internal error: {text[:500]}\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
