"""smoothing-ml from ordinary starts with noise parameters (docs/methods.md §2, §7): its
default H_0 (``initial_hessian=auto``: the Hessian at the start when the model has noise
parameters, its diagonal where that is indefinite) reaches the maximum of the likelihood
that filter-error-ml's exact filter — an independent implementation — finds. From
H_0 = I these fits stopped short (a variance run towards 0, or max_iter)."""
import numpy as np
import pytest

from idbench.method import get_method
from idbench.problem import Problem
from test_em import DIAG, FREE, mimo_case


@pytest.mark.parametrize("structure,N,seed", [(DIAG, 1000, 3), (FREE, 1000, 6)])
def test_smoothing_ml_reaches_the_likelihood_maximum(structure, N, seed):
    model, data, truth = mimo_case(structure, N, seed)
    sml, fem = get_method("smoothing-ml"), get_method("filter-error-ml")
    res = sml.fit(Problem(model, data), sml.parse_options({}))
    ref = fem.fit(Problem(model, data), fem.parse_options(
        {"gradient": "adjoint", "steady_state": "false", "max_iter": "300"}))
    assert ref.converged, ref.message
    assert res.converged, res.message
    assert res.cost == pytest.approx(ref.cost, abs=1e-6)
    assert np.max(np.abs(res.estimates - ref.estimates) / ref.crb) < 1e-2
