# One-command set-up and checks. `make install` makes .venv with everything; `make test` runs the suite.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# Tests run in parallel, one worker per core of a 2-core CI machine, spread one by one; tests
# that share a module fixture stay on one worker (tests/conftest.py groups them).
WORKERS ?= 2

.PHONY: install test test-fast lint format smoke clean

install:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	@# Offscreen rendering for --video on a machine with no display (Debian/Ubuntu; skipped elsewhere).
	@if command -v apt-get >/dev/null 2>&1 && ! ldconfig -p | grep -q libOSMesa; then \
	  (apt-get update -qq && apt-get install -y -qq libosmesa6 >/dev/null) || echo "note: could not install libosmesa6 (needed only for --video on CPU)"; fi

test:
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup

test-fast:
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup -m "not slow"

lint:
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format:
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

smoke:
	$(BIN)/python run.py --env inverted_pendulum --preset smoke

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache
