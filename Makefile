# The README's commands. Each target creates .venv when it is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: test bench report lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test,peers,dask,jax]"
	$(BIN)/python -m idbench.warmup --jobs 2
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

BENCH ?= scalar-doublet scalar-multi bo105-3211 consistency scaling perf
NOISE_BENCH ?= scalar-noise   # q and r unknown: results/noise/ (its own report)

bench: $(STAMP)
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
	  $(BIN)/idbench bench $(BENCH) --jobs 2 --output results
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
	  $(BIN)/idbench bench $(NOISE_BENCH) --jobs 2 --output results/noise

report: $(STAMP)
	$(BIN)/idbench report results

lint: $(STAMP)
	$(BIN)/ruff check idbench tests tools

clean:
	rm -rf $(VENV) .pytest_cache
