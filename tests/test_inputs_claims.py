"""Unknown keys in a scenario's [bench] tables — a claim table of [bench.report] above
all — through ``idbench bench`` (docs/cli.md: exit 2, one line naming the file and the
field, nothing written): named at the key with the nearest known one ("did you mean …?",
idbench.model.did_you_mean), as the model file's are.
"""
from pathlib import Path

import pytest

from idbench.simulate import find_scenario
from test_hardening import bad

SCALAR = Path(find_scenario("scalar-doublet").path)
CLAIM2 = '"total_cpu_ratio smoothing-id/filter-error-ml (scalar example)",'


# -- unknown keys in the [bench] tables of a scenario ----------------------------------------

BENCH_CASES = [
    # (text replaced, replacement, field named, part of the message)
    (CLAIM2, CLAIM2[:-1].join(["{ claim = ", ", ratoi = 0.5 },"]),
     "bench.report.claims[2].ratoi", "unknown key (known: claim, variants)"),
    (CLAIM2, CLAIM2[:-1].join(["{ claim = ", ', varients = ["wrong-q"] },']),
     "bench.report.claims[2].varients", "did you mean 'variants'?"),
    (CLAIM2, '{ variants = ["wrong-q"] },', "bench.report.claims[2].claim", "missing"),
    ('parameter = "a"', 'paramter = "a"', "bench.report.fig2.paramter",
     "did you mean 'parameter'?"),
    ('fig1 = "Fig. 1', 'fig3 = "Fig. 1', "bench.report.titles.fig3", "did you mean 'fig"),
    ("title = ", "titel = ", "bench.report.titel", "did you mean 'title'?"),
    ("seeds = 500", "seed = 500", "bench.seed", "did you mean 'seeds'?"),
    ("[bench.options.augmented-smoother]", "[bench.options.augmented-smother]",
     "bench.options.augmented-smother", "did you mean 'augmented-smoother'?"),
]


def _tail(table, line):
    return lambda text: text + f"\n[{table}]\n{line}\n"


APPENDED = [
    (_tail("bench.report.estimates", "digts = 2"), "bench.report.estimates.digts",
     "did you mean 'digits'?"),
    (_tail("bench.report.modes", 'colum = "smoothing"'), "bench.report.modes.colum",
     "did you mean 'column'?"),
    (_tail("variants.correct-q.bench", "seeds = 3"), "variants.correct-q.bench.seeds",
     "known: methods, options"),
]


def _scenario(tmp_path, text):
    path = tmp_path / "scalar-typo.toml"
    path.write_text(text.replace('name = "scalar-doublet"', 'name = "scalar-typo"'))
    return path


@pytest.mark.parametrize("old, new, field, hint", BENCH_CASES, ids=[c[2] for c in BENCH_CASES])
def test_unknown_bench_key_is_named_with_a_suggestion(capsys, tmp_path, old, new, field, hint):
    text = SCALAR.read_text()
    assert text.count(old) == 1, old
    path = _scenario(tmp_path, text.replace(old, new))
    out = tmp_path / "out"
    line = bad(capsys, ["bench", path, "--seeds", "2", "--quick", "--output", out], field,
               watch=[out], source=path)
    assert hint in line, line


@pytest.mark.parametrize("edit, field, hint", APPENDED, ids=[c[1] for c in APPENDED])
def test_unknown_key_of_an_added_bench_table(capsys, tmp_path, edit, field, hint):
    path = _scenario(tmp_path, edit(SCALAR.read_text()))
    out = tmp_path / "out"
    line = bad(capsys, ["bench", path, "--seeds", "2", "--quick", "--output", out], field,
               watch=[out], source=path)
    assert hint in line, line
