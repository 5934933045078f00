"""The kernel warm-up of `make venv` (idbench/warmup.py): what it fits and how it splits."""
from idbench.method import registry
from idbench.warmup import EXACT_FILTER, SMOOTHING, split, workloads


def test_warmup_fits_every_shipped_method_and_every_bench_entry():
    todo = workloads()
    methods = {label.split("/", 1)[0] for _, _, label, _ in todo}
    shipped = {m for m, entry in registry().items() if entry.cls is not None}
    assert shipped <= methods
    assert ("bo105-3211", "noise-estimated", "smoothing-ml", ()) in todo
    assert ("bo105-3211", "x0-fixed", "smoothing-id/newton", ()) in todo
    assert not any(s == "bo105-3211" and label == "statsmodels-ml" for s, _, label, _ in todo)


def test_split_keeps_the_smoother_family_apart_and_loses_nothing():
    todo = workloads()
    for parts in (1, 2, 3, 4):
        bins = split(todo, parts)
        assert len(bins) == parts
        assert sorted(w for b in bins for w in b) == sorted(todo)
    smooth, other = split(todo, 2)
    assert smooth and other
    assert all(w[2].split("/", 1)[0] in SMOOTHING for w in smooth)
    assert not any(w[2].split("/", 1)[0] in SMOOTHING for w in other)
    assert other[0] == EXACT_FILTER       # the exact filter's kernels first (smoothing-ml's CRB)
