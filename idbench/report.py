"""Figures and REPORT.md from a results folder's CSV files only (CONTRACT §4).

Every reproduced number is set beside the paper's (reference/*.csv, the paper's Table 1 and
§III text). Nothing here runs a method.
"""
from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np
import pandas as pd

from .data import atomic_write

PAPER_ITERATIONS = {"filter-error-ml": 6, "smoothing-id": 6, "augmented-smoother": 4}
SHORT = {"smoothing-id": "SI", "filter-error-ml": "ML", "augmented-smoother": "NL"}
COLORS = {"smoothing-id": "C3", "filter-error-ml": "C0", "augmented-smoother": "C2"}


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


def _figures(folder, trace, contours):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []
    scalar = trace[trace.scenario == "scalar-doublet"] if trace is not None else None
    if contours is not None and scalar is not None and len(scalar):
        methods = list(dict.fromkeys(contours.method))
        fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4), squeeze=False)
        variant = contours.variant.iloc[0]
        first = scalar[(scalar.variant == variant) & (scalar.iteration == 0)]
        first = first[first.seed == first.seed.min()]
        px, py = contours.param_x.iloc[0], contours.param_y.iloc[0]
        for ax, m in zip(axes[0], methods):
            c = contours[contours.method == m]
            xs, ys = np.unique(c.x), np.unique(c.y)
            Z = c.pivot_table(index="y", columns="x", values="cost").values
            levels = np.quantile(Z[np.isfinite(Z)], np.linspace(0.02, 0.9, 14))
            ax.contour(xs, ys, Z, levels=np.unique(levels), cmap="viridis", linewidths=0.8)
            for _, row in first.iterrows():
                g = np.array([row[f"grad_{px}"], row[f"grad_{py}"]])
                d = -g / np.linalg.norm(g) * 0.12
                ax.annotate("", xy=(row[f"theta_{px}"] + d[0], row[f"theta_{py}"] + d[1]),
                            xytext=(row[f"theta_{px}"], row[f"theta_{py}"]),
                            arrowprops=dict(arrowstyle="->", lw=1.6,
                                            color=COLORS.get(row.method, "k")))
                ax.text(row[f"theta_{px}"] + d[0], row[f"theta_{py}"] + d[1],
                        SHORT.get(row.method, row.method), fontsize=8)
            ax.set(title=f"{m} cost", xlabel=px, ylabel=py)
        fig.suptitle(f"Fig. 1 — initial gradient directions (−∇J) at the start, {variant}")
        fig.tight_layout()
        fig.savefig(folder / "fig1_gradients.png", dpi=110)
        plt.close(fig)
        made.append("fig1_gradients.png")
    if scalar is not None and len(scalar):
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        sel = scalar[(scalar.variant == scalar.variant.iloc[0])]
        sel = sel[sel.seed == sel.seed.min()]
        for m, grp in sel.groupby("method", sort=False):
            a1.plot(grp.iteration, grp.cost_normalized, "o-", label=m, color=COLORS.get(m))
            a2.plot(grp.iteration, grp.theta_a, "o-", label=m, color=COLORS.get(m))
        a1.set(yscale="log", xlabel="iteration", ylabel="J / J(0)",
               title="Fig. 2a — normalized performance measure")
        a2.axhline(0.9, color="grey", lw=0.8, ls="--")
        a2.set(xlabel="iteration", ylabel="a", title="Fig. 2b — convergence of a")
        a1.legend()
        fig.tight_layout()
        fig.savefig(folder / "fig2_convergence.png", dpi=110)
        plt.close(fig)
        made.append("fig2_convergence.png")
    return made


REFERENCE = Path(__file__).resolve().parent / "reference"
TABLE4 = [("dutch_roll", "oscillatory", 2.5), ("phugoid", "oscillatory", 0.32),
          ("roll_subsidence", "real", 8.5), ("pitch_subsidence", "real", 4.3),
          ("pitch_heave", "real", 0.70), ("spiral", "real", 0.028)]


def _match_modes(mm):
    """Table 4's modes among a model's eigenvalues: the nearest oscillatory ω or real pole
    to each reference value (BO105 reconstruction; the lag poles are far away)."""
    out = {}
    for mode, kind, ref in TABLE4:
        cand = mm[mm.kind == kind]
        if len(cand):
            r = cand.iloc[int(np.argmin(np.abs(np.log(cand.value / ref))))]
            out[mode] = (r.value, r.zeta)
    return out


