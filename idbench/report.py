"""Figures and REPORT.md from a results folder's files only (docs/results.md).

Nothing here runs a method, and nothing here knows a scenario by name. What a scenario's
part of the report shows is its declaration (``[bench.report]`` of its file,
:mod:`idbench.scenario`), which ``idbench bench`` copies into the folder's scenarios.json;
a folder without it (an older run) takes the declarations of the shipped scenarios of the
same names, and any other scenario gets the generic sections. Every reproduced number is
set beside the paper's where a declaration names one (reference/*.csv).
"""
from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np
import pandas as pd

from .io import atomic_write, read_json, save_figure
from .scenario import MANIFEST, REFERENCE, SECTIONS, iteration_claims

SHORT = {"smoothing-id": "SI", "filter-error-ml": "ML", "augmented-smoother": "NL"}
COLORS = {"smoothing-id": "C3", "filter-error-ml": "C0", "augmented-smoother": "C2",
          "smoothing-ml": "C4", "output-error": "C5", "equation-error": "C7", "em": "C8",
          "statsmodels-ml": "C9"}
SPARE_COLORS = ("C6", "gold", "navy", "lime", "teal", "maroon", "orchid", "olive",
                "slategray", "coral")   # not C1 nor black: the validation figure's start, truth


def method_colors(methods):
    """{method: colour} for one figure: the shipped methods' own (the same in every figure),
    each other method or bench label (plug-ins, "NAME/LABEL" variants) the next spare colour
    that no method of this figure has, so that no two lines share one (cycling only beyond
    the spares)."""
    methods = list(dict.fromkeys(methods))
    out = {m: COLORS[m] for m in methods if m in COLORS}
    spare = [c for c in SPARE_COLORS if c not in out.values()]
    for k, m in enumerate(m for m in methods if m not in out):
        out[m] = spare[k % len(spare)]
    return out
GENERIC = ["estimates", "monte-carlo", "initial-states", "modes", "validation", "fig1", "fig2"]
FIGURE_FILES = {"fig1": "fig1_gradients.png", "fig2": "fig2_convergence.png",
                "validation": "fig3_4_validation.png"}
TITLES = {
    "table1": "Table 1 — estimates and Cramér–Rao bounds (first seed)",
    "estimates": "Estimates ± CRB",
    "within-3crb": "Fraction of identified parameters within 3 CRB of the truth",
    "monte-carlo": "Monte Carlo check of the Cramér–Rao bounds",
    "initial-states": "Initial states of the maneuvers",
    "modes": "Modes (continuous-time eigenvalues)",
    "validation": "Validation: each model driven by the measured inputs of the held-out "
                  "maneuvers",
    "ratios": "CPU ratios of this scenario",
    "fig1": "Initial gradient directions (−∇J) at the start",
    "fig2": "Convergence (first variant and seed)",
}


def _read(folder, name):
    path = folder / name
    return pd.read_csv(path) if path.exists() and path.stat().st_size else None


