"""Exact maximum likelihood from one smoothing pass (docs/methods.md §7).

The paper's J* is the joint MAP of the states and θ; its minimizer is not consistent. The
exact negative log-likelihood of the measurements adds the log-determinant of the
smoother's own information matrix AᵀA, which the backward information filter factors:

    NLL(θ) = J*(θ) + ½ ln|AᵀA| − ½ ln|P_0⁻¹| + ½(N−1) ln|Q| + ½ Σ_{k∈M} ln|R_s(k)|
             + ½ (number of scalar measurements) ln 2π,
    ln|AᵀA| = Σ_{k=1}^{N−1} ln|C_k| + ln|S_{0|0} + P_0⁻¹|,   C_k = Q⁻¹ + ΓwᵀS_{k|k}Γw,

per maneuver (a diffuse P_0 gives the diffuse likelihood), J_T = ½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) +
Σ_j α_j NLL_j, reported without the constant ½ m ln 2π (as filter-error-ml reports it).
Its gradient for all parameters: J*'s envelope gradient (paper eq. 7) plus the adjoint
of the backward Riccati recursion of S_{k|k} and its pivots (one reverse sweep over n×n
matrices; in steady state one adjoint Lyapunov equation), pulled back to θ
through the same matrix derivatives (idbench.likelihood). Noise covariances may hold
parameters (Q, R entries as expressions): their ∂/∂Q, ∂/∂R terms are exact too.

Driver: the shared quasi-Newton (rank-two update, as smoothing-id) from H_0 = the inverse
Gauss–Newton matrix of J* (tangent pass) with the noise parameters' columns by differences
(``initial_hessian=auto``: the eq. 14 information instead where the model has noise
parameters; :meth:`LikelihoodObjective.hessian_guess`); the curvature that
judges the answer and gives the CRB: the eq. 14 information of the same likelihood from the
exact filter's analytic sensitivities (``crb=information``, the default; p sensitivity
passes per maneuver, counted as ``sensitivity_hessian``, noise parameters included; where
P_0 is neither proper nor known, the Hessian instead), the Hessian of the
NLL by central differences of this exact gradient (``crb=hessian``, 2p passes per maneuver,
counted as ``smoother_hessian``), or the BFGS matrix (``crb=bfgs``, approximate).
Passes: ``smoother`` += 1 per maneuver per evaluation (the log-determinant sweep rides
on the same backward recursion and is not a pass through the data: it does not read z).
"""
import numpy as np

from idbench.driver import Objective, ObjectiveError, Point
from idbench.method import Method, Option


class LikelihoodObjective(Objective):
    """J_T(θ) = prior + Σ_j α_j NLL_j(θ) and its exact gradient; x̂_0 kept with the point."""

    def __init__(self, problem, options):
        super().__init__(problem, options)
        self.steady = options["steady_state"]
        h0 = options.get("initial_hessian", "auto")
        if h0 == "auto":        # the information where noise parameters need it (below)
            h0 = ("information" if problem.model.noise_parameters
                  and self._has_information(problem) else "tangent")
        if h0 == "information" and not self._has_information(problem):
            from idbench.errors import InputError
            raise InputError("option", "initial_hessian", "information needs the exact "
                             "filter, which a diffuse P0 does not allow (use tangent)")
        self.guess = h0 if h0 in ("information", "tangent") else None
        # the driver's "tangent" path asks hessian_guess() for the curvature, whichever
        self.initial_hessian = "tangent" if self.guess else h0
        self._filter_setup = None     # built on the first hessian(): evaluate() needs none
        if options.get("crb", "information") == "information" and self._has_information(problem):
            self.has_hessian = True
            self.hessian_label = ("information matrix (paper eq. 14) of the exact likelihood, "
                                  "from the time-varying filter's sensitivities")
        # ½ Σ_j α_j m_j ln 2π (m_j scalar measurements) is left out of the reported cost, as
        # filter-error-ml and statsmodels-ml leave it out: all three report the same J
        self.constant = 0.5 * np.log(2 * np.pi) * sum(
            a * float(np.count_nonzero(man.mask))
            for man, a in zip(problem.dataset.maneuvers, problem.dataset.weights))

    def evaluate(self, x, curvature=True):
        from idbench.likelihood import dataset_nll
        x = np.asarray(x.x if isinstance(x, Point) else x, dtype=float)
        pr = self.problem
        J, g = pr.prior_term(x)
        x0s = []
        try:
            nll, grad = dataset_nll(pr.model, x, pr.dataset, pr.x0bar, pr.P0inv, pr.x0_known,
                                    self.steady, keep=x0s, workspace=pr.workspace)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            raise ObjectiveError(f"likelihood cannot be computed: {exc}") from None
        pr.passes["smoother"] += len(pr.dataset.maneuvers)
        J += nll - self.constant
        if not np.isfinite(J) or not np.all(np.isfinite(grad)):
            raise ObjectiveError("likelihood not finite")
        return Point(x, float(J), g + grad, data=tuple(x0s))

    trial = evaluate

    @staticmethod
    def _has_information(problem):
        """Whether the exact time-varying Kalman filter of the same likelihood
        (idbench.filter_ml, analytic sensitivities, noise parameters included) can give the
        information: not with a P_0 that is neither proper nor known (the filter needs one);
        the CRB is then the Hessian by differences."""
        from idbench.linalg import positive_definite
        return problem.x0_known or (problem.P0inv is not None
                                    and positive_definite(problem.P0inv))

    def hessian(self, x):
        """The eq. 14 information of the exact likelihood at x (``crb=information``):
        Σ_k ∂νᵀΣ_k⁻¹∂ν + ½ tr(Σ_k⁻¹∂Σ_kΣ_k⁻¹∂Σ_k) from one filter pass and the stacked
        time-varying sensitivity filters (docs/methods.md §3) — what filter-error-ml reports
        for the same likelihood — plus the prior's weights."""
        from idbench.filter_ml import FAILURES, Setup, information, settings
        if self._filter_setup is None:
            self._filter_setup = Setup(self.problem, settings(
                {"steady_state": False, "sensitivity": "analytic"}))
        try:
            return information(self.problem, self._filter_setup, x)
        except FAILURES as exc:
            raise ObjectiveError(f"sensitivities cannot be computed: {exc}") from None

    def hessian_guess(self, x):
        """H_0's curvature (docs/methods.md §7). ``initial_hessian=information`` (auto's
        choice with noise parameters and a proper or known P_0): the eq. 14 information of
        the same likelihood (:meth:`hessian`; BO-105 with its 11 noise variances: 33–35
        iterations where tangent takes 81–84). ``tangent`` (auto's choice otherwise): the
        Gauss–Newton matrix of the NLL's data term J* from the tangent pass (§9) — the
        log-determinant's curvature is left to the rank-two updates — with the rows and
        columns of the noise parameters, in which J* has no minimum, from central
        differences of the exact gradient (2 passes per maneuver and noise parameter)."""
        from idbench.methods.smoothing_id import gauss_newton_matrix
        from idbench.optimize import hessian_columns
        x = np.asarray(x, dtype=float)
        if self.guess == "information":
            return self.hessian(x)
        pr = self.problem
        noise = np.isin(pr.model.names, pr.model.noise_parameters)
        H = gauss_newton_matrix(pr, x, self.steady).copy()
        if noise.any():
            cols = hessian_columns(lambda t: self.evaluate(t).gradient, x,
                                   np.flatnonzero(noise))
            H[:, noise] = cols
            H[noise, :] = cols.T
        return 0.5 * (H + H.T)

    def initial_states(self, point):
        return point.data


class SmoothingML(Method):
    name = "smoothing-ml"
    summary = ("exact maximum likelihood from one smoothing pass: J* + the log-determinant "
               "of the smoother's information; all gradients from one pass; noise parameters")
    driver = "quasi-newton"
    options = {
        "steady_state": Option(bool, False, "freeze the smoother's gains once the backward "
                               "Riccati recursion has converged (exact to 1e-13)"),
        "crb": Option(str, "information", "Cramér–Rao bound (and the curvature that judges "
                      "the answer) from the eq. 14 information of the same likelihood (the "
                      "exact filter's analytic sensitivities, noise parameters included; the "
                      "Hessian where P0 is diffuse), from the Hessian of the NLL by "
                      "central differences of the exact gradient (2p passes), or from the "
                      "final BFGS matrix (approximate)", ("information", "hessian", "bfgs")),
        "initial_hessian": Option(str, "auto", "H_0 of the rank-two update: the identity, "
                                  "the inverse Hessian by central differences at the start "
                                  "(2p passes), or tangent: the Gauss–Newton matrix of J* "
                                  "(tangent pass), the noise parameters' columns by "
                                  "differences, or information: the eq. 14 information of "
                                  "the same likelihood; auto (default): information with "
                                  "noise parameters (and a P0 not diffuse), else tangent",
                                  ("auto", "identity", "differences", "tangent",
                                   "information")),
    }

    def objective(self, problem, options):
        return LikelihoodObjective(problem, options)
