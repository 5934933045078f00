"""Write scenarios/bo105-3211.toml from reference/bo105_derivatives.csv (paper Tables 2–3).

The BO-105 rigid-body model of the paper's §V: 8 rigid-body states (u v w p q r φ θ) and
four first-order rotor-lag states driven by the controls; 11 measurements (the 8 states and
the body-axis specific forces a_x a_y a_z). Kinematic terms at the trim U0 = 40 m/s,
W0 = −1.5 m/s, V0 = 0, Θ0 = 0, g = 9.81. Truth: the paper's Smoothing column; start: the DLR
column (a realistic prior model). Measurement errors are parameters: scale factors k_u, k_v,
k_w on the velocity sensors and biases b_p, b_q on the roll and pitch rate gyros; a bias
enters through the constant input channel ``one`` (a column of ones in every CSV).

    python tools/make_bo105.py           # rewrites idbench/scenarios/bo105-3211.toml
    python tools/make_bo105.py --check   # exit 1 if the shipped file differs, write nothing

Edit the scenario here, not in the file: tests/test_model.py checks that this script writes
the shipped file exactly.
"""
import argparse
import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
U0, W0, V0, G = 40.0, -1.5, 0.0, 9.81
STATES = ["u", "v", "w", "p", "q", "r", "phi", "theta", "x_lon", "x_lat", "x_ped", "x_col"]
CONTROLS = ["lon", "lat", "ped", "col"]
INPUTS = ["d_lon", "d_lat", "d_ped", "d_col", "one"]
OUTPUTS = ["u_m", "v_m", "w_m", "p_m", "q_m", "r_m", "phi_m", "theta_m", "a_x", "a_y", "a_z"]
RIGID = ["u", "v", "w", "p", "q", "r"]
# kinematic terms added to the aerodynamic derivative (BO105 reconstruction)
KINEMATIC = {("X", "q"): -W0, ("X", "r"): V0, ("Y", "p"): W0, ("Y", "r"): -U0,
             ("Z", "p"): -V0, ("Z", "q"): U0}
ONE = 'one = { design = "step", amplitude = 1.0 }'   # the constant bias input
REPORT_INTRO = ("Truth = the paper's Smoothing column (Tables 2–3); start = the DLR column; "
                "four 3211 maneuvers identified at once. Our estimate ± CRB is from one "
                "simulated realization, so it is compared with the truth, not with the "
                "paper's numbers.")
PAPER_CLAIM = ("per_iteration_cpu_ratio smoothing-id/filter-error-ml (BO-105; ML without "
               "initial conditions)")              # a row of reference/paper_claims.csv
Q_DIAG = [0.04, 0.04, 0.04, 0.0004, 0.0004, 0.0004]   # held force/moment disturbances
R_DIAG = [0.01, 0.01, 0.01, 2.5e-5, 2.5e-5, 2.5e-5, 1.2e-5, 1.2e-5, 0.0025, 0.0025, 0.0025]
NOISE_START = 4.0     # the noise-estimated variant starts every variance at 4× its truth
SENSORS = {"k_u": (1.0, 0.98), "k_v": (1.0, 1.03), "k_w": (1.0, 1.02),
           "b_p": (0.0, 0.004), "b_q": (0.0, -0.003)}   # (start, truth)


def noise_variant():
    """The variant with the 11 measurement-noise variances as parameters (R unknown, Q kept):
    only the likelihood methods run (J* has no minimum in R). Q is not in it: on these four
    15-s maneuvers the likelihood's maximum in the disturbance variances sits on q = 0 for
    some of them (measured), so they are not determined by the data."""
    names = [f"r_{o}" for o in OUTPUTS]
    pars = "\n".join(f"parameters.{k} = {{ initial = {NOISE_START * v!r}, true = {v!r}, "
                     "lower = 0.0 }" for k, v in zip(names, R_DIAG))
    return ("# noise-estimated: R's 11 variances estimated with the 58 parameters, from 4× "
            "their truth;\n# smoothing-ml's default H_0 (the Gauss–Newton matrix of J*, the "
            "variances' columns by\n# differences): from H_0 = I the variances, 1e4 times "
            "smaller than the derivatives, barely\n# move.\n"
            "[variants.noise-estimated]\n"
            'bench.methods = ["smoothing-ml", "filter-error-ml/adjoint"]\n'
            'bench.options.smoothing-ml = { max_iter = 300 }\n'
            'bench.options."filter-error-ml/adjoint" = { gradient = "adjoint", max_iter = 300 }\n'
            "noise.R = { diag = [" + ", ".join(f'"{k}"' for k in names) + "] }\n" + pars)


NOISE_VARIANT = noise_variant()


def scenario_text():
    """The scenario file's text (what main writes)."""
    rows = {r["derivative"]: r for r in csv.DictReader(open(ROOT / "idbench" / "reference" /
                                                            "bo105_derivatives.csv"))}
    free = {k: r for k, r in rows.items() if r["assumed_zero"] == "false"}
    n = len(STATES)
    A = [[0.0] * n for _ in range(n)]
    B = [[0.0] * len(INPUTS) for _ in range(n)]
    idx = {s: i for i, s in enumerate(STATES)}

    def entry(name, shift=0.0):
        if name not in free:
            return shift if shift else 0.0
        if shift:
            return f"{name} + {shift!r}" if shift > 0 else f"{name} - {-shift!r}"
        return name

    for force, row in zip("XYZLMN", RIGID):
        for s in RIGID:
            A[idx[row]][idx[s]] = entry(f"{force}_{s}", KINEMATIC.get((force, s), 0.0))
        for c in CONTROLS:
            A[idx[row]][idx[f"x_{c}"]] = entry(f"{force}_{c}")
    A[idx["u"]][idx["theta"]] = -G
    A[idx["v"]][idx["phi"]] = G
    A[idx["phi"]][idx["p"]] = 1.0
    A[idx["theta"]][idx["q"]] = 1.0
    for j, c in enumerate(CONTROLS):
        A[idx[f"x_{c}"]][idx[f"x_{c}"]] = f"-1/tau_{c}"
        B[idx[f"x_{c}"]][j] = f"1/tau_{c}"
    H = [[0.0] * n for _ in OUTPUTS]
    D = [[0.0] * len(INPUTS) for _ in OUTPUTS]
    for i, s in enumerate(["u", "v", "w"]):
        H[i][idx[s]] = f"k_{s}"
    for i, s in enumerate(["p", "q", "r", "phi", "theta"], start=3):
        H[i][idx[s]] = 1.0
    D[3][INPUTS.index("one")] = "b_p"
    D[4][INPUTS.index("one")] = "b_q"
    for i, force in enumerate("XYZ", start=8):  # specific forces: the aerodynamic rows
        for s in RIGID:
            H[i][idx[s]] = entry(f"{force}_{s}")
        for c in CONTROLS:
            H[i][idx[f"x_{c}"]] = entry(f"{force}_{c}")
    # process noise: force and moment disturbances (turbulence) on u̇ v̇ ẇ ṗ q̇ ṙ
    Bw = [[1.0 if STATES[i] == s else 0.0 for s in RIGID] for i in range(n)]

    def fmt(v):
        return f'"{v}"' if isinstance(v, str) else repr(float(v))

    def mat(M):
        return "[\n" + "".join("  [" + ", ".join(fmt(v) for v in r) + "],\n" for r in M) + "]"

    pars = []
    for k, r in free.items():
        pars.append(f'{k} = {{ initial = {float(r["dlr"])!r}, true = {float(r["smoothing"])!r} }}')
    for k, (start, truth) in SENSORS.items():
        pars.append(f"{k} = {{ initial = {start!r}, true = {truth!r} }}")
    text = f'''# Generated by tools/make_bo105.py from reference/bo105_derivatives.csv: do not edit.
# BO-105 rigid-body model of the paper's §V (Tables 2-3), reconstructed: truth = the paper's
# Smoothing column, start = the DLR column. Trim U0 = 40 m/s, W0 = -1.5 m/s, g = 9.81.
# Units: m/s, rad, rad/s; controls in % of travel; the input "one" is a constant 1
# (it carries the rate-gyro biases b_p, b_q). dt = 0.05 s (20 samples/s).
# Noise levels: light turbulence as force/moment disturbances, std 0.2 m/s^2 (u v w rows)
# and 0.02 rad/s^2 (p q r rows), held over a sample; sensors: 0.1 m/s, 0.005 rad/s (0.3
# deg/s), 0.0035 rad (0.2 deg), 0.05 m/s^2 — typical of a flight-test instrumentation.
name = "bo105-3211"
description = "BO-105 helicopter, 12 states, 11 outputs, 58 parameters, four 3211 maneuvers"
time = "continuous"
dt = 0.05
states = {STATES!r}
inputs = {INPUTS!r}
outputs = {OUTPUTS!r}
noises = ["gust_u", "gust_v", "gust_w", "gust_p", "gust_q", "gust_r"]

[matrices]
A = {mat(A)}
B = {mat(B)}
B_w = {mat(Bw)}
H = {mat(H)}
D = {mat(D)}

[noise]
Q = {{ diag = {Q_DIAG!r} }}
R = {{ diag = {R_DIAG!r} }}

[initial_state]
mean = {[0.0] * n!r}
covariance = {{ diag = [1.0, 1.0, 1.0, 0.01, 0.01, 0.01, 0.003, 0.003, 1.0, 1.0, 1.0, 1.0] }}

[parameters]
{chr(10).join(pars)}

[simulation]
seed = 105
samples = 300
'''
    for j, c in enumerate(CONTROLS):
        init = [0.0] * n
        init[0], init[1], init[2] = (0.5, -0.3, 0.2) if j % 2 == 0 else (-0.4, 0.3, -0.1)
        text += f'''
[[simulation.maneuvers]]
name = "3211_{c}"
initial_state = {init!r}
inputs = {{ d_{c} = {{ design = "3211", amplitude = 4.0, width = 10, start = 20 }}, {ONE} }}
'''
    for c in CONTROLS:
        text += f'''
[[simulation.validation]]
name = "doublet_{c}"
samples = 200
inputs = {{ d_{c} = {{ design = "doublet", amplitude = 4.0, width = 20, start = 20 }}, {ONE} }}
'''
    text += '''
# What `idbench bench bo105-3211` runs. ML keeps the initial states at x̄0 = 0 in x0-fixed
# (the paper's 11 % comparison) and estimates them (48 more parameters) in x0-estimated;
# smoothing-id estimates them through the smoother in both. smoothing-id is the paper's
# BFGS (from H_0 = the inverse Gauss–Newton matrix of J* at the start, tangent pass:
# 58 parameters), smoothing-id/newton the
# Newton variant (exact Hessian from the tangent pass); filter-error-ml is the paper's ML
# (sensitivities), filter-error-ml/adjoint ML with its adjoint gradient; all but the paper's
# BFGS stop when the remaining Newton step is below 1e-3 CRB (stop = "optimal").
[bench]
methods = ["smoothing-id", "filter-error-ml", "smoothing-id/newton", "filter-error-ml/adjoint"]
repeats = 5               # timed repeats per method (2 left the totals ±30 %)
seeds = 5
validation_outputs = ["p_m", "q_m"]

[bench.options.smoothing-id]
steady_state = true
optimizer = "bfgs"
initial_hessian = "tangent"
crb = "hessian"
stop = "paper"
tol = 1e-8
max_iter = 300

[bench.options."smoothing-id/newton"]
optimizer = "newton"
stop = "optimal"
max_iter = 50

[bench.options.filter-error-ml]       # the paper's ML: sensitivity passes, Gauss–Newton
steady_state = true
gradient = "sensitivity"
stop = "optimal"
max_iter = 50

# ML at its best: adjoint gradient, quasi-Newton; the options of filter-error-ml above apply
# to this label too (steady filter from x̄0, as the paper's ML), written out here
[bench.options."filter-error-ml/adjoint"]
steady_state = true
gradient = "adjoint"

# x0-fixed also runs smoothing-ml (the exact likelihood from the smoothing pass, its default
# options: BFGS from the Gauss–Newton matrix of J*, CRB from the eq. 14 information of the
# exact likelihood), the sound method built on the paper's pass, beside ML.
[variants.x0-fixed]
bench.methods = ["smoothing-id", "filter-error-ml", "smoothing-id/newton",
                 "filter-error-ml/adjoint", "smoothing-ml"]

[variants.x0-estimated.bench.options.filter-error-ml]
estimate_initial_state = true

''' + NOISE_VARIANT + '''

# What `idbench report` shows for this scenario, beside the CPU ratios, timings and
# iteration counts every scenario gets. Claims: rows of idbench/reference/paper_claims.csv.
[bench.report]
title = "BO-105 helicopter (paper §V), simulated from the reconstructed model"
intro = "''' + REPORT_INTRO + '''"
sections = ["estimates", "within-3crb", "modes", "validation", "ratios"]
claims = [
  { claim = "''' + PAPER_CLAIM + '''", variants = ["x0-fixed"] },
]

[bench.report.titles]
estimates = "Tables 2–3: derivatives"
within-3crb = "Fraction of identified parameters within 3 CRB of the truth (goal ≥ 0.90)"
modes = "Table 4: modes (continuous-time eigenvalues)"
validation = "Validation (Figs. 3–4): doublets on each axis, model driven by the measured inputs"
ratios = "CPU ratios on the BO-105 (paper: 0.11 per iteration, ML without initial conditions)"

[bench.report.estimates]   # the paper's Tables 2-3 beside the estimates
reference = "bo105_derivatives.csv"
key = "derivative"
columns = { ames = "Ames", dlr = "DLR (start)", smoothing = "paper Smoothing" }
start = false

[bench.report.modes]       # the paper's Table 4: the modes to find among the eigenvalues
reference = "bo105_modes.csv"
column = "smoothing"
label = "paper Smoothing"
'''
    return text


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="compare with the shipped file instead of writing it")
    args = parser.parse_args(argv)
    shipped = ROOT / "idbench" / "scenarios" / "bo105-3211.toml"
    if args.check:
        same = shipped.read_text() == scenario_text()
        print(f"{shipped.relative_to(ROOT)}: {'up to date' if same else 'differs from the script'}")
        return 0 if same else 1
    shipped.write_text(scenario_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