def _fmt(v, digits=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


class Results:
    """The CSV files of a results folder (read once, None where absent or empty) and the
    figures made from them."""

    FILES = ("runs", "estimates", "ratios", "table1", "trace", "contours", "timing", "modes",
             "validation", "initial_states", "scaling", "consistency_summary")

    def __init__(self, folder):
        self.folder = Path(folder)
        for name in self.FILES:
            setattr(self, name, _read(self.folder, f"{name}.csv"))
        self.figures = set()

    def of(self, name, scenario):
        """The rows of file ``name`` for one scenario (None when there are none)."""
        df = getattr(self, name)
        if df is None or "scenario" not in df:
            return None
        sel = df[df.scenario == scenario]
        return sel if len(sel) else None

    def figure_file(self, kind, scenario):
        """The file name of a figure: the plain name for the first scenario that draws it,
        the scenario's name appended for the next ones."""
        base = FIGURE_FILES.get(kind, f"{kind}.png")
        name = base if base not in self.figures else base.replace(".png", f"-{scenario}.png")
        self.figures.add(name)
        return name

    def scenarios(self):
        """Scenario names in order of appearance."""
        names = []
        for name in ("runs", "estimates", "trace", "modes", "initial_states"):
            df = getattr(self, name)
            if df is not None and "scenario" in df:
                names += list(dict.fromkeys(df.scenario.astype(str)))
        return list(dict.fromkeys(names))


# -- which sections a scenario shows ---------------------------------------------------------

def generic_spec(name):
    """The declaration of a scenario known only from its rows: the generic sections."""
    return {"name": name, "title": f"Scenario {name}", "intro": "", "sections": GENERIC,
            "claims": [], "titles": {}, "notes": {}, "fig2": {}, "estimates": {},
            "modes": {}}


def scenario_specs(folder, names):
    """{name: report declaration} for the scenarios of a results folder: scenarios.json,
    else the shipped scenario of that name, else :func:`generic_spec`."""
    manifest = {}
    if (folder / MANIFEST).exists():
        manifest = {s["name"]: s for s in read_json(folder / MANIFEST)["scenarios"]}
    out = {}
    for name in names:
        spec = manifest.get(name)
        if spec is None:
            from .errors import InputError
            from .scenario import report_spec
            from .simulate import SCENARIO_DIR, find_scenario
            try:
                if not (SCENARIO_DIR / f"{name}.toml").exists():
                    raise InputError(name, "", "not shipped")
                spec = report_spec(find_scenario(name))
            except InputError:
                spec = generic_spec(name)
        out[name] = spec
    return out


def _title(spec, section, level="###"):
    return f"{level} {spec.get('titles', {}).get(section, TITLES[section])}"


def _note(spec, section):
    text = spec.get("notes", {}).get(section)
    return [text, ""] if text else []


def _first(df):
    """The rows of the first variant (in file order) and its first seed."""
    variant = df.variant.iloc[0]
    sel = df[df.variant == variant]
    return sel[sel.seed == sel.seed.min()], variant


# -- per-scenario sections -----------------------------------------------------------------

def _table1(res, spec):
    t1 = res.table1
    if t1 is None or not len(t1):
        return []
    if "scenario" in t1:
        t1 = t1[t1.scenario == spec["name"]]
    if not len(t1):
        return []
    rows = []
    for _, r in t1.iterrows():
        rel = r.crb / r.paper_crb - 1 if r.paper_crb else math.nan
        rows.append([r.variant, r.parameter, r.method, _fmt(r.estimate), _fmt(r.paper_estimate),
                     _fmt(r.crb), _fmt(r.paper_crb),
                     f"{100 * rel:+.1f} %" if math.isfinite(rel) else "–"])
    return [_title(spec, "table1"), "",
            "The paper's noise realization is not available: estimates differ by the "
            "realization, CRBs should not (goal: within 15 % of the paper's).", "",
            _table(["variant", "θ", "method", "estimate", "paper", "CRB", "paper CRB",
                    "CRB vs paper"], rows), ""]


def _start_values(res, scenario, variant, seed):
    tr = res.of("trace", scenario)
    if tr is None:
        return {}
    tr = tr[(tr.variant == variant) & (tr.seed == seed) & (tr.iteration == 0)]
    if not len(tr):
        return {}
    row = tr.iloc[0]
    return {c[len("theta_"):]: row[c] for c in tr.columns if c.startswith("theta_")}


def _estimates(res, spec):
    est = res.of("estimates", spec["name"])
    if est is None:
        return []
    first, variant = _first(est)
    seed = first.seed.min()
    decl = spec.get("estimates", {})
    digits = int(decl.get("digits", 3))
    ref, cols = None, dict(decl.get("columns", {}))
    if decl.get("reference"):
        ref = pd.read_csv(REFERENCE / decl["reference"]).set_index(decl["key"])
    show_start = decl.get("start", True)
    start = _start_values(res, spec["name"], variant, seed) if show_start else {}
    rows = []
    for par, g in first.groupby("parameter", sort=False):
        cells = [par]
        r = ref.loc[par] if ref is not None and par in ref.index else None
        cells += [_fmt(float(r[c]), digits) if r is not None else "–" for c in cols]
        if show_start:
            cells.append(_fmt(float(start.get(par, math.nan)), digits))
        cells.append(_fmt(float(g.truth.iloc[0]), digits))
        for _, e in g.iterrows():
            cells.append(f"{e.estimate:.{digits}f} ± {e.crb:.{digits}f}")
        rows.append(cells)
    meths = list(dict.fromkeys(first.method))
    head = ["θ"] + list(cols.values()) + (["start"] if show_start else []) + ["truth"]
    return [f"{_title(spec, 'estimates')} ({variant}, seed {seed})", "",
            _table(head + [f"{m} ± CRB" for m in meths], rows), ""] + _note(spec, "estimates")


def _within_3crb(res, spec):
    est = res.of("estimates", spec["name"])
    if est is None:
        return []
    rows = []
    for (v, m), g in est.groupby(["variant", "method"], sort=False):
        ok = np.isfinite(g.crb) & (g.crb > 0) & np.isfinite(g.truth)
        if not ok.any():
            continue
        z = np.abs(g.estimate - g.truth)[ok] / g.crb[ok]
        rows.append([v, m, g.seed.nunique(), f"{np.mean(z <= 3):.3f}",
                     f"{np.mean(z <= 1.96):.3f}"])
    if not rows:
        return []
    return [_title(spec, "within-3crb"), "",
            "Over every identified parameter and seed; *coverage* = fraction with |θ̂ − θ| ≤ "
            "1.96 CRB (0.95 if the bounds are right and the estimates unbiased and Gaussian).",
            "", _table(["variant", "method", "seeds", "within 3 CRB", "coverage"], rows),
            ""] + _note(spec, "within-3crb")


def monte_carlo_rows(est):
    """Per variant, method, parameter: seeds, mean and std of θ̂, mean CRB, truth and the
    coverage P(|θ̂ − θ| ≤ 1.96 CRB) over the seeds (two seeds or more)."""
    est = est.dropna(subset=["truth"])
    rows = []
    for key, g in est.groupby(["variant", "method", "parameter"], sort=False):
        n = g.seed.nunique()
        if n < 2:
            continue
        ok = np.isfinite(g.crb)
        cover = np.mean(np.abs(g.estimate - g.truth)[ok] <= 1.96 * g.crb[ok]) if ok.any() else \
            math.nan
        rows.append(list(key) + [n, g.estimate.mean(), g.estimate.std(ddof=1), g.crb.mean(),
                                 g.truth.iloc[0], cover])
    return rows


def _monte_carlo(res, spec):
    est = res.of("estimates", spec["name"])
    mc = monte_carlo_rows(est) if est is not None else []
    if not mc:
        return []
    rows = [[v, m, p, n, _fmt(mean), _fmt(std), _fmt(crb), _fmt(t),
             _fmt(std / crb if crb else math.nan, 2), _fmt(cov, 3)]
            for v, m, p, n, mean, std, crb, t, cov in mc]
    return [_title(spec, "monte-carlo"), "",
            "Coverage = fraction of seeds with |θ̂ − θ| ≤ 1.96 CRB; 0.95 if the bounds are "
            "right and the estimates unbiased and Gaussian. std/CRB near 1 says the bound "
            "predicts the scatter.", "",
            _table(["variant", "method", "θ", "seeds", "mean θ̂", "std θ̂", "mean CRB",
                    "truth", "std/CRB", "coverage"], rows), ""] + _note(spec, "monte-carlo")


def _initial_states(res, spec):
    x0 = res.of("initial_states", spec["name"])
    if x0 is None:
        return []
    first, variant = _first(x0)
    rows = []
    for (man, state), g in first.groupby(["maneuver", "state"], sort=False):
        rows.append([int(man), state, _fmt(g.truth.iloc[0], 3)] +
                    [_fmt(v, 3) for v in g.estimate])
    meths = list(dict.fromkeys(first.method))
    out = [f"{_title(spec, 'initial-states')} ({variant}, seed {first.seed.min()})", "",
           _table(["maneuver", "state", "truth"] + meths, rows), ""]
    runs = res.of("runs", spec["name"])
    if runs is not None:
        r, _ = _first(runs)
        out += [_table(["method", "passes per gradient", "iterations", "converged"],
                       [[x.method, int(x.gradient_passes), int(x.iterations),
                         "yes" if x.converged else "no"] for _, x in r.iterrows()]), ""]
    errs = x0.assign(err=(x0.estimate - x0.truth).abs()).groupby("method").err.mean()
    errs = errs.dropna()
    if len(errs):
        out += ["Mean |x̂0 − x0| over all seeds and maneuvers: " + ", ".join(
            f"{m} {v:.3f}" for m, v in errs.items()), ""]
    return out + _note(spec, "initial-states")


def _mode_targets(spec, truth):
    """(mode, kind, value to match, {quantity: reference value}) for the modes table: the
    declared reference's modes, or the truth's own eigenvalues."""
    decl = spec.get("modes", {})
    if decl.get("reference"):
        ref = pd.read_csv(REFERENCE / decl["reference"])
        col = decl["column"]
        out = []
        for mode, g in ref.groupby("mode", sort=False):
            vals = dict(zip(g.kind, g[col].astype(float)))
            kind = "oscillatory" if "omega_rad_s" in vals else "real"
            out.append((mode, kind, vals.get("omega_rad_s", vals.get("real_pole_1_s")), vals))
        return out
    out, count = [], {"oscillatory": 0, "real": 0}
    for _, r in truth.sort_values("value", ascending=False).iterrows():
        count[r.kind] += 1
        out.append((f"{r.kind} {count[r.kind]}", r.kind, r.value, None))
    return out


def _match(mm, targets):
    """Each target mode among a model's eigenvalues: the nearest (in log ratio) of the same
    kind, as (value, ζ)."""
    out = {}
    for mode, kind, ref, _ in targets:
        cand = mm[(mm.kind == kind) & (mm.value > 0)]
        if len(cand) and ref and ref > 0:
            r = cand.iloc[int(np.argmin(np.abs(np.log(cand.value / ref))))]
            out[mode] = (r.value, r.zeta)
    return out


def _modes(res, spec):
    modes = res.of("modes", spec["name"])
    if modes is None:
        return []
    variant = modes.variant.iloc[0]
    mv = modes[modes.variant == variant]
    labels = list(dict.fromkeys(mv.model))
    targets = _mode_targets(spec, mv[mv.model == "truth"])
    decl = spec.get("modes", {})
    ref_label = decl.get("label", decl.get("column")) if decl.get("reference") else None
    matched = {lab: _match(mv[mv.model == lab], targets) for lab in labels}
    fitted = [lab for lab in labels if lab not in ("truth", "start")]
    rows = []
    for mode, kind, _, ref in targets:
        for what in (("omega_rad_s", "zeta") if kind == "oscillatory" else ("real_pole_1_s",)):
            i = 1 if what == "zeta" else 0
            cells = [mode, what]
            if ref_label:
                cells.append(_fmt(ref[what], 3) if what in ref else "–")
            for lab in labels:
                val = matched[lab].get(mode)
                cells.append("–" if val is None else _fmt(val[i], 3))
            t = matched.get("truth", {}).get(mode)
            for lab in fitted:
                v_ = matched[lab].get(mode)
                cells.append(f"{100 * (v_[i] / t[i] - 1):+.1f} %" if t and v_ and t[i] else "–")
            rows.append(cells)
    head = ["mode", ""] + ([ref_label] if ref_label else []) + labels + \
        [f"{lab} vs truth" for lab in fitted]
    return [f"{_title(spec, 'modes')} ({variant})", "", _table(head, rows), ""] + \
        _note(spec, "modes")


def _validation(res, spec):
    val = res.of("validation", spec["name"])
    if val is None:
        return []
    plt = _plt()
    variant = val.variant.iloc[0]
    vv = val[val.variant == variant]
    mans = list(dict.fromkeys(vv.maneuver))
    outs = list(dict.fromkeys(vv.output))
    fig, axes = plt.subplots(len(outs), len(mans), figsize=(3.6 * len(mans), 2.6 * len(outs)),
                             squeeze=False, sharex=True)
    colors = method_colors(m for m in vv.model if m not in ("data", "truth", "start"))
    for j, man in enumerate(mans):
        for i, o in enumerate(outs):
            ax = axes[i][j]
            for lab, g in vv[(vv.maneuver == man) & (vv.output == o)].groupby("model",
                                                                             sort=False):
                style = dict(data=dict(color="0.6", lw=0.8), truth=dict(color="k", lw=1.2),
                             start=dict(color="C1", ls=":", lw=1.2)).get(
                    lab, dict(lw=1.2, color=colors.get(lab), ls="--"))
                ax.plot(g.time, g.value, label=lab, **style)
            ax.set(title=f"{man}: {o}" if i == 0 else o, xlabel="t (s)" if i else "")
    axes[0][0].legend(fontsize=7)
    title = spec.get("titles", {}).get("validation", TITLES["validation"])
    fig.suptitle(f"{title} ({spec['name']}, {variant})", fontsize=10)
    fig.tight_layout()
    name = res.figure_file("validation", spec["name"])
    save_figure(fig, res.folder / name, dpi=100)
    err = []
    data = vv[vv.model == "data"].value.values
    for lab, g in vv[vv.model != "data"].groupby("model", sort=False):
        err.append([lab, _fmt(float(np.sqrt(np.nanmean((g.value.values - data) ** 2))), 4)])
    return [_title(spec, "validation"), "",
            _table(["model", f"RMS error vs data ({', '.join(outs)})"], err), "",
            f"![{name}]({name})", ""] + _note(spec, "validation")


def _scenario_ratios(res, spec):
    rr = res.of("ratios", spec["name"])
    if rr is None:
        return []
    rows = [[r.variant, r.measure, f"{SHORT.get(r.method, r.method)}/"
             f"{SHORT.get(r.baseline, r.baseline)}", _fmt(r.ratio, 3), _fmt(r.paper_ratio, 2)]
            for _, r in rr.iterrows()]
    return [_title(spec, "ratios"), "",
            _table(["variant", "measure", "ratio", "idbench", "paper"], rows), ""] + \
        _note(spec, "ratios")


def _fig1(res, spec):
    """Each method's cost contours on the grid (one panel per method, a colour bar each),
    the start point and every method's −∇J there as an arrow (named in the legend)."""
    contours, trace = res.of("contours", spec["name"]), res.of("trace", spec["name"])
    if contours is None or trace is None:
        return []
    plt = _plt()
    from matplotlib.lines import Line2D
    methods = list(dict.fromkeys(contours.method))
    variant = contours.variant.iloc[0]
    first = trace[(trace.variant == variant) & (trace.iteration == 0)]
    first = first[first.seed == first.seed.min()]
    px, py = contours.param_x.iloc[0], contours.param_y.iloc[0]
    fig, axes = plt.subplots(1, len(methods), figsize=(4.8 * len(methods), 4.4),
                             squeeze=False)
    length = 0.5 * (np.ptp(contours.x) + np.ptp(contours.y))
    colors = method_colors(first.method)
    for ax, m in zip(axes[0], methods):
        c = contours[contours.method == m]
        xs, ys = np.unique(c.x), np.unique(c.y)
        Z = c.pivot_table(index="y", columns="x", values="cost").values
        finite = Z[np.isfinite(Z)]
        levels = np.unique(np.quantile(finite, np.linspace(0.02, 0.9, 14))) if finite.size \
            else finite
        if levels.size >= 2:
            cs = ax.contour(xs, ys, Z, levels=levels, cmap="viridis", linewidths=0.8)
            cb = fig.colorbar(cs, ax=ax, shrink=0.9)
            cb.set_label(f"J ({SHORT.get(m, m)})", fontsize=8)
            cb.ax.tick_params(labelsize=7)
        else:       # one method's cost must not take the figure down for all
            ax.text(0.5, 0.5, "cost not finite on the grid" if not finite.size else
                    "cost constant on the grid", transform=ax.transAxes, ha="center")
        handles = []
        for k, (_, row) in enumerate(first.iterrows()):
            g = np.array([row[f"grad_{px}"], row[f"grad_{py}"]], float)
            x0 = np.array([row[f"theta_{px}"], row[f"theta_{py}"]], float)
            if not np.all(np.isfinite(g)) or not np.any(g):
                continue
            d = -g / np.linalg.norm(g)
            tip = x0 + d * length * (0.28 - 0.05 * k)     # nested lengths: every tip shows
            color = colors[row.method]
            ax.annotate("", xy=tuple(tip), xytext=tuple(x0),
                        arrowprops=dict(arrowstyle="-|>", lw=1.8, color=color,
                                        shrinkA=0, shrinkB=0))
            angle = math.degrees(math.atan2(-g[1], -g[0]))
            handles.append(Line2D([], [], color=color, lw=1.8,
                                  label=f"{SHORT.get(row.method, row.method)}: −∇J at "
                                        f"{angle:.1f}°"))
        if len(first):
            ax.plot(first[f"theta_{px}"].iloc[0], first[f"theta_{py}"].iloc[0], "ko", ms=4)
        ax.legend(handles=handles, fontsize=7, loc="lower right")
        ax.set(title=f"{m} cost", xlabel=px, ylabel=py)
    title = spec.get("titles", {}).get("fig1", TITLES["fig1"])
    fig.suptitle(f"{title}, {variant} (angle of −∇J from the {px} axis; dot: the start)")
    fig.tight_layout()
    name = res.figure_file("fig1", spec["name"])
    save_figure(fig, res.folder / name, dpi=110)
    return [_title(spec, "fig1"), "", f"![{name}]({name})", ""] + _note(spec, "fig1")


def _fig2(res, spec):
    """(a) (J − J_final)/(J_0 − J_final) per method on a log axis — every method's cost on
    one scale whatever its sign or offset (ML's is a negative log-likelihood) — and (b) one
    parameter against its truth, vs iteration; first variant and seed."""
    trace = res.of("trace", spec["name"])
    if trace is None:
        return []
    plt = _plt()
    sel, variant = _first(trace)
    seed = sel.seed.min()
    par = spec.get("fig2", {}).get("parameter") or next(
        (c[len("theta_"):] for c in sel.columns
         if c.startswith("theta_") and sel[c].notna().any()), None)
    if par is None or f"theta_{par}" not in sel:
        return []
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    colors = method_colors(sel.method)
    for m, grp in sel.groupby("method", sort=False):
        J = grp.cost.to_numpy(float)
        drop = J[0] - J[-1]
        if len(J) > 1 and drop > 0:
            rel = (J - J[-1]) / drop
            keep = rel > 0
            a1.plot(grp.iteration[keep], rel[keep], "o-", label=m, color=colors[m])
        a2.plot(grp.iteration, grp[f"theta_{par}"], "o-", label=m, color=colors[m])
    est = res.of("estimates", spec["name"])
    truth = est[est.parameter == par].truth if est is not None else pd.Series([], dtype=float)
    if len(truth) and np.isfinite(truth.iloc[0]):
        a2.axhline(truth.iloc[0], color="grey", lw=0.8, ls="--", label="truth")
    a1.set(yscale="log", xlabel="iteration", ylabel="(J − J_final) / (J_0 − J_final)",
           title="(a) cost relative to its total decrease")
    a1.text(0.02, 0.02, "J_final: the last iterate's cost (not drawn: 0)",
            transform=a1.transAxes, fontsize=7, color="0.3")
    a2.set(xlabel="iteration", ylabel=par, title=f"(b) convergence of {par}")
    a1.legend(fontsize=8, loc="upper right")       # the J_final note sits lower left
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        ax.xaxis.get_major_locator().set_params(integer=True)
    title = spec.get("titles", {}).get("fig2", TITLES["fig2"])
    fig.suptitle(f"{title} — {spec['name']}, {variant}, seed {seed}")
    fig.tight_layout()
    name = res.figure_file("fig2", spec["name"])
    save_figure(fig, res.folder / name, dpi=110)
    return [_title(spec, "fig2"), "", f"![{name}]({name})", ""] + _note(spec, "fig2")


SECTION_WRITERS = {"table1": _table1, "estimates": _estimates, "within-3crb": _within_3crb,
                   "monte-carlo": _monte_carlo, "initial-states": _initial_states,
                   "modes": _modes, "validation": _validation, "ratios": _scenario_ratios,
                   "fig1": _fig1, "fig2": _fig2}
assert set(SECTION_WRITERS) == set(SECTIONS)


def scenario_part(res, spec):
    """The scenario's part of REPORT.md: its title, intro and declared sections (a section
    without data is left out)."""
    body = []
    for section in spec["sections"]:
        body += SECTION_WRITERS[section](res, spec)
    if not body:
        return []
    head = [f"## {spec['title']}", ""]
    if spec.get("intro"):
        head += [spec["intro"], ""]
    return head + body


# -- sections over all scenarios --------------------------------------------------------------

def _cpu_sections(res):
    out = []
    ratios, timing = res.ratios, res.timing
    if ratios is not None and len(ratios):
        out += ["## CPU ratios (smoothing-id / baseline), measured side by side", "",
                "Process CPU time, BLAS pinned to one thread, numba compiled before timing, "
                "repeats interleaved across methods, medians. *gradient*: one cost-and-"
                "gradient evaluation at the start values; *total*: the whole "
                "identification; *iteration*: the passes the iterations made (not the "
                "finite-difference Hessians for H_0 and the CRB) in units of one measured "
                "gradient, per iteration.", ""]
        rows = [[r.scenario, r.variant, r.measure, f"{SHORT.get(r.method, r.method)}/"
                 f"{SHORT.get(r.baseline, r.baseline)}", _fmt(r.ratio, 3),
                 _fmt(r.paper_ratio, 2),
                 "yes" if (math.isfinite(r.paper_ratio) and r.ratio <= r.paper_ratio) else
                 ("no" if math.isfinite(r.paper_ratio) else "–")] for _, r in ratios.iterrows()]
        out += [_table(["scenario", "variant", "measure", "ratio", "idbench", "paper",
                        "≤ paper"], rows), ""]
    if timing is not None and len(timing):
        rows = [[r.scenario, r.variant, r.method, r.measure, f"{1e6 * r.median_s:.1f}",
                 f"{1e6 * r.q25_s:.1f}–{1e6 * r.q75_s:.1f}", int(r.repeats)]
                for _, r in timing.iterrows()]
        out += ["### Timings behind the ratios (µs)", "",
                _table(["scenario", "variant", "method", "measure", "median", "IQR",
                        "repeats"], rows), ""]
    return out


def _optimality(r):
    """The remaining Newton step in CRB units (runs.csv ``optimality``; – if not known,
    e.g. results written before the column existed)."""
    v = getattr(r, "optimality", math.nan)
    return "–" if v is None or not np.isfinite(v) else f"{v:.1e}"


def _iterations_section(res, specs):
    runs = res.runs
    if runs is None or not len(runs):
        return []
    first = runs.loc[runs.groupby(["scenario", "variant", "method"]).seed.idxmin()]
    paper = {name: iteration_claims(spec) for name, spec in specs.items()}

    def claimed(r):
        got = paper.get(r.scenario, {})
        v = got.get((r.method, r.variant), got.get((r.method, None)))
        return "–" if v is None else v
    rows = [[r.scenario, r.variant, r.method, int(r.iterations), claimed(r),
             "yes" if r.converged else "no", _fmt(r.cost), int(r.gradient_passes),
             _optimality(r)]
            for _, r in first.iterrows()]
    conv = runs.groupby(["scenario", "variant", "method"]).converged.mean()
    return ["## Iterations to convergence (first seed)", "",
            "Convergence as each method's `stop` option says (docs/methods.md §2): the "
            "paper's methods in the reproduction stop by the paper's rule (`stop=paper`: J "
            "unchanged in four significant digits, or a scenario's `tol`); the others "
            "(`stop=optimal`) when the remaining Newton step is below 1e-3 CRB, judged with "
            "the exact curvature. *passes per gradient*: the measured passes of the first "
            "cost-and-gradient evaluation.", "",
            _table(["scenario", "variant", "method", "iterations", "paper", "converged",
                    "J", "passes per gradient", "remaining step (CRB)"], rows), "",
            "Fraction of runs converged: " + ", ".join(
                f"{k[0]} {k[2]} {k[1]} {v:.3f}" for k, v in conv.items()), ""]


def _scaling_section(res):
    """CPU per gradient vs p and vs N (scaling.csv), with the ML/SI and NL/SI ratios."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator
    sc = res.scaling
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    out = ["## Scaling: CPU per gradient on the 12-state BO-105 model", "",
           "Each method's one cost-and-gradient evaluation (ML: filter + p sensitivity "
           "filters; SI: one smoothing pass and all gradients; NL: one linearize-and-smooth "
           "pass of dimension n + p), medians of interleaved repeats.", ""]
    for ax, (study, xcol) in zip(axes, (("p", "p"), ("N", "N"))):
        part = sc[sc.study == study]
        if not len(part):
            ax.set_visible(False)
            continue
        colors = method_colors(part.method)
        for m, g in part.groupby("method", sort=False):
            ax.plot(g[xcol], g.seconds, "o-", label=m, color=colors[m])
        ax.set(xscale="log", yscale="log", xlabel=xcol, ylabel="CPU s per gradient",
               title=f"vs {xcol} (" + (f"N = {part.N.iloc[0]}" if study == "p" else
                                       f"p = {part.p.iloc[0]}") + ")")
        ticks = sorted(set(part[xcol]))   # the measured values, labelled once each
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=8)
        piv = part.pivot_table(index=xcol, columns="method", values="seconds")
        if "smoothing-id" in piv:
            rows = []
            for x, r in piv.iterrows():
                cells = [x] + [f"{1e3 * r[m]:.2f}" for m in piv.columns]
                cells += [_fmt(r[m] / r["smoothing-id"], 1) for m in piv.columns
                          if m != "smoothing-id"]
                rows.append(cells)
            head = [xcol] + [f"{m} (ms)" for m in piv.columns] + [
                f"{SHORT.get(m, m)}/SI" for m in piv.columns if m != "smoothing-id"]
            out += [_table(head, rows), ""]
    fig.tight_layout()
    save_figure(fig, res.folder / "scaling.png", dpi=110)
    return out + ["![scaling.png](scaling.png)", ""]


def _consistency_section(res):
    """Bias and RMSE in CRB units against N (consistency_summary.csv) and its figure."""
    cs = res.consistency_summary
    plt = _plt()
    out = ["## Consistency: bias against the record length", "",
           "The scalar model of the paper's §III (a = 0.9, h = 0.5, q = 0.01, r = 0.1, known "
           "x_0), a random ±1 input held 10 samples, every method at a tight tolerance "
           "(relative change of J below 1e-10; steady-state recursions beyond 128 samples). "
           "Bias = mean over seeds of θ̂ − θ, in units of the exact likelihood's CRB at that "
           "N (smoothing-ml's median Hessian CRB), ± its standard error. J* (smoothing-id, "
           "the augmented smoother) is the joint MAP of states and parameters: its bias does "
           "not shrink with N while the CRB does (docs/methods.md §7).", ""]
    header = ["method", "N", "seeds"] + [f"{p} bias/CRB" for p in sorted(cs.parameter.unique())] \
        + [f"{p} RMSE/CRB" for p in sorted(cs.parameter.unique())]
    rows = []
    for (m, N), g in cs.groupby(["method", "N"], sort=True):
        g = g.set_index("parameter").sort_index()
        rows.append([m, int(N), int(g.seeds.iloc[0])]
                    + [f"{b:+.2f} ± {s:.2f}" for b, s in zip(g.bias_over_crb,
                                                             g.bias_se_over_crb)]
                    + [f"{r:.2f}" for r in g.rmse_over_crb])
    out += [_table(header, rows), ""]
    pars = sorted(cs.parameter.unique())
    fig, axes = plt.subplots(1, len(pars), figsize=(5 * len(pars), 3.8), squeeze=False)
    styles = ["o-", "s--", "^-.", "v:", "D-"]
    for ax, par in zip(axes[0], pars):
        for i, (m, g) in enumerate(cs[cs.parameter == par].groupby("method")):
            g = g.sort_values("N")
            shift = 1.0 + 0.06 * (i - 1.5)      # methods that coincide stay visible
            ax.errorbar(g.N * shift, g.bias_over_crb, yerr=g.bias_se_over_crb,
                        fmt=styles[i % len(styles)], capsize=3, label=m, ms=5)
        ax.set_xscale("log")
        ax.axhline(0.0, color="0.3", lw=0.8)
        for y in (-1.0, 1.0):
            ax.axhline(y, color="0.6", lw=0.8, ls="--")
        ax.set_xlabel("samples N")
        ax.set_ylabel(f"bias of {par} / CRB")
        ax.set_title(f"{par}: mean error ± s.e., in CRB units (±1 dashed)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, res.folder / "consistency.png", dpi=110)
    return out + ["![consistency.png](consistency.png)", ""]


def _perf_section(folder):
    perf_md = folder / "perf.md"
    if not perf_md.exists():
        return []
    text = perf_md.read_text().splitlines()
    out = ["## " + text[0].lstrip("# ")] + [("#" + t if t.startswith("## ") else t)
                                           for t in text[1:]] + [""]
    if (folder / "perf.png").exists():
        out += ["![perf.png](perf.png)", ""]
    return out


def write_report(folder):
    """REPORT.md and the figures for the CSV files in ``folder``; InputError when the
    folder holds no results (no runs.csv, scaling.csv or perf.csv) or a file is malformed."""
    from .errors import InputError
    folder = Path(folder)
    if not any((folder / f).exists() for f in ("runs.csv", "scaling.csv", "perf.csv",
                                                "consistency_summary.csv")):
        raise InputError(folder, "runs.csv", "no results here (run idbench bench first)")
    try:
        _write_report(folder)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, KeyError, AttributeError,
            ValueError, TypeError) as exc:
        raise InputError(folder, "", f"malformed results file: {type(exc).__name__}: "
                         f"{exc}") from None


def _write_report(folder):
    res = Results(folder)
    specs = scenario_specs(folder, res.scenarios())
    described = [f"*{n}*" + (f" ({s['description']})" if s.get("description") else "")
                 for n, s in specs.items()]
    lines = ["# idbench — reproduction report", "",
             f"Generated by `idbench report` from the files in this folder "
             f"({platform.machine()}, Python {platform.python_version()}). Paper: *Parameter "
             "Identification of Linear Systems Based on Smoothing*; its numbers (Tables 1–4, "
             "the CPU ratios and iteration counts of §III and §V) are in idbench/reference."]
    if described:
        lines += ["", "Scenarios: " + "; ".join(described) + "."]
    lines.append("")
    for spec in specs.values():
        lines += scenario_part(res, spec)
    lines += _cpu_sections(res)
    lines += _iterations_section(res, specs)
    if res.scaling is not None and len(res.scaling):
        lines += _scaling_section(res)
    if res.consistency_summary is not None and len(res.consistency_summary):
        lines += _consistency_section(res)
    lines += _perf_section(folder)
    atomic_write(folder / "REPORT.md", "\n".join(lines))
