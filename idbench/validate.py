"""Validation of a fitted model on data (``idbench validate``, ``FitResult.validate``).

For each maneuver (as every method sees it: the model file's delays and detrending
applied), at the estimates θ̂:

* **simulation** — the deterministic response (w = v = 0) to the measured inputs from the
  initial state x̂_0 fitted by least squares on the record: z − ŷ_free(x̄_0) = O(x_0 − x̄_0)
  with O_k = HΦ^k, over the present measurements, each output weighted by R_ii^{-1/2}
  (minimum-norm solution; a known x_0 — P_0 = 0 — is used as it is);
* **one-step prediction** — the time-varying Kalman filter from the model's x̄_0, P_0
  (a diffuse P_0 becomes 1e6·I) gives ŷ_{k|k−1} and the innovations e_k with their
  covariances Σ_k;
* **fit %** per output, 100·(1 − ‖y − ŷ‖/‖y − ȳ‖) over the present samples, for both;
* **whiteness** of the standardized innovations ε_k,i = e_k,i / sqrt(Σ_k,ii): the
  autocorrelation r_1 … r_L with the 99 % band ±2.576/√N, and the Ljung–Box statistic
  Q = N(N+2) Σ r_k²/(N−k) against χ²(L) (as statsmodels' ``acorr_ljungbox``; white when
  p ≥ 0.01);
* **cross-correlation** of ε with each measured input over lags −L … L (same band): a
  residual correlated with a past input (lag > 0) is dynamics the model misses.

Missing measurements are left out (their cells count as zero in the correlation sums).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .errors import EvaluationError, InputError, quote
from .io import save_figure

LAGS = 20
Z99 = 2.5758293035489004      # two-sided 99 % quantile of the standard normal
LEVEL = 0.01                  # Ljung–Box: white when p ≥ LEVEL
DIFFUSE_P0 = 1e6              # P_0 = DIFFUSE_P0·I stands in for a diffuse prior
METHOD_X0 = ("least squares on the record's deterministic response, outputs weighted by "
             "R^-1/2 (x_0 = x̄_0 when P_0 = 0)")


def num(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# -- the fit file ---------------------------------------------------------------------

def read_fit(path, model):
    """θ̂ in model order from a fit JSON file (``identify --output``: parameters → estimate)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, "", "not UTF-8 text") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, "", f"not JSON: {exc.msg} (line {exc.lineno})") from None
    except RecursionError:
        raise InputError(path, "", "not a fit file: JSON nested too deep") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise InputError(path, "parameters", "missing: a fit file is the JSON identify "
                         "--output writes (parameters → estimate)")
    pars = doc["parameters"]
    for name in pars:
        if name not in model.names:
            raise InputError(path, f"parameters.{name}", f"not a parameter of {model.source}")
    theta = []
    for name in model.names:
        if name not in pars:
            raise InputError(path, f"parameters.{name}", f"missing (a parameter of "
                             f"{model.source})")
        spec = pars[name]
        est = spec.get("estimate") if isinstance(spec, dict) else spec
        if isinstance(est, bool) or not isinstance(est, (int, float)) or not math.isfinite(est):
            raise InputError(path, f"parameters.{name}.estimate", f"must be a finite number, "
                             f"got {quote(est)}")
        theta.append(float(est))
    return np.array(theta)


def system_at(model, theta, source):
    try:
        return model.system(np.asarray(theta, dtype=float))
    except EvaluationError as exc:
        raise InputError(source, "parameters", f"the model cannot be evaluated at these "
                         f"estimates: {exc.field}: {exc.message}") from None


# -- simulation and prediction --------------------------------------------------------

def initial_state(model, system, man):
    """x̂_0 by least squares on the deterministic response (module docstring)."""
    from .simulate import simulate_outputs
    x0bar = np.asarray(model.x0, dtype=float)
    if model.P0 is not None and not np.any(model.P0):
        return x0bar.copy()
    n, N = model.n, man.N
    free = simulate_outputs(system, man.u, x0bar, None)
    O = np.empty((N, system.H.shape[0], n))
    X = np.eye(n)
    with np.errstate(all="ignore"):
        for k in range(N):
            O[k] = system.H @ X
            X = system.Phi @ X
    w = 1.0 / np.sqrt(np.clip(np.diag(system.R), 1e-300, None))
    A = (O * w[None, :, None])[man.mask]
    b = ((man.z - free) * w)[man.mask]
    if not A.size or not np.all(np.isfinite(A)) or not np.all(np.isfinite(b)):
        return x0bar.copy()
    try:
        delta = np.linalg.lstsq(A, b, rcond=None)[0]
    except np.linalg.LinAlgError:
        return x0bar.copy()
    return x0bar + delta


def simulate_record(model, theta, man, system=None):
    """(ŷ (N, m) — the deterministic response from the least-squares x̂_0 —, x̂_0)."""
    from .simulate import simulate_outputs
    system = system or model.system(np.asarray(theta, dtype=float))
    x0 = initial_state(model, system, man)
    return simulate_outputs(system, man.u, x0, None), x0