def _bo105_section(folder, est, modes, validation, ratios, figures):
    """Tables 2–4 side by side, within-3-CRB fraction over seeds, Figs. 3–4 analogues."""
    ref = pd.read_csv(REFERENCE / "bo105_derivatives.csv").set_index("derivative")
    refmodes = pd.read_csv(REFERENCE / "bo105_modes.csv")
    b = est[est.scenario == "bo105-3211"]
    variant = b.variant.iloc[0]
    first = b[(b.variant == variant) & (b.seed == b.seed.min())]
    out = ["## BO-105 helicopter (paper §V), simulated from the reconstructed model", "",
           "Truth = the paper's Smoothing column (Tables 2–3); start = the DLR column; four "
           "3211 maneuvers identified at once. Our estimate ± CRB is from one simulated "
           "realization, so it is compared with the truth, not with the paper's numbers.", ""]
    rows = []
    for par, g in first.groupby("parameter", sort=False):
        cells = [par]
        r = ref.loc[par] if par in ref.index else None
        cells += [_fmt(r.ames, 3) if r is not None else "–", _fmt(r.dlr, 3) if r is not None
                  else "–", _fmt(r.smoothing, 3) if r is not None else "–",
                  _fmt(g.truth.iloc[0], 3)]
        for _, e in g.iterrows():
            cells.append(f"{e.estimate:.3f} ± {e.crb:.3f}")
        rows.append(cells)
    meths = list(dict.fromkeys(first.method))
    out += [f"### Tables 2–3: derivatives ({variant}, seed {first.seed.min()})", "",
            _table(["θ", "Ames", "DLR (start)", "paper Smoothing", "truth"] +
                   [f"{m} ± CRB" for m in meths], rows), ""]
    within = []
    for (v, m), g in b.groupby(["variant", "method"], sort=False):
        ok = np.isfinite(g.crb) & (g.crb > 0)
        frac = np.mean(np.abs(g.estimate - g.truth)[ok] <= 3 * g.crb[ok])
        within.append([v, m, g.seed.nunique(), f"{frac:.3f}"])
    out += ["Fraction of identified parameters within 3 CRB of the truth (goal ≥ 0.90):", "",
            _table(["variant", "method", "seeds", "within 3 CRB"], within), ""]
    if modes is not None and len(modes):
        mv = modes[(modes.scenario == "bo105-3211") & (modes.variant == variant)]
        labels = list(dict.fromkeys(mv.model))
        matched = {lab: _match_modes(mv[mv.model == lab]) for lab in labels}
        rows = []
        for mode, kind, _ in TABLE4:
            for what in (("omega_rad_s", "zeta") if kind == "oscillatory" else
                         ("real_pole_1_s",)):
                pr = refmodes[(refmodes["mode"] == mode) & (refmodes.kind == what)]
                cells = [mode, what, _fmt(float(pr.smoothing.iloc[0]), 3) if len(pr) else "–"]
                for lab in labels:
                    val = matched[lab].get(mode)
                    cells.append("–" if val is None else _fmt(val[1] if what == "zeta"
                                                              else val[0], 3))
                if "truth" in matched and matched["truth"].get(mode):
                    t = matched["truth"][mode][1 if what == "zeta" else 0]
                    for lab in labels:
                        if lab not in ("truth", "start") and matched[lab].get(mode):
                            v_ = matched[lab][mode][1 if what == "zeta" else 0]
                            cells.append(f"{100 * (v_ / t - 1):+.1f} %")
                rows.append(cells)
        fitted = [lab for lab in labels if lab not in ("truth", "start")]
        out += ["### Table 4: modes (continuous-time eigenvalues)", "",
                _table(["mode", "", "paper Smoothing"] + labels +
                       [f"{lab} vs truth" for lab in fitted], rows), ""]
    if validation is not None and len(validation):
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        vv = validation[(validation.scenario == "bo105-3211") & (validation.variant == variant)]
        mans = list(dict.fromkeys(vv.maneuver))
        outs = list(dict.fromkeys(vv.output))
        fig, axes = plt.subplots(len(outs), len(mans), figsize=(3.6 * len(mans), 2.6 * len(outs)),
                                 squeeze=False, sharex=True)
        for j, man in enumerate(mans):
            for i, o in enumerate(outs):
                ax = axes[i][j]
                for lab, g in vv[(vv.maneuver == man) & (vv.output == o)].groupby("model",
                                                                                 sort=False):
                    style = dict(data=dict(color="0.6", lw=0.8), truth=dict(color="k", lw=1.2),
                                 start=dict(color="C1", ls=":", lw=1.2)).get(
                        lab, dict(lw=1.2, color=COLORS.get(lab), ls="--"))
                    ax.plot(g.time, g.value, label=lab, **style)
                ax.set(title=f"{man}: {o}" if i == 0 else o, xlabel="t (s)" if i else "")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(folder / "fig3_4_validation.png", dpi=100)
        plt.close(fig)
        figures.append("fig3_4_validation.png")
        err = []
        for lab, g in vv[vv.model != "data"].groupby("model", sort=False):
            d = vv[vv.model == "data"].value.values
            err.append([lab, _fmt(float(np.sqrt(np.nanmean((g.value.values - d) ** 2))), 4)])
        out += ["### Validation (Figs. 3–4): doublets on each axis, model driven by the "
                "measured inputs", "", _table(["model", "RMS error vs data (p, q)"], err), ""]
    if ratios is not None:
        rr = ratios[(ratios.scenario == "bo105-3211")]
        if len(rr):
            rows = [[r.variant, r.measure, f"SI/{SHORT.get(r.baseline, r.baseline)}",
                     _fmt(r.ratio, 3), _fmt(r.paper_ratio, 2)] for _, r in rr.iterrows()]
            out += ["### CPU ratios on the BO-105 (paper: 0.11 per iteration, ML without "
                    "initial conditions)", "",
                    "*iteration*: the passes the iterations made (not the finite-difference "
                    "Hessians for H_0 and the CRB) in units of one measured gradient, per "
                    "iteration.", "",
                    _table(["variant", "measure", "ratio", "idbench", "paper"], rows), ""]
    return out


