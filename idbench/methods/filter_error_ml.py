"""Filter-error maximum likelihood (the paper's §III standard of comparison;
docs/methods.md §3).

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

Gradient (``gradient``):

* ``adjoint`` (default with innovation_covariance=riccati): reverse mode of the filter —
  one forward Kalman pass storing what the backward sweep needs, one backward sweep giving
  ∂J/∂(Φ, Γu, Γw, H, D, Q, R, x̄_0, P_0), then the same pull-back to θ as smoothing-id
  (idbench/adjoint.py; steady state: the DARE's adjoint is one Lyapunov equation). Driver:
  the shared quasi-Newton from H_0 = the inverse eq. 14 information at the start, which
  also judges the answer and gives the CRB (p sensitivity passes each time, counted as
  ``*_hessian``; with noise parameters and ``sensitivity=perturbation`` the Hessian by
  central differences of the adjoint gradient instead). ML at its best.
* ``sensitivity`` (the paper's §III, MMLE3): one pass per parameter and maneuver — the
  analytic ones run together as one stacked recursion, n × p sensitivity states (BLAS 3,
  idbench/filtering.py) — (``sensitivity``: analytic by default, noise parameters
  included — for the steady filter the sensitivity filter, ∂P from a discrete Lyapunov
  equation; the exact derivative of the Riccati recursion for the time-varying one — or
  perturbation, one filter run at θ + δe_i per parameter, forward differences,
  δ = 1e-7·max(1, |θ_i|)), Gauss–Newton with the eq. 14 information.

With the model's Q, R (``innovation_covariance=riccati``; entries may be noise
parameters, whose ∂Q, ∂R enter ∂(ΓwQΓwᵀ), ∂R̄ = … + ∂R and the gain) the gradient is exact:
Σ νᵀR̄⁻¹∂ν − ½Σ νᵀR̄⁻¹∂R̄R̄⁻¹ν + ½Σ tr(R̄⁻¹∂R̄) (R̄ → Σ_k for the time-varying filter).
``innovation_covariance=estimated`` is the MMLE3 relaxation: the gain still comes from the
model's Q, R, but the weighting R̄ is eq. 13, R̄ = (1/N)Σν_kν_kᵀ (pooled over maneuvers with
α_j, over the fully measured samples), held fixed during the θ step (gradient eq. 12,
information eq. 14 without the ln|R̄| term) and re-estimated at every new θ. The reported
cost is then the concentrated likelihood J(θ, R̄(θ)); by the envelope theorem its
gradient is exactly eq. 12 when every measured sample is complete (with partially
measured samples R̄ is not the exact minimizer and eq. 12 is an approximation).
That cost depends on Q, R only through the gain, which (Q, R) → (cQ, cR) leaves unchanged
when the filter is steady or starts from P_0 = 0 (the initial state known or estimated):
only the ratio of Q to R is identifiable. A model whose noise parameters can represent that
common scale is therefore an InputError on ``noise`` before the fit
(:func:`scale_free_noise`): every entry of Q and R that is not a zero is linear in the
noise parameters without a constant term (e.g. ``"q"``, ``"2*q"``), none of those appears
in [matrices] and none has a prior — so θ_noise → cθ_noise is (cQ, cR). Other
parameterizations of a free scale (``"exp(lq)"``) are not detected; a proper P_0 with the
time-varying filter informs the scale only through its transient and is not refused.

Step with sensitivities (Gauss–Newton): θ ← θ − M⁻¹∇J with the information of eq. 14,
M_ij = Σ ∂_iνᵀR̄⁻¹∂_jν (+ ½Σ tr(R̄⁻¹∂_iR̄R̄⁻¹∂_jR̄) with innovation_covariance=riccati,
+ Θ⁻¹), halved while
the cost does not fall. CRB = sqrt(diag(M⁻¹)) at the answer.

``estimate_initial_state``: each maneuver's x_0 becomes n extra parameters (the filter
starts from it with P_0 = 0; a proper model P_0 adds ½(x_0−x̄_0)ᵀP_0⁻¹(x_0−x̄_0)); maneuver
j's x_0 sensitivities run on maneuver j only (∂x̄_0 = e_l).

Pass counting: ``filter`` += 1 per maneuver per filter pass (also trial points of the step
control, which need no sensitivities), ``sensitivity`` += 1 per parameter per maneuver.
One gradient costs (p + 1) passes per maneuver, p counting that maneuver's n initial-state
parameters when estimated. The information matrix is accumulated over time chunks so that
its memory stays bounded (CHUNK_DOUBLES) on long records; the stacked recursion counts
as p passes (the flops of p). ``evaluate(θ)`` takes the model's θ (x_0 at x̄_0 when
estimated, its passes still made) or the full vector [θ; x_0 per maneuver], and returns the
gradient of the same length.
"""
from __future__ import annotations

import numpy as np

from idbench.driver import Objective, ObjectiveError, Point
from idbench.errors import InputError
from idbench.method import Method, Option


def scale_free_noise(model):
    """The noise parameters whose common scale c (θ_noise → cθ_noise, giving cQ, cR) the
    model can represent, or () if it cannot: every entry of Q and of R is either the number
    0 or an expression linear in parameters with no constant term (affine form with
    c = 0), those parameters appear in no [matrices] entry and none has a prior. A number
    other than 0 in Q or R (an R or Q of numbers included) fixes the scale; with no
    process noise (Q of size 0) R alone is checked."""
    from idbench.expr import affine_form
    for key in ("Q", "R"):
        mat = model.noise.get(key)
        if mat is None:
            if np.any(getattr(model, key)):
                return ()
            continue
        if np.any(mat.constant) or any(
                (form := affine_form(ex)) is None or form[0] != 0.0 for _, _, ex in mat.entries):
            return ()
    names = set(model.noise_parameters)
    elsewhere = {name for mat in model.matrices.values() for _, _, ex in mat.entries
                 for name in ex.names}
    if not names or names & elsewhere or any(
            par.prior_std for par in model.parameters if par.name in names):
        return ()
    return model.noise_parameters


class FilterErrorObjective(Objective):
    """J_T at φ = [θ; x_0 per maneuver]: one filter pass (trial points), then p sensitivity
    passes for ∇J_T and the information M of eq. 14 (the Gauss–Newton curvature)."""
    curvature = "gauss-newton"
    curvature_label = "information matrix (paper eq. 14)"

    def __init__(self, problem, options):
        from idbench.filter_ml import Setup, settings
        st = settings(options)
        adjoint = (options.get("gradient") or ("sensitivity" if st.estimated else "adjoint")
                   ) == "adjoint"
        if adjoint and st.estimated:
            raise InputError("option", "gradient", "the adjoint gradient is for "
                             "innovation_covariance=riccati; use gradient=sensitivity")
        options = dict(options, sensitivity="analytic" if st.analytic else "perturbation",
                       gradient="adjoint" if adjoint else "sensitivity")
        super().__init__(problem, options)
        if adjoint:       # quasi-Newton on the adjoint gradient; eq. 14 judges the answer
            self.driver, self.curvature = "quasi-newton", "none"
            # the eq. 14 information where the sensitivities are analytic (noise parameters
            # included) or there are no noise parameters; else the driver's Hessian by
            # central differences of the adjoint gradient (and its label)
            self.has_hessian = st.analytic or not problem.model.noise_parameters
            if self.has_hessian:
                self.hessian_label = "information matrix (paper eq. 14)"
            self.initial_hessian = "differences"   # H_0 = the inverse information at the start
        self.setup = Setup(problem, st)
        model = problem.model
        if st.estimated and (st.steady or not np.any(self.setup.P0)):
            scaled = scale_free_noise(model)
            if scaled:
                raise InputError(model.source, "noise", "with innovation_covariance="
                                 "estimated only the ratio of Q to R is identifiable: every "
                                 f"entry of Q and R is free ({', '.join(scaled)}) and the "
                                 "estimated R̄ absorbs their common scale; fix one noise "
                                 "scale (a number in Q or R, or a prior) or use "
                                 "innovation_covariance=riccati")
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
        from idbench.filter_ml import FAILURES
        from idbench import filtering as flt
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
        from idbench.filter_ml import FAILURES, filter_pass
        if self.driver == "quasi-newton":
            return self.evaluate(x)
        try:
            nom = filter_pass(self.problem, self.setup, x)
        except FAILURES as exc:
            raise ObjectiveError(f"filter cannot be computed: {exc}") from None
        return Point(nom.phi, nom.cost, data=nom)

    def evaluate(self, x, curvature=True):
        from idbench.filter_ml import FAILURES, sensitivities
        if self.driver == "quasi-newton":
            return self.adjoint_point(np.asarray(x.x if isinstance(x, Point) else x, float))
        point = x if isinstance(x, Point) else self.trial(x)
        try:
            g, M = sensitivities(self.problem, self.setup, point.data, want_info=curvature)
        except FAILURES as exc:
            raise ObjectiveError(f"sensitivities cannot be computed: {exc}") from None
        return Point(point.x, point.cost, g, M, data=point.data)

    def adjoint_point(self, x):
        """J_T and its gradient by the adjoint of every maneuver's filter (module doc)."""
        from idbench.filter_ml import FAILURES
        from idbench.adjoint import KEYS, steady_cost_gradient, tv_cost_gradient
        pr, su, p = self.problem, self.setup, self.p
        theta = x[:p]
        try:
            system = pr.model.system(theta)
            J, g = pr.prior_term(theta)
            total, gx0 = None, []
            for man, alpha, x0 in zip(su.mans, su.alphas, su.x0s(x)):
                if su.st.steady:
                    Jj, G = steady_cost_gradient(system, man, x0, pr.workspace)
                else:
                    Jj, G = tv_cost_gradient(system, man, x0, su.P0, pr.workspace)
                pr.passes["filter"] += 1
                pr.passes["adjoint"] += 1
                J += alpha * Jj
                total = ({k: alpha * G[k] for k in KEYS} if total is None else
                         {k: total[k] + alpha * G[k] for k in KEYS})
                gx0.append(alpha * G["x0bar"])
                if su.x0_prior is not None:     # ½(x_0 − x̄_0)ᵀP_0⁻¹(x_0 − x̄_0)
                    d = x0 - su.x0bar
                    J += 0.5 * alpha * float(d @ su.x0_prior @ d)
                    gx0[-1] = gx0[-1] + alpha * su.x0_prior @ d
            g = g + pr.model.pull_back(theta, total)
        except FAILURES as exc:
            raise ObjectiveError(f"filter cannot be computed: {exc}") from None
        if su.st.x0_est:
            g = np.concatenate([g] + gx0)
        if not (np.isfinite(J) and np.all(np.isfinite(g))):
            raise ObjectiveError("cost or gradient not finite")
        return Point(x, float(J), g)

    def hessian(self, x):
        """The eq. 14 information at x (the sensitivity passes, once)."""
        from idbench.filter_ml import FAILURES, information
        try:
            return information(self.problem, self.setup, x)
        except FAILURES as exc:
            raise ObjectiveError(f"sensitivities cannot be computed: {exc}") from None

    def initial_states(self, point):
        return tuple(np.array(x, dtype=float) for x in self.setup.x0s(point.x))


class FilterErrorML(Method):
    name = "filter-error-ml"
    summary = ("filter-error maximum likelihood (paper §III): Kalman filter; adjoint gradient "
               "with quasi-Newton, or one sensitivity pass per parameter with Gauss–Newton")
    driver = "gauss-newton"
    options = {
        "steady_state": Option(bool, False, "steady-state filter (DARE) instead of the exact "
                               "time-varying filter from x̄0, P0"),
        "sensitivity": Option(str, "analytic", "analytic sensitivity filters (steady or "
                              "time varying, noise parameters included) or one perturbed "
                              "filter run per parameter (forward differences)",
                              ("analytic", "perturbation")),
        "innovation_covariance": Option(str, "riccati", "R̄ from the Riccati equation with the "
                                        "model's Q, R (exact gradient) or estimated by eq. 13 "
                                        "and held fixed in the θ step (MMLE3)",
                                        ("riccati", "estimated")),
        "estimate_initial_state": Option(bool, False, "each maneuver's x0 as n extra "
                                         "parameters"),
        "gradient": Option(str, None, "adjoint (reverse mode of the filter: all gradients "
                           "for about two filter passes; quasi-Newton) or sensitivity (the "
                           "paper's: one pass per parameter; Gauss–Newton); default adjoint, "
                           "sensitivity with innovation_covariance=estimated",
                           ("adjoint", "sensitivity")),
    }

    def objective(self, problem, options):
        return FilterErrorObjective(problem, options)