def predict_record(model, theta, man, system=None):
    """(ŷ_{k|k−1}, e, standardized e) of the time-varying Kalman filter, NaN where not
    measured; None when the filter fails (an innovation covariance not positive definite)."""
    from .filtering import FilterError, run_tv_filter
    system = system or model.system(np.asarray(theta, dtype=float))
    P0 = model.P0 if model.P0 is not None else DIFFUSE_P0 * np.eye(model.n)
    try:
        e, S, _, _ = run_tv_filter(system, man.mask, man.u, man.z, model.x0, P0)
    except (FilterError, np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    var = np.einsum("kii->ki", S)
    with np.errstate(all="ignore"):
        eps = np.where(man.mask, e / np.sqrt(var), np.nan)
    e = np.where(man.mask, e, np.nan)
    return man.z - e, e, eps


# -- statistics -----------------------------------------------------------------------

def fit_percent(y, yhat):
    """100·(1 − ‖y − ŷ‖/‖y − ȳ‖) (None when y is constant or ŷ not finite)."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    den = np.linalg.norm(y - y.mean()) if y.size else 0.0
    if den == 0 or not np.all(np.isfinite(yhat)):
        return None
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def _centered(x, present):
    x = np.asarray(x, dtype=float)
    return np.where(present, x - np.mean(x[present]), 0.0) if present.any() else \
        np.zeros_like(x)


def autocorrelation(x, present, lags):
    """r_0 … r_lags of x over its present samples (r_0 = 1; the sums of statsmodels' acf)."""
    xc = _centered(x, present)
    den = float(xc @ xc)
    N = xc.size
    if den <= 0:
        return np.full(lags + 1, np.nan)
    return np.array([float(xc[:N - k] @ xc[k:]) / den for k in range(lags + 1)])


def ljung_box(r, n, lags):
    """(Q, p) of the Ljung–Box test from the autocorrelations r (r[0] = 1), n samples."""
    from scipy.stats import chi2
    k = np.arange(1, lags + 1)
    Q = float(n * (n + 2) * np.sum(r[1:lags + 1] ** 2 / (n - k)))
    return Q, float(chi2.sf(Q, lags))


def cross_correlation(x, present, u, lags):
    """r_xu(τ) = Σ_t x_{t+τ} u_t / sqrt(Σx² Σu²), τ = −lags … lags (x centered over its
    present samples, u over all); None for a constant u."""
    xc = _centered(x, present)
    uc = np.asarray(u, float) - np.mean(u)
    den = math.sqrt(float(xc @ xc) * float(uc @ uc))
    if not den > 0 or float(np.ptp(u)) == 0.0:
        return None
    N = xc.size
    out = []
    for tau in range(-lags, lags + 1):
        if tau >= 0:
            out.append(float(xc[tau:] @ uc[:N - tau]) if tau < N else 0.0)
        else:
            out.append(float(xc[:N + tau] @ uc[-tau:]) if -tau < N else 0.0)
    return np.array(out) / den


# -- one record, a dataset -----------------------------------------------------------

def validate_record(model, theta, man, lags=LAGS, system=None):
    """(JSON entry, series for the CSV files and the figure) of one maneuver."""
    from .data import measured_inputs
    system = system or model.system(np.asarray(theta, dtype=float))
    ysim, x0 = simulate_record(model, theta, man, system)
    pred = predict_record(model, theta, man, system)
    z = np.where(man.mask, man.z, np.nan)
    ypred, e, eps = pred if pred is not None else (np.full_like(z, np.nan),) * 3
    inputs = [(j, name) for j, name in enumerate(model.inputs)
              if name in measured_inputs(model)]
    series = {"name": man.name, "t": man.t0 + np.arange(man.N) * model.dt, "z": z,
              "sim": ysim, "pred": ypred, "e": e, "eps": eps, "acf": {}, "xcorr": {},
              "band": {}, "lags": 0}
    outputs = {}
    white_all = True
    L_used = 0
    for i, out in enumerate(model.outputs):
        present = man.mask[:, i]
        n = int(present.sum())
        y = man.z[present, i]
        entry = {"samples": n,
                 "fit_simulation": fit_percent(y, ysim[present, i]),
                 "fit_prediction": fit_percent(y, ypred[present, i]) if pred else None,
                 "rms_simulation": num(np.sqrt(np.mean((y - ysim[present, i]) ** 2)))
                 if n else None,
                 "rms_prediction": num(np.sqrt(np.mean((y - ypred[present, i]) ** 2)))
                 if n and pred else None}
        L = min(int(lags), n - 2)
        if pred is None or L < 1 or not np.all(np.isfinite(eps[present, i])):
            entry.update(band=None, autocorrelation=None, outside_band=None, ljung_box=None,
                         white=None, cross_correlation=None)
            white_all = False
            outputs[out] = entry
            continue
        L_used = max(L_used, L)
        band = Z99 / math.sqrt(n)
        r = autocorrelation(eps[:, i], present, L)
        Q, p = ljung_box(r, n, L)
        white = bool(p >= LEVEL)
        white_all &= white
        cross = {}
        for j, name in inputs:
            c = cross_correlation(eps[:, i], present, man.u[:, j], L)
            series["xcorr"][(out, name)] = c
            if c is None:
                cross[name] = None
                continue
            k = int(np.argmax(np.abs(c)))
            cross[name] = {"max_abs": num(abs(c[k])), "lag": k - L,
                           "outside_band": int(np.sum(np.abs(c) > band))}
        entry.update(band=band, autocorrelation=[num(v) for v in r[1:]],
                     outside_band=int(np.sum(np.abs(r[1:]) > band)),
                     ljung_box={"lags": L, "statistic": num(Q), "p_value": num(p)},
                     white=white, cross_correlation=cross)
        series["acf"][out] = r
        series["band"][out] = band
        outputs[out] = entry
    series["lags"] = L_used
    doc = {"maneuver": man.name, "samples": int(man.N),
           "initial_state": [num(v) for v in x0],
           "prediction": "time-varying Kalman filter from x̄_0, P_0" if pred else
           "failed: an innovation covariance is not positive definite",
           "white": white_all if pred else None, "outputs": outputs}
    return doc, series


def check_lags(model, dataset, lags, files=None):
    """An InputError when ``lags`` exceeds N − 2 for an output of a maneuver (N its measured
    samples; an output with fewer than 3 has no whiteness statistics at any L): named by its
    file (``files``) or maneuver, with the limit — checked before anything is computed."""
    for j, man in enumerate(dataset.maneuvers):
        counts = np.asarray(man.mask).sum(axis=0)
        tested = [(int(n), out) for n, out in zip(counts, model.outputs) if n >= 3]
        if not tested:
            continue
        n, out = min(tested)
        if lags > n - 2:
            where = files[j] if files is not None else man.name
            raise InputError(where, "--lags", f"{lags} is more than N − 2 = {n - 2} lags "
                             f"(output {quote(out)} has N = {n} measured samples here)")


def validation(model, theta, dataset, lags=None, files=None, source="parameters"):
    """(JSON object, series per maneuver) of the validation on every maneuver. ``lags``:
    L of every output, at most N − 2 of each (:func:`check_lags`); None: LAGS, cut to N − 2
    on a shorter record (the JSON's ``lags`` is then the largest L used)."""
    if lags is not None:
        if isinstance(lags, bool) or int(lags) < 1:
            raise InputError("option", "--lags", "must be an integer ≥ 1")
        check_lags(model, dataset, int(lags), files)
    theta = np.asarray(theta, dtype=float)
    system = system_at(model, theta, source)
    entries, series = [], []
    for j, man in enumerate(dataset.maneuvers):
        doc, ser = validate_record(model, theta, man, LAGS if lags is None else int(lags),
                                   system)
        if files is not None:
            doc = {"file": str(files[j]), **doc}
        entries.append(doc)
        series.append(ser)
    used = int(lags) if lags is not None else max((s["lags"] for s in series), default=0)
    out = {"parameters": {n: num(v) for n, v in zip(model.names, theta)},
           "lags": used, "band_level": 0.99, "whiteness_level": LEVEL,
           "initial_state_method": METHOD_X0, "maneuvers": entries}
    return out, series


# -- files ------------------------------------------------------------------------------

def _stems(series):
    seen, out = {}, []
    for s in series:
        base = "".join(c if c.isalnum() or c in "-_." else "_" for c in s["name"]) or "maneuver"
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return out


def output_files(data_files):
    """The names ``write_validation`` gives its files in DIR for these data files (a
    maneuver is named by its file's stem): checked before anything is computed."""
    stems = _stems([{"name": Path(f).stem} for f in data_files])
    return ["validation.json", "validation.csv"] + [
        name for stem in stems for name in (f"{stem}_signals.csv", f"{stem}_correlation.csv",
                                            f"{stem}.png")]


def write_validation(folder, model, doc, series):
    """DIR/validation.json, validation.csv (one row per maneuver and output),
    STEM_signals.csv, STEM_correlation.csv and STEM.png per maneuver. Returns the paths."""
    from .io import write_json, write_table
    folder = Path(folder)
    stems = _stems(series)
    rows = []
    for entry, stem in zip(doc["maneuvers"], stems):
        entry["figure"] = f"{stem}.png"
        for out, e in entry["outputs"].items():
            lb = e["ljung_box"] or {}
            rows.append([entry["maneuver"], entry.get("file", ""), out, e["samples"],
                         _nan(e["fit_simulation"]), _nan(e["fit_prediction"]),
                         _nan(e["rms_simulation"]), _nan(e["rms_prediction"]),
                         _nan(e["band"]), "" if e["outside_band"] is None else e["outside_band"],
                         lb.get("lags", ""), _nan(lb.get("statistic")), _nan(lb.get("p_value")),
                         "" if e["white"] is None else e["white"]])
    written = []
    write_json(folder / "validation.json", doc, indent=1)
    write_table(folder / "validation.csv",
                ["maneuver", "file", "output", "samples", "fit_simulation", "fit_prediction",
                 "rms_simulation", "rms_prediction", "band", "outside_band", "lags",
                 "ljung_box", "p_value", "white"], rows)
    written += [folder / "validation.json", folder / "validation.csv"]
    for ser, stem in zip(series, stems):
        cols, data = ["time"], [ser["t"]]
        for i, out in enumerate(model.outputs):
            cols += [out, f"{out}_simulated", f"{out}_predicted", f"{out}_innovation",
                     f"{out}_standardized"]
            data += [ser["z"][:, i], ser["sim"][:, i], ser["pred"][:, i], ser["e"][:, i],
                     ser["eps"][:, i]]
        write_table(folder / f"{stem}_signals.csv", cols, zip(*data))
        L = ser["lags"]
        lag = np.arange(-L, L + 1)
        cols, data = ["lag"], [lag]
        for out, r in ser["acf"].items():
            full = np.full(lag.size, np.nan)
            k = r.size - 1
            full[L - k:L + k + 1] = np.concatenate([r[:0:-1], r])
            cols.append(f"acf_{out}")
            data.append(full)
        for (out, name), c in ser["xcorr"].items():
            full = np.full(lag.size, np.nan)
            if c is not None:
                k = (c.size - 1) // 2
                full[L - k:L + k + 1] = c
            cols.append(f"xcorr_{out}_{name}")
            data.append(full)
        write_table(folder / f"{stem}_correlation.csv", cols, zip(*data))
        figure(folder / f"{stem}.png", model, ser, _entry(doc, ser["name"]))
        written += [folder / f"{stem}_signals.csv", folder / f"{stem}_correlation.csv",
                    folder / f"{stem}.png"]
    return written


def _nan(v):
    return math.nan if v is None else v


def _entry(doc, name):
    return next(e for e in doc["maneuvers"] if e["maneuver"] == name)


def _pct(v):
    return "—" if v is None else f"{v:.1f} %"


def figure(path, model, ser, entry):
    """Per output: measured, simulated and predicted (fit % in the title); the residuals
    (prediction innovations and the simulation's error); the innovations' autocorrelation
    with the 99 % band and the Ljung–Box p-value."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = len(model.outputs)
    fig, axes = plt.subplots(m, 3, figsize=(14, 2.7 * m + 0.9), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1.6, 1.0]})
    t = ser["t"]
    for i, out in enumerate(model.outputs):
        e = entry["outputs"][out]
        ax = axes[i, 0]
        ax.plot(t, ser["z"][:, i], ".", color="0.45", ms=2.5, label="measured")
        ax.plot(t, ser["sim"][:, i], "-", color="tab:blue", lw=1.3, label="simulated")
        ax.plot(t, ser["pred"][:, i], "--", color="tab:orange", lw=1.0,
                label="one-step predicted")
        ax.set_title(f"{out}: fit {_pct(e['fit_simulation'])} simulated, "
                     f"{_pct(e['fit_prediction'])} predicted", fontsize=10)
        ax.set_ylabel(out)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8, loc="best")
        ax = axes[i, 1]
        ax.plot(t, ser["z"][:, i] - ser["sim"][:, i], "-", color="tab:blue", lw=0.8,
                alpha=0.6, label="measured − simulated")
        ax.plot(t, ser["e"][:, i], "-", color="tab:orange", lw=0.8,
                label="innovation (measured − predicted)")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{out}: residuals", fontsize=10)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8, loc="best")
        ax = axes[i, 2]
        r = ser["acf"].get(out)
        if r is not None:
            band = ser["band"][out]
            k = np.arange(1, r.size)
            outside = np.abs(r[1:]) > band
            ax.vlines(k, 0, r[1:], color=np.where(outside, "tab:red", "tab:green"), lw=2)
            ax.axhspan(-band, band, color="tab:blue", alpha=0.12, label="99 % band")
            ax.axhline(0, color="k", lw=0.6)
            lb = e["ljung_box"]
            verdict = "white" if e["white"] else "not white"
            ax.set_title(f"{out}: innovation autocorrelation\nLjung–Box p = "
                         f"{lb['p_value']:.3g}: {verdict}", fontsize=10)
            lim = max(2.5 * band, float(np.max(np.abs(r[1:]))) * 1.15)
            ax.set_ylim(-lim, lim)
            ax.set_xlim(0, r.size)
            if i == 0:
                ax.legend(fontsize=8, loc="upper right")
        else:
            ax.text(0.5, 0.5, "no innovations", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_title("autocorrelation", fontsize=10)
        ax.grid(alpha=0.3)
    for ax in axes[-1, :2]:
        ax.set_xlabel("time (s)")
    axes[-1, 2].set_xlabel("lag (samples)")
    fig.suptitle(f"{model.name} on {ser['name']}: measured, simulated from the least-squares "
                 "x₀, one-step Kalman prediction", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    save_figure(fig, Path(path))


