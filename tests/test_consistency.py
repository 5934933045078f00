"""The direction of the consistency study (docs/methods.md §7), small: on the scalar model
with a random ±1 input, smoothing-ml's bias stays within 3 CRB as N grows while the paper's
J* estimator (smoothing-id) moves away from the truth in CRB units.

The truth is the simulation's; the yardstick is the exact likelihood's CRB; seeds fixed.
"""
import numpy as np

from idbench import consistency


def bias_over_crb(study):
    summary = consistency.summarize(consistency.run(study))
    col = consistency.SUMMARY_COLUMNS.index("bias_over_crb")
    return {(s[0], s[1], s[2]): s[col] for s in summary}


def test_smoothing_ml_stays_within_three_crb_while_smoothing_id_drifts(monkeypatch):
    monkeypatch.setattr(consistency, "METHODS", ("smoothing-id", "smoothing-ml"))
    b = bias_over_crb({1000: 4, 200000: 4})
    for N in (1000, 200000):
        for p in ("a", "h"):
            assert abs(b[("smoothing-ml", N, p)]) < 3.0, (N, p, b)
    # J*'s bias in h: positive and several CRB at the long record, larger than at N = 1000
    assert b[("smoothing-id", 200000, "h")] > 3.0, b
    assert b[("smoothing-id", 200000, "h")] > b[("smoothing-id", 1000, "h")] + 2.0, b
    assert np.isfinite(list(b.values())).all()