def _multi_section(x0, runs):
    """Paper §IV: each maneuver's initial state, recovered by the smoother (no extra
    parameters) or as extra parameters (filter-error ML)."""
    first = x0[x0.seed == x0.seed.min()]
    rows = []
    for (man, state), g in first.groupby(["maneuver", "state"], sort=False):
        rows.append([int(man), state, _fmt(g.truth.iloc[0], 3)] +
                    [_fmt(v, 3) for v in g.estimate])
    meths = list(dict.fromkeys(first.method))
    out = ["## Several maneuvers with unknown initial states (paper §IV, scenario scalar-multi)",
           "", "Three maneuvers, each from its own unknown x0 (diffuse prior). Smoothing "
           "identification estimates every x0 inside its smoothing pass; filter-error ML "
           "carries them as extra parameters (one more sensitivity pass each).", "",
           _table(["maneuver", "state", "truth"] + meths, rows), ""]
    if runs is not None:
        r = runs[runs.scenario == "scalar-multi"]
        r = r[r.seed == r.seed.min()]
        out += [_table(["method", "passes per gradient", "iterations", "converged"],
                       [[x.method, int(x.gradient_passes), int(x.iterations),
                         "yes" if x.converged else "no"] for _, x in r.iterrows()]), ""]
    errs = x0.assign(err=(x0.estimate - x0.truth).abs()).groupby("method").err.mean()
    out += ["Mean |x̂0 − x0| over all seeds and maneuvers: " + ", ".join(
        f"{m} {v:.3f}" for m, v in errs.items()), ""]
    return out


def _scaling_section(folder, sc):
    """CPU per gradient vs p and vs N (scaling.csv), with the ML/SI and NL/SI ratios."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    out = ["## Scaling: CPU per gradient on the 12-state BO-105 model", "",
           "Each method's one cost-and-gradient evaluation (ML: filter + p sensitivity "
           "filters; SI: one smoothing pass and all gradients; NL: one linearize-and-smooth "
           "pass of dimension n + p), medians of interleaved repeats.", ""]
    for ax, (study, xcol) in zip(axes, (("p", "p"), ("N", "N"))):
        part = sc[sc.study == study]
        for m, g in part.groupby("method", sort=False):
            ax.plot(g[xcol], g.seconds, "o-", label=m, color=COLORS.get(m))
        ax.set(xscale="log", yscale="log", xlabel=xcol, ylabel="CPU s per gradient",
               title=f"vs {xcol} (" + (f"N = {part.N.iloc[0]}" if study == "p" else
                                       f"p = {part.p.iloc[0]}") + ")")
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
    fig.savefig(folder / "scaling.png", dpi=110)
    plt.close(fig)
    return out


def _monte_carlo(est):
    """Per scenario, variant, method, parameter: mean and std of θ̂, mean CRB, and the
    coverage P(|θ̂ − θ| ≤ 1.96 CRB) over the seeds."""
    est = est.dropna(subset=["truth"])
    est = est[est.groupby("scenario").parameter.transform("nunique") <= 10]  # BO-105 apart
    rows = []
    for key, g in est.groupby(["scenario", "variant", "method", "parameter"], sort=False):
        n = g.seed.nunique()
        if n < 2:
            continue
        ok = np.isfinite(g.crb)
        cover = np.mean(np.abs(g.estimate - g.truth)[ok] <= 1.96 * g.crb[ok]) if ok.any() else \
            math.nan
        rows.append(list(key) + [n, g.estimate.mean(), g.estimate.std(ddof=1), g.crb.mean(),
                                 g.truth.iloc[0], cover])
    return rows


def write_report(folder):
    """REPORT.md and the figures for the CSV files in ``folder``; InputError when the
    folder holds no results (no runs.csv, scaling.csv or perf.csv) or a file is malformed."""
    from .errors import InputError
    folder = Path(folder)
    if not any((folder / f).exists() for f in ("runs.csv", "scaling.csv", "perf.csv")):
        raise InputError(folder, "runs.csv", "no results here (run idbench bench first)")
    try:
        _write_report(folder)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, KeyError, AttributeError,
            ValueError, TypeError) as exc:
        raise InputError(folder, "", f"malformed results file: {type(exc).__name__}: "
                         f"{exc}") from None


def _write_report(folder):
    runs, est = _read(folder, "runs.csv"), _read(folder, "estimates.csv")
    ratios, table1 = _read(folder, "ratios.csv"), _read(folder, "table1.csv")
    trace, contours = _read(folder, "trace.csv"), _read(folder, "contours.csv")
    timing = _read(folder, "timing.csv")
    figures = _figures(folder, trace, contours)
    lines = ["# idbench — reproduction report", "",
             f"Generated by `idbench report` from the CSV files in this folder "
             f"({platform.machine()}, Python {platform.python_version()}). Paper: *Parameter "
             "Identification of Linear Systems Based on Smoothing*, §III (scalar example).", ""]
    if table1 is not None and len(table1):
        lines += ["## Table 1 — estimates and Cramér–Rao bounds (first seed)", "",
                  "The paper's noise realization is not available: estimates differ by the "
                  "realization, CRBs should not (goal: within 15 % of the paper's).", ""]
        rows = []
        for _, r in table1.iterrows():
            rel = r.crb / r.paper_crb - 1 if r.paper_crb else math.nan
            rows.append([r.variant, r.parameter, r.method, _fmt(r.estimate), _fmt(r.paper_estimate),
                         _fmt(r.crb), _fmt(r.paper_crb), f"{100 * rel:+.1f} %"])
        lines += [_table(["variant", "θ", "method", "estimate", "paper", "CRB", "paper CRB",
                          "CRB vs paper"], rows), ""]
    if ratios is not None and len(ratios):
        lines += ["## CPU ratios (smoothing-id / baseline), measured side by side", "",
                  "Process CPU time, BLAS pinned to one thread, numba compiled before timing, "
                  "repeats interleaved across methods, medians. *gradient*: one cost-and-"
                  "gradient evaluation at the start values; *total*: the whole "
                  "identification.", ""]
        rows = [[r.scenario, r.variant, r.measure, f"SI/{SHORT.get(r.baseline, r.baseline)}",
                 _fmt(r.ratio, 3), _fmt(r.paper_ratio, 2),
                 "yes" if (math.isfinite(r.paper_ratio) and r.ratio <= r.paper_ratio) else
                 ("no" if math.isfinite(r.paper_ratio) else "–")] for _, r in ratios.iterrows()]
        lines += [_table(["scenario", "variant", "measure", "ratio", "idbench", "paper",
                          "≤ paper"], rows), ""]
    if timing is not None and len(timing):
        rows = [[r.scenario, r.variant, r.method, r.measure, f"{1e6 * r.median_s:.1f}",
                 f"{1e6 * r.q25_s:.1f}–{1e6 * r.q75_s:.1f}", int(r.repeats)]
                for _, r in timing.iterrows()]
        lines += ["### Timings behind the ratios (µs)", "",
                  _table(["scenario", "variant", "method", "measure", "median", "IQR",
                          "repeats"], rows), ""]
    if runs is not None and len(runs):
        first = runs.loc[runs.groupby(["scenario", "variant", "method"]).seed.idxmin()]
        rows = [[r.scenario, r.variant, r.method, int(r.iterations),
                 PAPER_ITERATIONS.get(r.method, "–") if r.scenario == "scalar-doublet" else "–",
                 "yes" if r.converged else "no", _fmt(r.cost), int(r.gradient_passes)]
                for _, r in first.iterrows()]
        lines += ["## Iterations to convergence (first seed)", "",
                  "Convergence: J unchanged in four significant digits between iterations "
                  "(the paper's rule).", "",
                  _table(["scenario", "variant", "method", "iterations", "paper", "converged",
                          "J", "passes per gradient"], rows), ""]
        conv = runs.groupby(["scenario", "variant", "method"]).converged.mean()
        lines += ["Fraction of runs converged: " + ", ".join(
            f"{k[2]} {k[1]} {v:.3f}" for k, v in conv.items()), ""]
    if est is not None and len(est):
        mc = _monte_carlo(est)
        if mc:
            lines += ["## Monte Carlo check of the Cramér–Rao bounds", "",
                      "Coverage = fraction of seeds with |θ̂ − θ| ≤ 1.96 CRB; 0.95 if the "
                      "bounds are right and the estimates unbiased and Gaussian. std/CRB near 1 "
                      "says the bound predicts the scatter.", ""]
            rows = [[s, v, m, p, n, _fmt(mean), _fmt(std), _fmt(crb), _fmt(t),
                     _fmt(std / crb if crb else math.nan, 2), _fmt(cov, 3)]
                    for s, v, m, p, n, mean, std, crb, t, cov in mc]
            lines += [_table(["scenario", "variant", "method", "θ", "seeds", "mean θ̂",
                              "std θ̂", "mean CRB", "truth", "std/CRB", "coverage"], rows), ""]
            if any(r[1] == "wrong-q" for r in mc):
                lines += ["In *wrong-q* the identification assumes q = 0.1 while the data have "
                          "q = 0.01: the bounds are computed under the assumed noise, so they "
                          "overstate the scatter (std/CRB ≈ 0.5) and the coverage is near 1. "
                          "That is the price of a wrong noise model, as the paper's Table 1 "
                          "shows (CRBs doubled), not a defect of the bound.", ""]
    if est is not None and (est.scenario == "bo105-3211").any():
        lines += _bo105_section(folder, est, _read(folder, "modes.csv"),
                                _read(folder, "validation.csv"), ratios, figures)
    x0 = _read(folder, "initial_states.csv")
    if x0 is not None and (x0.scenario == "scalar-multi").any():
        lines += _multi_section(x0[x0.scenario == "scalar-multi"], runs)
    scaling = _read(folder, "scaling.csv")
    if scaling is not None and len(scaling):
        lines += _scaling_section(folder, scaling)
        figures.append("scaling.png")
    perf_md = folder / "perf.md"
    if perf_md.exists():
        text = perf_md.read_text().splitlines()
        lines += ["## " + text[0].lstrip("# ")] + [("#" + t if t.startswith("## ") else t)
                                                 for t in text[1:]] + [""]
        if (folder / "perf.png").exists():
            figures.append("perf.png")
    if figures:
        lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    atomic_write(folder / "REPORT.md", "\n".join(lines))
