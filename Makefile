# jacreg: `make run` registers a bundled sample, `make test` runs the test suite.
# Both create .venv on first use; only python3 (>= 3.10) is needed on the machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# A .venv whose python no longer runs, or is older than 3.10 (made by another Python), is stale:
# it is rebuilt rather than used (it is make's own folder, so removing it loses nothing).
VENV_STALE := $(shell [ -e $(BIN)/python ] && ! $(BIN)/python -c \
	'import sys; raise SystemExit(sys.version_info < (3, 10))' >/dev/null 2>&1 && echo stale)

.PHONY: help install run test test-fast lint bench samples clean FORCE

help:  ## list the targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-8s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml $(if $(VENV_STALE),FORCE)
	@if [ -n "$(VENV_STALE)" ]; then \
		echo "make: $(VENV) was made by an unsupported or missing Python; rebuilding it"; \
		rm -rf $(VENV); fi
	@$(PYTHON) -c 'import sys; raise SystemExit(sys.version_info < (3, 10))' || \
		{ echo "make: $(PYTHON) is $$($(PYTHON) -V 2>&1); jacreg needs Python 3.10 or newer" \
		"(make PYTHON=python3.11 ...)"; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install jacreg with its test extra

run: $(STAMP)  ## register the bundled 32x32 sample into out/example
	$(BIN)/jacreg run configs/example.yaml -o out/example --force

test: $(STAMP)  ## run the whole test suite
	$(BIN)/python -m pytest

test-fast: $(STAMP)  ## the suite without the slow tests (under a minute)
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)  ## ruff over the package, tests and scripts; the core's import contract
	$(BIN)/ruff check jacreg tests benchmarks samples docs
	$(BIN)/lint-imports

bench: $(STAMP)  ## quality and speed tables -> benchmarks/results.md
	$(BIN)/python benchmarks/bench.py

samples: $(STAMP)  ## regenerate samples/ (deterministic)
	$(BIN)/python samples/make_samples.py

clean:  ## remove the virtual environment and outputs
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache
FORCE:
