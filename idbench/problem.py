"""A model and a dataset, as every method sees them; counts passes through the data."""
from __future__ import annotations

from collections import Counter

import numpy as np

from .errors import InputError
from .linalg import spd_inverse
from .smoother import Workspace


class Problem:
    """θ-independent pieces shared by the methods: x̄_0, P_0⁻¹, the θ prior, the weights.

    ``passes`` counts passes through the data by kind; methods increment it, the harness
    reads it. ``workspace`` lends record-length arrays to the smoothing passes of this
    problem (:class:`idbench.smoother.Workspace`).
    """

    def __init__(self, model, dataset):
        self.model = model
        self.dataset = dataset
        self.x0bar = model.x0
        self.x0_known = model.P0 is not None and not np.any(model.P0)
        self.P0inv = (None if model.P0 is None or self.x0_known else
                      spd_inverse(model.P0))
        self.prior_mean, self.prior_weight = model.prior()
        self.passes = Counter()
        self.workspace = Workspace()
        self._check_enough_data()

    def _check_enough_data(self):
        """Ill-posed inputs are said, not fitted: no measurement at all, or no more scalar
        measurements than unknowns (θ, plus each maneuver's x_0 unless it is known)."""
        mans = self.dataset.maneuvers
        where = ", ".join(m.name for m in mans)
        measured = sum(int(np.count_nonzero(m.mask)) for m in mans)
        if measured == 0:
            raise InputError(where, "outputs", "no measurement at all (every output cell is "
                             "missing)")
        unknowns = self.model.p + (0 if self.x0_known else self.model.n * len(mans))
        if measured <= unknowns:
            raise InputError(where, "rows", f"{measured} scalar measurements for {unknowns} "
                             f"unknowns ({self.model.p} parameters"
                             + ("" if self.x0_known else " and the initial states")
                             + "): too few to identify them")

    def prior_term(self, theta):
        """½(θ−θ_0)ᵀΘ⁻¹(θ−θ_0) and its gradient (Θ diagonal, 0 weight without prior)."""
        d = theta - self.prior_mean
        return 0.5 * float(np.sum(self.prior_weight * d * d)), self.prior_weight * d

    def bounds(self):
        lo = np.array([p.lower for p in self.model.parameters])
        hi = np.array([p.upper for p in self.model.parameters])
        return lo, hi

    def max_step(self, theta, direction):
        """Largest α with θ + α d inside [lower, upper] (∞ without bounds)."""
        from .optimize import max_step
        return max_step(theta, direction, *self.bounds())
