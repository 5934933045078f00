"""Filter-error maximum likelihood (the paper's §III standard of comparison; MATH §3).

Cost of maneuver j, innovations ν_k of a Kalman filter in predictor form:

* ``steady_state=false`` (default): the time-varying filter from (x̄_0, P_0), the exact
  likelihood J = ½Σ(e_kᵀΣ_k⁻¹e_k + ln|Σ_k|) (per channel: missing outputs are skipped).
  P_0 = 0 when the initial state is known; a diffuse P_0 is an InputError on
  ``initial_state.covariance`` (the exact filter needs a proper P_0) unless
  ``estimate_initial_state`` makes x_0 a parameter;
* ``steady_state=true``: P from the DARE, K = PHᵀR̄⁻¹, J = ½Σν_kᵀR̄⁻¹ν_k + ½N ln|R̄| (eq. 11),
  started at x̄_0 whatever P_0 (the paper's approximation). At a sample with only the
  outputs s present the gain is PH_sᵀR̄_ss⁻¹ with the same steady P.

Total J_T = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) + Σ_j α_j J_j.

Gradients, one pass through the data per parameter and maneuver (``sensitivity``; default
analytic for the steady filter, perturbation for the time-varying one):

* analytic, steady: the sensitivity filter of MATH §3, ∂P from the discrete Lyapunov
  equation, ∂K and ∂R̄ exactly; analytic, time varying: ∂P_k propagated beside P_k (the
  exact derivative of the Riccati recursion, see idbench.filtering.tv_sensitivity);
* perturbation (Milne): one filter run at θ + δe_i per parameter, δ = 1e-7·max(1, |θ_i|),
  FORWARD differences of the innovations and of their covariances, ∂ν ≈ (ν(θ+δe_i) − ν)/δ
  (first-order accurate; p + 1 filter passes per gradient, like the analytic variant).

With known Q, R (``innovation_covariance=riccati``) the gradient is exact:
Σ νᵀR̄⁻¹∂ν − ½Σ νᵀR̄⁻¹∂R̄R̄⁻¹ν + ½Σ tr(R̄⁻¹∂R̄) (R̄ → Σ_k for the time-varying filter).
``innovation_covariance=estimated`` is the MMLE3 relaxation: the gain still comes from the
model's Q, R, but the weighting R̄ is eq. 13, R̄ = (1/N)Σν_kν_kᵀ (pooled over maneuvers with
α_j, over the fully measured samples), held fixed during the θ step (gradient eq. 12,
information eq. 14 without the ln|R̄| term) and re-estimated at every new θ. The reported
cost is then the concentrated likelihood J(θ, R̄(θ)); by the envelope theorem its
gradient is exactly eq. 12 when every measured sample is complete (with partially
measured samples R̄ is not the exact minimizer and eq. 12 is an approximation).

Step (modified Newton–Raphson / Gauss–Newton): θ ← θ − M⁻¹∇J with the information matrix of
eq. 14, M_ij = Σ ∂_iνᵀR̄⁻¹∂_jν (+ ½Σ tr(R̄⁻¹∂_iR̄R̄⁻¹∂_jR̄) with known noise, + Θ⁻¹), the
step halved while the cost does not fall (a point where the filter cannot be computed counts
as a rise); stop by idbench.optimize.converged_by (the paper's four digits when ``tol`` is
None, with the Gauss–Newton predicted decrease ½∇JᵀM⁻¹∇J as guard). CRB = sqrt(diag(M⁻¹))
at the final θ (Cholesky; inf where M is singular).

``estimate_initial_state``: each maneuver's x_0 becomes n extra parameters (the filter
starts from it with P_0 = 0; a proper model P_0 adds ½(x_0−x̄_0)ᵀP_0⁻¹(x_0−x̄_0)); maneuver
j's x_0 sensitivities run on maneuver j only (∂x̄_0 = e_l).

Pass counting: ``filter`` += 1 per maneuver per filter pass (also trial points of the step
control, which need no sensitivities), ``sensitivity`` += 1 per parameter per maneuver.
One gradient costs (p + 1) passes per maneuver, p counting that maneuver's n initial-state
parameters when estimated. The information matrix is accumulated over time chunks so that
its memory stays bounded (CHUNK_DOUBLES) on long records; each parameter still makes one
pass. ``evaluate(θ)`` takes the model's θ (x_0 at x̄_0 when estimated, its passes still
made) or the full vector [θ; x_0 per maneuver], and returns the gradient of the same length.
"""
from __future__ import annotations

