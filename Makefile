# jacreg: `make run` registers a bundled sample, `make test` runs the test suite.
# Both create .venv on first use; only python3 (>= 3.10) is needed on the machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: help install run test lint bench samples clean

help:  ## list the targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-8s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install jacreg with its test extra

run: $(STAMP)  ## register the bundled 32x32 sample into out/example
	$(BIN)/jacreg run configs/example.yaml -o out/example --force

test: $(STAMP)  ## run the test suite
	$(BIN)/python -m pytest

lint: $(STAMP)  ## ruff over the package, tests and scripts
	$(BIN)/ruff check jacreg tests benchmarks samples

bench: $(STAMP)  ## quality and speed tables -> benchmarks/results.md
	$(BIN)/python benchmarks/bench.py

samples: $(STAMP)  ## regenerate samples/ (deterministic)
	$(BIN)/python samples/make_samples.py

clean:  ## remove the virtual environment and outputs
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache
