# Two commands do all set-up on a fresh machine:
#   make reproduce   the main job (creates .venv, installs, runs)
#   make test        lint + the test suite but its slow and compile tests (creates .venv, ...)
# CI (.ci/run) runs `make test`, then `make test-slow` (the end-to-end tests marked slow and the
# tests that torch.compile graphs, marked compile: minutes with an empty compile cache) and
# `make docs` (the site, --strict). `make ci` runs all three.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
OUT ?= results/reproduce
ARGS ?=

.PHONY: venv reproduce test test-slow ci lint bench mutation docs docs-results clean

$(VENV)/.installed: pyproject.toml requirements/constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c requirements/constraints.txt torch==2.13.0
	$(PIP) install --quiet -c requirements/constraints.txt -e ".[dev]"
	touch $@

venv: $(VENV)/.installed

reproduce: venv
	$(VENV)/bin/physafe reproduce --out $(OUT) $(ARGS)

lint: venv
	$(VENV)/bin/ruff check physafe tests bench

test: lint
	$(PY) -m pytest -q -n 2 -m "not slow and not compile" $(ARGS)

test-slow: venv
	$(PY) -m pytest -q -n 2 -m "slow or compile" $(ARGS)

ci: test test-slow docs

# Mutation testing (mutmut; not part of `make test`: ~1 s of CPU per mutant, ~1,500 mutants).
# The files it mutates and the tests it runs are in pyproject.toml [tool.mutmut]; MUTATE
# picks mutants by name, e.g. make mutation MUTATE='physafe.safety*'.
MUTATE ?= physafe.dynamics* physafe.safety* physafe.ppo* physafe.evaluation.metrics* \
	physafe.shield*
mutation: venv
	OMP_NUM_THREADS=1 nice -n 10 $(VENV)/bin/mutmut run $(MUTATE)
	$(VENV)/bin/mutmut results

# The documentation site: docs/ + mkdocs.yml -> site/ (the API reference is generated from the
# docstrings by mkdocstrings). --strict turns every warning (a broken link, a missing object)
# into an error.
docs: venv
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

# After `make reproduce`: copy its summary files (summary.csv, table.md, figures) into
# docs/results/reproduce/ and its profile table into README.md, for the results page.
docs-results: venv
	$(PY) docs/results/publish.py --from $(OUT) --to docs/results/reproduce --readme

bench: venv
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache mutants site
