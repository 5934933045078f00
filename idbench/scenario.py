"""A scenario as the benchmark sees it: the file checked before anything runs, and what its
report shows (the ``[bench.report]`` table).

``[bench.report]`` keys (all optional; docs/results.md):

* ``title``, ``intro``: the heading of the scenario's part of REPORT.md and a paragraph
  under it (default: the scenario's name and ``description``);
* ``sections``: the scenario's sections, in order, from :data:`SECTIONS` (default: chosen
  from what the file has, :func:`default_sections`);
* ``claims``: rows of ``reference/paper_claims.csv`` that apply — a claim's text, or a
  table ``{ claim = "…", variants = ["…"] }`` limiting it to some variants. CPU-ratio
  claims (``gradient_cpu_ratio``, ``total_cpu_ratio``, ``per_iteration_cpu_ratio``
  ``METHOD/BASELINE (…)``) fill ratios.csv's ``paper_ratio``; ``iterations METHOD (…)``
  the paper's column of the iteration table;
* ``[bench.report.titles]``, ``[bench.report.notes]``: a section's heading (figures: the
  figure's title) and a paragraph after it, by section name;
* ``[bench.report.fig2]`` ``parameter``: the parameter of the convergence panel (default:
  the first);
* ``[bench.report.estimates]`` ``reference`` (a file of ``reference/``), ``key`` (its
  parameter column), ``columns`` {column: heading} shown beside the estimates, ``start``
  (show the start values; default true), ``digits`` (decimals; default 3);
* ``[bench.report.modes]`` ``reference`` (a file of ``reference/`` with columns mode, kind,
  and ``column``), ``column``, ``label``: the modes to find among each model's eigenvalues
  (default: the truth's own modes).

Every CPU-ratio, timing and iteration table covers all scenarios whatever they declare.
"""
from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

from .errors import InputError
from .simulate import find_scenario

REFERENCE = Path(__file__).resolve().parent / "reference"
MANIFEST = "scenarios.json"   # a results folder's report declarations (idbench report)
PAPER_METHODS = ("smoothing-id", "filter-error-ml", "augmented-smoother")

SECTIONS = {
    "table1": "the paper's Table 1 beside the estimates and CRBs of the first seed "
              "(reference/paper_table1.csv; also table1.csv)",
    "estimates": "estimates ± CRB of the first seed beside the truth (and reference columns)",
    "within-3crb": "fraction of the estimates within 3 CRB of the truth, over all seeds",
    "monte-carlo": "mean, scatter and CRB coverage of the estimates over the seeds",
    "initial-states": "each maneuver's estimated initial state beside the truth",
    "modes": "continuous-time eigenvalues of the truth, the start and each estimate",
    "validation": "responses on the held-out validation maneuvers (figure and RMS errors)",
    "ratios": "the scenario's CPU ratios on their own",
    "fig1": "the cost contours on [bench.grid] with each method's initial −∇J",
    "fig2": "convergence of the cost and of one parameter, first seed",
}
RATIO_CLAIMS = {"gradient_cpu_ratio": "gradient", "total_cpu_ratio": "total",
                "per_iteration_cpu_ratio": "iteration"}
REPORT_KEYS = {"title", "intro", "sections", "claims", "titles", "notes", "fig2",
               "estimates", "modes"}


def load(spec):
    """The scenario ``spec`` (a shipped name or a path), checked (:func:`validate`)."""
    scenario = find_scenario(spec)
    validate(scenario)
    return scenario


def digest(path):
    """A short hash of a scenario file's bytes (the campaign's pieces are keyed by it)."""
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:16]


def bench_settings(scenario, variant=None):
    """The scenario's [bench] table (with a variant's overrides merged in)."""
    return scenario.settings(variant).get("bench", {}) if variant else \
        scenario.doc.get("bench", {})


def _table(src, doc, key, where=None):
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise InputError(src, where or key, "must be a table")
    return value


def _positive_int(src, doc, key, where):
    if key in doc and (isinstance(doc[key], bool) or not isinstance(doc[key], int)
                       or doc[key] < 1):
        raise InputError(src, where, "must be a positive integer")


