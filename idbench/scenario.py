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

A key of [bench] (:data:`BENCH_KEYS`), of a variant's [bench] (only ``methods`` and
``options``: :data:`VARIANT_BENCH_KEYS`), of [bench.report] or of any table in it (a claim
table, ``fig2``, ``estimates``, ``modes``; ``titles`` and ``notes`` are keyed by section)
that is not known is an InputError at that key, e.g. ``bench.report.claims[2].varients``,
with the known key nearest to it ("did you mean 'variants'?", :func:`idbench.model.did_you_mean`).
"""
from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

from .data import measured_inputs
from .errors import InputError, quote
from .model import _unknown, did_you_mean
from .simulate import find_scenario

REFERENCE = Path(__file__).resolve().parent / "reference"
MANIFEST = "scenarios.json"   # a results folder's report declarations (idbench report)
PAPER_METHODS = ("smoothing-id", "filter-error-ml", "augmented-smoother")
MAX_SEEDS = 1_000_000         # noise realizations of a campaign (bench --seeds, bench.seeds)
MAX_REPEATS = 10_000          # timed repeats (bench.repeats)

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
BENCH_KEYS = {"default", "methods", "seeds", "repeats", "options", "grid",
              "validation_outputs", "report"}
VARIANT_BENCH_KEYS = {"methods", "options"}     # what a variant's [bench] may override
CLAIM_KEYS = {"claim", "variants"}
FIG2_KEYS = {"parameter"}
ESTIMATES_KEYS = {"reference", "key", "columns", "start", "digits"}
MODES_KEYS = {"reference", "column", "label"}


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
    for every variant, known keys (module doc), methods and valid options in [bench], a
    [bench.grid] of two parameters, validation outputs among the outputs, input designs
    that simulate, and a valid [bench.report] (:func:`report_spec`)."""
    src, doc = scenario.path, scenario.doc
    if "simulation" not in doc:
        raise InputError(src, "simulation", "missing: a scenario needs a [simulation] table "
                         "(seed, samples, maneuvers)")
    sim = _table(src, doc, "simulation")
    pars = _table(src, doc, "parameters")
    for name, spec in pars.items():
        if not isinstance(spec, dict) or "true" not in spec:
            raise InputError(src, f"parameters.{name}", "a scenario needs a 'true' value "
                             "for every parameter (the truth it simulates)")
    truth = check_simulation(scenario)
    variants = _table(src, doc, "variants")
    for v in variants:
        if not isinstance(variants[v], dict):
            raise InputError(src, f"variants.{v}", "must be a table")
        scenario.model(v)
        _unknown(src, f"variants.{v}.bench", _table(src, variants[v], "bench",
                                                    f"variants.{v}.bench"), VARIANT_BENCH_KEYS)
    bench = _table(src, doc, "bench")
    _unknown(src, "bench", bench, BENCH_KEYS)
    if "default" in bench and not isinstance(bench["default"], bool):
        raise InputError(src, "bench.default", "must be true or false")
    _positive_int(src, bench, "seeds", "bench.seeds")
    _positive_int(src, bench, "repeats", "bench.repeats")
    for key, most in (("seeds", MAX_SEEDS), ("repeats", MAX_REPEATS)):
        if key in bench and bench[key] > most:
            raise InputError(src, f"bench.{key}", f"{bench[key]}: at most {most}")
    methods = bench.get("methods", list(PAPER_METHODS))
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise InputError(src, "bench.methods", "must be an array of method names")
    from .method import registry
    reg = registry()
    for m in methods:
        if m.split("/", 1)[0] not in reg:
            raise InputError(src, "bench.methods", f"unknown method {quote(m)} (known: "
                             f"{', '.join(sorted(reg))}){did_you_mean(m.split('/', 1)[0], reg)}")
    for v in scenario.variants:
        own = bench_settings(scenario, v).get("methods", methods)
        if not isinstance(own, list) or not all(isinstance(m, str) and m.split("/", 1)[0]
                                                in reg for m in own):
            raise InputError(src, f"variants.{v}.bench.methods", "must be an array of known "
                             f"method names (known: {', '.join(sorted(reg))})")
        opts = _table(src, bench_settings(scenario, v), "options", "bench.options")
        for m in opts:
            base = m.split("/", 1)[0]
            if base not in reg:
                raise InputError(src, f"bench.options.{m}", "not a known method (known: "
                                 f"{', '.join(sorted(reg))}){did_you_mean(base, reg)}")
            if not isinstance(opts[m], dict):
                raise InputError(src, f"bench.options.{m}", "must be a table of options")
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
                raise InputError(src, f"bench.grid.{name}", "not a parameter (parameters: "
                                 f"{', '.join(truth.names)}){did_you_mean(name, truth.names)}")
            if (not isinstance(spec, list) or len(spec) != 3
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                               and math.isfinite(x) for x in spec)
                    or not spec[0] < spec[1] or not 2 <= int(spec[2]) <= 1000):
                raise InputError(src, f"bench.grid.{name}", "must be [low, high, points] "
                                 "with low < high and points ≥ 2")
    outs = bench.get("validation_outputs", [])
    for o in outs if isinstance(outs, list) else [None]:
        if o not in truth.outputs:
            raise InputError(src, "bench.validation_outputs", f"{quote(o)} is not an output")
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
    _unknown(src, "bench.report", rep, REPORT_KEYS)
    sections = rep.get("sections", default_sections(doc))
    if not isinstance(sections, list):
        raise InputError(src, "bench.report.sections", "must be an array of section names")
    for s in sections:
        if not isinstance(s, str) or s not in SECTIONS:
            raise InputError(src, "bench.report.sections", f"unknown section {quote(s)} (known: "
                             f"{', '.join(SECTIONS)}){did_you_mean(s, SECTIONS)}")
    names = [str(k) for k in doc.get("parameters", {})]
    known = read_claims()
    claims = []
    if not isinstance(rep.get("claims", []), list):
        raise InputError(src, "bench.report.claims", "must be an array of claims (a claim's "
                         "text or a table { claim = \"…\", variants = [\"…\"] })")
    for i, c in enumerate(rep.get("claims", [])):
        where = f"bench.report.claims[{i}]"
        c = {"claim": c} if isinstance(c, str) else c
        if not isinstance(c, dict):
            raise InputError(src, where, "must be a claim's text or a table "
                             "{ claim = \"…\", variants = [\"…\"] }")
        _unknown(src, where, c, CLAIM_KEYS)
        if "claim" not in c:
            raise InputError(src, f"{where}.claim", "missing (the claim's text, a row of "
                             "reference/paper_claims.csv)")
        if not isinstance(c["claim"], str) or c["claim"] not in known:
            raise InputError(src, where, f"no such row in reference/paper_claims.csv: "
                             f"{quote(c['claim'])}")
        parsed = parse_claim(c["claim"])
        if parsed is None or not isinstance(known[c["claim"]], float):
            raise InputError(src, where, "not a CPU-ratio or iteration claim")
        variants = c.get("variants")
        if variants is not None and (not isinstance(variants, list)
                                     or not all(isinstance(v, str) for v in variants)):
            raise InputError(src, f"{where}.variants", "must be a list of variant names")
        for v in variants or []:
            if v not in scenario.variants:
                raise InputError(src, f"{where}.variants", f"unknown variant {quote(v)}"
                                 f"{did_you_mean(v, scenario.variants)}")
        claims.append({"claim": c["claim"], "value": known[c["claim"]],
                       "parsed": list(parsed), "variants": variants})
    titles, notes = (_table(src, rep, k, f"bench.report.{k}") for k in ("titles", "notes"))
    for what, table in (("titles", titles), ("notes", notes)):
        _unknown(src, f"bench.report.{what}", table, SECTIONS)      # keyed by section
        for k, v in table.items():
            if not isinstance(v, str):
                raise InputError(src, f"bench.report.{what}.{k}", "must be a string")
    fig2 = _table(src, rep, "fig2", "bench.report.fig2")
    _unknown(src, "bench.report.fig2", fig2, FIG2_KEYS)
    param = fig2.get("parameter", names[0] if names else "")
    if param not in names:
        raise InputError(src, "bench.report.fig2.parameter", f"{quote(param)} is not a "
                         f"parameter{did_you_mean(param, names)}")
    est = dict(_table(src, rep, "estimates", "bench.report.estimates"))
    _unknown(src, "bench.report.estimates", est, ESTIMATES_KEYS)
    for key, kind in (("digits", int), ("start", bool), ("columns", dict), ("key", str),
                      ("reference", str)):
        if key in est and (not isinstance(est[key], kind)
                           or (kind is int and isinstance(est[key], bool))):
            raise InputError(src, f"bench.report.estimates.{key}", f"must be {kind.__name__}")
    if "reference" in est and "key" not in est:
        raise InputError(src, "bench.report.estimates.key", "needed with a reference")
    modes = dict(_table(src, rep, "modes", "bench.report.modes"))
    _unknown(src, "bench.report.modes", modes, MODES_KEYS)
    if "reference" in modes and "column" not in modes:
        raise InputError(src, "bench.report.modes.column", "needed with a reference")
    for where, table, need in (("estimates", est, ("key",)), ("modes", modes, ("column",))):
        if "reference" in table:
            path = REFERENCE / str(table["reference"])
            if not path.is_file():
                raise InputError(src, f"bench.report.{where}.reference",
                                 f"no file {quote(table['reference'])} in idbench/reference")
            with open(path) as fh:
                head = next(csv.reader(fh), [])
            cols = list(table.get("columns", {})) + [table.get(k) for k in need]
            if where == "modes":
                cols += ["mode", "kind"]
            for col in cols:
                if col not in head:
                    raise InputError(src, f"bench.report.{where}", f"column {quote(col)} not in "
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


# -- the [simulation] table, checked field by field ---------------------------------------

MAX_SAMPLES = 10_000_000      # samples per simulated maneuver
MAX_MANEUVERS = 1000
SIM_KEYS = {"seed", "samples", "initial_state", "unmeasured", "maneuvers", "validation"}
MANEUVER_KEYS = {"name", "samples", "initial_state", "unmeasured", "weight", "inputs"}
DESIGN_KEYS = {"zero": (), "step": (), "values": ("values",), "doublet": ("width",),
               "3211": ("width",), "pulse": ("width",), "random-steps": ("width", "seed"),
               "sweep": ("f0", "f1")}
COMMON_DESIGN_KEYS = ("design", "amplitude", "start")


def _int(src, where, value, low, high=None):
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(src, where, f"must be an integer, got {quote(value)}")
    if value < low or (high is not None and value > high):
        bound = f"≥ {low}" if high is None else f"between {low} and {high}"
        raise InputError(src, where, f"must be an integer {bound}, got {value}")
    return value


def _finite(src, where, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(src, where, f"must be a number, got {quote(value)}")
    try:
        v = float(value)
    except OverflowError:
        raise InputError(src, where, "too large for a float") from None
    if not math.isfinite(v):
        raise InputError(src, where, f"must be finite, got {quote(value)}")
    return v


def _design(src, where, spec, N):
    if not isinstance(spec, dict):
        raise InputError(src, where, "must be a table { design = …, … }")
    kind = spec.get("design")
    if not isinstance(kind, str) or kind not in DESIGN_KEYS:
        raise InputError(src, f"{where}.design", f"unknown input design {quote(kind)} (known: "
                         f"{', '.join(DESIGN_KEYS)})" if "design" in spec else
                         "missing (an input needs a 'design')")
    _unknown(src, where, spec, COMMON_DESIGN_KEYS + DESIGN_KEYS[kind])
    if "amplitude" in spec:
        _finite(src, f"{where}.amplitude", spec["amplitude"])
    if "start" in spec:
        _int(src, f"{where}.start", spec["start"], 0, MAX_SAMPLES)   # cut at N
    if "width" in spec:
        _int(src, f"{where}.width", spec["width"], 1, MAX_SAMPLES)
    if "seed" in spec:
        _int(src, f"{where}.seed", spec["seed"], 0)
    for key in ("f0", "f1"):
        if key in spec:
            _finite(src, f"{where}.{key}", spec[key])
    if kind == "values":
        vals = spec.get("values")
        if not isinstance(vals, list) or len(vals) > MAX_SAMPLES:
            raise InputError(src, f"{where}.values", "must be a list of numbers (at most "
                             f"{MAX_SAMPLES})")
        for i, v in enumerate(vals):
            _finite(src, f"{where}.values[{i}]", v)


def check_simulation(scenario):
    """InputError (naming the file and the key) unless the [simulation] table can be
    simulated: known keys only; ``seed`` an integer ≥ 0; ``samples`` an integer in
    1 … :data:`MAX_SAMPLES`; ``initial_state`` n finite numbers; ``unmeasured`` sample
    indices inside the record; maneuvers with distinct file-name ``name``s, a positive
    finite ``weight`` and ``inputs`` naming recorded inputs with valid designs (known
    ``design``, its own keys only, numbers finite, ``start`` inside the record, ``width``
    ≥ 1). Returns the truth model."""
    src, doc = scenario.path, scenario.doc
    sim = doc.get("simulation", {})
    if not isinstance(sim, dict):
        raise InputError(src, "simulation", "must be a table")
    truth = scenario.truth
    recorded = set(measured_inputs(truth))
    _unknown(src, "simulation", sim, SIM_KEYS)
    if "seed" in sim:
        _int(src, "simulation.seed", sim["seed"], 0)
    N0 = _int(src, "simulation.samples", sim["samples"], 1, MAX_SAMPLES) \
        if "samples" in sim else 100

    def state(where, value):
        if not isinstance(value, list) or len(value) != truth.n:
            plural = "s" if truth.n != 1 else ""
            raise InputError(src, where, f"must list {truth.n} number{plural} (one per state: "
                             f"{', '.join(truth.states)}), got {quote(value)}")
        for i, v in enumerate(value):
            _finite(src, f"{where}[{i}]", v)

    def unmeasured(where, value, N):
        if not isinstance(value, list):
            raise InputError(src, where, "must be a list of sample indices")
        for i, k in enumerate(value):
            _int(src, f"{where}[{i}]", k, 0, N - 1)

    if "initial_state" in sim:
        state("simulation.initial_state", sim["initial_state"])
    for key in ("maneuvers", "validation"):
        mans = sim.get(key, [])
        if not isinstance(mans, list) or not all(isinstance(m, dict) for m in mans):
            raise InputError(src, f"simulation.{key}", "must be an array of tables")
        if len(mans) > MAX_MANEUVERS:
            raise InputError(src, f"simulation.{key}", f"{len(mans)} maneuvers: at most "
                             f"{MAX_MANEUVERS}")
        names = set()
        for j, spec in enumerate(mans):
            where = f"simulation.{key}[{j}]"
            _unknown(src, where, spec, MANEUVER_KEYS)
            name = spec.get("name", f"maneuver{j + 1}")
            if (not isinstance(name, str) or not name or name in (".", "..")
                    or name.startswith(".") or any(c in name for c in "/\\\0")
                    or not name.isprintable() or len(name) > 200):
                raise InputError(src, f"{where}.name", "must be a file name stem (no '/', "
                                 f"'\\', leading '.', control characters), got {quote(name)}")
            if name in names:
                raise InputError(src, f"{where}.name", f"{quote(name)} repeats (one CSV file "
                                 "per maneuver)")
            names.add(name)
            N = _int(src, f"{where}.samples", spec["samples"], 1, MAX_SAMPLES) \
                if "samples" in spec else N0
            if "initial_state" in spec:
                state(f"{where}.initial_state", spec["initial_state"])
            if "unmeasured" in spec or "unmeasured" in sim:
                fld = f"{where}.unmeasured" if "unmeasured" in spec else "simulation.unmeasured"
                unmeasured(fld, spec.get("unmeasured", sim.get("unmeasured")), N)
            if "weight" in spec and (_finite(src, f"{where}.weight", spec["weight"]) <= 0):
                raise InputError(src, f"{where}.weight", "must be positive")
            inputs = spec.get("inputs", {})
            if not isinstance(inputs, dict):
                raise InputError(src, f"{where}.inputs", "must be a table "
                                 "{ INPUT = { design = …, … }, … }")
            for name_u, design in inputs.items():
                if name_u not in recorded:
                    raise InputError(src, f"{where}.inputs.{name_u}", "not a recorded input "
                                     f"of the model (inputs: {', '.join(sorted(recorded))})")
                _design(src, f"{where}.inputs.{name_u}", design, N)
    if not sim.get("maneuvers") and "unmeasured" in sim:
        unmeasured("simulation.unmeasured", sim["unmeasured"], N0)
    return truth
