# fusion_jax: every target sets up .venv first (a fresh machine needs only python3 >= 3.11).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SEQ ?=
TUM_ROOT ?= data/tum
FRAMES ?=
# RAY=auto (this machine's Ray cluster, else a new local one) or a cluster's address: each SEQ a Ray task.
RAY ?=
ARGS ?=

.PHONY: install test bench eval train reconstruct readme lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest tests -n 2 $(ARGS)

bench: $(STAMP)
	$(BIN)/python -m eval.bench $(ARGS)

eval: $(STAMP)
	$(BIN)/python -m eval $(if $(SEQ),--seq $(SEQ)) --tum-root '$(TUM_ROOT)' $(if $(FRAMES),--frames $(FRAMES)) $(if $(RAY),--ray $(RAY)) $(ARGS)

train: $(STAMP)
	$(BIN)/python -m train $(ARGS)

# The README's results section, regenerated from results/*.json (written by eval, bench, model_card).
readme: $(STAMP)
	$(BIN)/python -m eval.readme

reconstruct: $(STAMP)
	$(BIN)/fusion-jax reconstruct $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check fusion_jax train eval tests

clean:
	rm -rf $(VENV) results/*/ .pytest_cache