import numpy as np

from idbench.driver import Objective, ObjectiveError, Point, refuse_noise_parameters
from idbench import filtering as flt
from idbench.errors import InputError
from idbench.filter_ml import FAILURES, Setup, filter_pass, sensitivities, settings
from idbench.method import Method, Option


class FilterErrorObjective(Objective):
    """J_T at φ = [θ; x_0 per maneuver]: one filter pass (trial points), then p sensitivity
    passes for ∇J_T and the information M of eq. 14 (the Gauss–Newton curvature)."""
    curvature = "gauss-newton"
    curvature_label = "information matrix (paper eq. 14)"

    def __init__(self, problem, options):
        st = settings(options)
        options = dict(options, sensitivity="analytic" if st.analytic else "perturbation")
        super().__init__(problem, options)
        if st.analytic:   # the analytic sensitivity filters hold Q and R fixed
            refuse_noise_parameters(problem, "filter-error-ml with analytic sensitivities",
                                    "use sensitivity=perturbation, or smoothing-ml")
        self.setup = Setup(problem, st)
        model = problem.model
        if st.steady:
            self._check_steady_filter(model)
        self.note = ("; warning: the steady-state filter starts at x̄_0 with the initial "
                     "state neither known nor estimated: its transient is not modeled "
                     "(estimate_initial_state=true or steady_state=false)"
                     if st.steady and not st.x0_est and not problem.x0_known else "")
        if st.x0_est:
            self.extra_names = tuple(f"x0[{j}].{s}" for j in range(len(self.setup.mans))
                                     for s in model.states)

    @staticmethod
    def _check_steady_filter(model):
        """The steady-state filter must exist at the start values: an input error naming
        the poles outside the unit circle otherwise."""
        system = model.system(model.theta0)
        try:
            flt.steady_gains(system)
        except FAILURES:
            poles = [lam for lam in np.linalg.eigvals(system.Phi) if abs(lam) >= 1.0]
            said = ", ".join(f"{complex(lam):.4g}" for lam in poles) or "none"
            raise InputError(model.source, "parameters", "no steady-state Kalman filter at "
                             f"the start values (discrete poles on or outside the unit "
                             f"circle: {said}); use other start values or "
                             "steady_state=false") from None

    def extra_start(self):
        return np.concatenate([self.setup.x0bar] * (len(self.extra_names) // self.setup.n)
                              if self.extra_names else [np.zeros(0)])

    def trial(self, x):
        try:
            nom = filter_pass(self.problem, self.setup, x)
        except FAILURES as exc:
            raise ObjectiveError(f"filter cannot be computed: {exc}") from None
        return Point(nom.phi, nom.cost, data=nom)

    def evaluate(self, x, curvature=True):
        point = x if isinstance(x, Point) else self.trial(x)
        try:
            g, M = sensitivities(self.problem, self.setup, point.data, want_info=curvature)
        except FAILURES as exc:
            raise ObjectiveError(f"sensitivities cannot be computed: {exc}") from None
        return Point(point.x, point.cost, g, M, data=point.data)

    def initial_states(self, point):
        return tuple(np.array(x, dtype=float) for x in self.setup.x0s(point.x))


class FilterErrorML(Method):
    name = "filter-error-ml"
    summary = ("filter-error maximum likelihood: Kalman filter + one sensitivity pass per "
               "parameter; Gauss–Newton (paper §III)")
    driver = "gauss-newton"
    options = {
        "steady_state": Option(bool, False, "steady-state filter (DARE) instead of the exact "
                               "time-varying filter from x̄0, P0"),
        "sensitivity": Option(str, None, "analytic sensitivity filters or one perturbed filter "
                              "run per parameter (forward differences); default analytic with "
                              "steady_state=true, perturbation otherwise",
                              ("analytic", "perturbation")),
        "innovation_covariance": Option(str, "riccati", "R̄ from the Riccati equation with the "
                                        "model's Q, R (exact gradient) or estimated by eq. 13 "
                                        "and held fixed in the θ step (MMLE3)",
                                        ("riccati", "estimated")),
        "estimate_initial_state": Option(bool, False, "each maneuver's x0 as n extra "
                                         "parameters"),
    }

    def objective(self, problem, options):
        return FilterErrorObjective(problem, options)