def validate(scenario):
    """InputError (naming the file and the key) unless the scenario can run: a
    [simulation] table, a true value for every parameter, a valid model for the truth and
    for every variant, known methods and valid options in [bench], a [bench.grid] of two
    parameters, validation outputs among the outputs, input designs that simulate, and a
    valid [bench.report] (:func:`report_spec`)."""
    src, doc = scenario.path, scenario.doc
    if "simulation" not in doc:
        raise InputError(src, "simulation", "missing: a scenario needs a [simulation] table "
                         "(seed, samples, maneuvers)")
    sim = _table(src, doc, "simulation")
    for key in ("maneuvers", "validation"):
        if key in sim and (not isinstance(sim[key], list)
                           or not all(isinstance(m, dict) for m in sim[key])):
            raise InputError(src, f"simulation.{key}", "must be an array of tables")
    pars = _table(src, doc, "parameters")
    for name, spec in pars.items():
        if not isinstance(spec, dict) or "true" not in spec:
            raise InputError(src, f"parameters.{name}", "a scenario needs a 'true' value "
                             "for every parameter (the truth it simulates)")
    truth = scenario.truth
    variants = _table(src, doc, "variants")
    for v in variants:
        if not isinstance(variants[v], dict):
            raise InputError(src, f"variants.{v}", "must be a table")
        scenario.model(v)
    bench = _table(src, doc, "bench")
    _positive_int(src, bench, "seeds", "bench.seeds")
    _positive_int(src, bench, "repeats", "bench.repeats")
    methods = bench.get("methods", list(PAPER_METHODS))
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise InputError(src, "bench.methods", "must be an array of method names")
    from .method import registry
    reg = registry()
    for m in methods:
        if m.split("/", 1)[0] not in reg:
            raise InputError(src, "bench.methods", f"unknown method {m!r} (known: "
                             f"{', '.join(sorted(reg))})")
    for v in scenario.variants:
        opts = _table(src, bench_settings(scenario, v), "options", "bench.options")
        for m in opts:
            base = m.split("/", 1)[0]
            if base not in reg:
                raise InputError(src, f"bench.options.{m}", "not a known method")
            if reg[base].cls is None:
                continue
            try:
                method_options(scenario, reg[base].cls(), v, label=m)
            except InputError as exc:
                raise InputError(src, f"bench.options.{m}.{exc.field}", exc.message) from None
    grid = _table(src, bench, "grid", "bench.grid")
    if grid:
        if len(grid) != 2:
            raise InputError(src, "bench.grid", "needs exactly two parameters")
        for name, spec in grid.items():
            if name not in truth.names:
                raise InputError(src, f"bench.grid.{name}", "not a parameter")
            if (not isinstance(spec, list) or len(spec) != 3
                    or not all(isinstance(x, (int, float)) for x in spec)
                    or not spec[0] < spec[1] or int(spec[2]) < 2):
                raise InputError(src, f"bench.grid.{name}", "must be [low, high, points] "
                                 "with low < high and points ≥ 2")
    outs = bench.get("validation_outputs", [])
    for o in outs if isinstance(outs, list) else [None]:
        if o not in truth.outputs:
            raise InputError(src, "bench.validation_outputs", f"{o!r} is not an output")
    scenario.simulate()
    if sim.get("validation"):
        scenario.simulate(which="validation")
    report_spec(scenario)
    return scenario


def method_options(scenario, method, variant=None, label=None):
    """A method's options from the scenario's [bench.options.METHOD] (variant merged); a
    bench label "METHOD/NAME" (the same method run twice, e.g. "smoothing-id/newton") takes
    [bench.options."METHOD/NAME"] over them."""
    tables = bench_settings(scenario, variant or None).get("options", {})
    opts = dict(tables.get(method.name, {}))
    if label and label != method.name:
        opts.update(tables.get(label, {}))
    return method.parse_options({k: str(v).lower() if isinstance(v, bool) else str(v)
                                 for k, v in opts.items()})


# -- what the report shows ---------------------------------------------------------------

def default_sections(doc):
    """The sections of a scenario without ``sections``: the estimates, their Monte Carlo
    check, the initial states when they are unknown, modes and validation when the file
    has validation maneuvers, Fig. 1 when it has a [bench.grid], the convergence figure."""
    out = ["estimates", "monte-carlo"]
    cov = doc.get("initial_state", {}).get("covariance", "diffuse")
    known = isinstance(cov, list) and not any(
        x for row in cov for x in (row if isinstance(row, list) else [row]))
    if not known:
        out.append("initial-states")
    if doc.get("simulation", {}).get("validation"):
        out += ["modes", "validation"]
    if doc.get("bench", {}).get("grid"):
        out.append("fig1")
    return out + ["fig2"]


def read_claims():
    """reference/paper_claims.csv: {claim: value (a number where it is one)}."""
    with open(REFERENCE / "paper_claims.csv") as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for r in rows:
        try:
            out[r["claim"]] = float(r["value"])
        except ValueError:
            out[r["claim"]] = r["value"]
    return out


def parse_claim(text):
    """("ratio", measure, method, baseline) or ("iterations", method) from a claim's text,
    None for claims that are not numbers idbench measures."""
    head = text.split(" (")[0].split()
    if len(head) == 2 and head[0] in RATIO_CLAIMS and head[1].count("/") == 1:
        method, base = head[1].split("/")
        return ("ratio", RATIO_CLAIMS[head[0]], method, base)
    if len(head) == 2 and head[0] == "iterations":
        return ("iterations", head[1])
    return None


def report_spec(scenario):
    """The scenario's [bench.report] table, checked, with every default filled in: a
    plain dict (JSON), so that ``idbench report`` needs only the results folder."""
    src, doc = scenario.path, scenario.doc
    rep = doc.get("bench", {}).get("report", {})
    if not isinstance(rep, dict):
        raise InputError(src, "bench.report", "must be a table")
    for key in rep:
        if key not in REPORT_KEYS:
            raise InputError(src, f"bench.report.{key}", f"unknown key (known: "
                             f"{', '.join(sorted(REPORT_KEYS))})")
    sections = rep.get("sections", default_sections(doc))
    if not isinstance(sections, list):
        raise InputError(src, "bench.report.sections", "must be an array of section names")
    for s in sections:
        if s not in SECTIONS:
            raise InputError(src, "bench.report.sections", f"unknown section {s!r} (known: "
                             f"{', '.join(SECTIONS)})")
    names = [str(k) for k in doc.get("parameters", {})]
    known = read_claims()
    claims = []
    for i, c in enumerate(rep.get("claims", [])):
        where = f"bench.report.claims[{i}]"
        c = {"claim": c} if isinstance(c, str) else c
        if not isinstance(c, dict) or set(c) - {"claim", "variants"} or "claim" not in c:
            raise InputError(src, where, "must be a claim's text or a table "
                             "{ claim = \"…\", variants = [\"…\"] }")
        if c["claim"] not in known:
            raise InputError(src, where, f"no such row in reference/paper_claims.csv: "
                             f"{c['claim']!r}")
        parsed = parse_claim(c["claim"])
        if parsed is None or not isinstance(known[c["claim"]], float):
            raise InputError(src, where, "not a CPU-ratio or iteration claim")
        variants = c.get("variants")
        for v in variants or []:
            if v not in scenario.variants:
                raise InputError(src, f"{where}.variants", f"unknown variant {v!r}")
        claims.append({"claim": c["claim"], "value": known[c["claim"]],
                       "parsed": list(parsed), "variants": variants})
    titles, notes = (_table(src, rep, k, f"bench.report.{k}") for k in ("titles", "notes"))
    for what, table in (("titles", titles), ("notes", notes)):
        for k, v in table.items():
            if k not in SECTIONS or not isinstance(v, str):
                raise InputError(src, f"bench.report.{what}.{k}", "must name a section and "
                                 "be a string")
    fig2 = _table(src, rep, "fig2", "bench.report.fig2")
    param = fig2.get("parameter", names[0] if names else "")
    if param not in names:
        raise InputError(src, "bench.report.fig2.parameter", f"{param!r} is not a parameter")
    est = dict(_table(src, rep, "estimates", "bench.report.estimates"))
    for key, kind in (("digits", int), ("start", bool), ("columns", dict), ("key", str),
                      ("reference", str)):
        if key in est and (not isinstance(est[key], kind)
                           or (kind is int and isinstance(est[key], bool))):
            raise InputError(src, f"bench.report.estimates.{key}", f"must be {kind.__name__}")
    if "reference" in est and "key" not in est:
        raise InputError(src, "bench.report.estimates.key", "needed with a reference")
    modes = dict(_table(src, rep, "modes", "bench.report.modes"))
    if "reference" in modes and "column" not in modes:
        raise InputError(src, "bench.report.modes.column", "needed with a reference")
    for where, table, need in (("estimates", est, ("key",)), ("modes", modes, ("column",))):
        if "reference" in table:
            path = REFERENCE / str(table["reference"])
            if not path.is_file():
                raise InputError(src, f"bench.report.{where}.reference",
                                 f"no file {table['reference']!r} in idbench/reference")
            with open(path) as fh:
                head = next(csv.reader(fh), [])
            cols = list(table.get("columns", {})) + [table.get(k) for k in need]
            if where == "modes":
                cols += ["mode", "kind"]
            for col in cols:
                if col not in head:
                    raise InputError(src, f"bench.report.{where}", f"column {col!r} not in "
                                     f"{table['reference']}")
    return {"name": scenario.name, "path": scenario.path,
            "description": doc.get("description", ""),
            "title": rep.get("title", f"Scenario {scenario.name}"),
            "intro": rep.get("intro", doc.get("description", "")),
            "sections": sections, "claims": claims, "titles": titles, "notes": notes,
            "fig2": {"parameter": param}, "estimates": est, "modes": modes}


def ratio_claims(spec):
    """{(measure, method, baseline, variant or None): the paper's ratio} of a report spec."""
    out = {}
    for c in spec.get("claims", []):
        kind, *rest = c["parsed"]
        if kind == "ratio":
            for v in c.get("variants") or [None]:
                out[(*rest, v)] = c["value"]
    return out


def paper_ratio(claims, measure, method, baseline, variant):
    return claims.get((measure, method, baseline, variant),
                      claims.get((measure, method, baseline, None), math.nan))


def iteration_claims(spec):
    """{(method, variant or None): the paper's iteration count} of a report spec."""
    out = {}
    for c in spec.get("claims", []):
        kind, *rest = c["parsed"]
        if kind == "iterations":
            for v in c.get("variants") or [None]:
                out[(rest[0], v)] = int(c["value"])
    return out


def paper_table1():
    """reference/paper_table1.csv: {(variant, parameter, method): (estimate, crb)}."""
    with open(REFERENCE / "paper_table1.csv") as fh:
        return {(r["variant"], r["parameter"], r["method"]): (float(r["estimate"]),
                                                              float(r["crb"]))
                for r in csv.DictReader(fh)}
