# Two commands for a fresh machine: `make demo` and `make test`. Both set up .venv when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= demo-output

.PHONY: setup demo test test-ci lint typecheck bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/cvtstream run pipelines/demo.yaml

# Everything a change can break; the tests marked `ci` repeat what it checks with more seeds
# or check a slow, narrow path (ONNX export, training patience, the validation runtimes), and
# are what .ci/run adds (make test-ci).
test: setup
	$(PY) -m pytest -q -n 2 --dist worksteal -m "not ci"

test-ci: setup
	$(PY) -m pytest -q -n 2 --dist worksteal -m ci

lint: setup
	$(VENV)/bin/ruff check cvtstream tests benchmarks
	$(VENV)/bin/ruff format --check cvtstream tests benchmarks

typecheck: setup
	$(VENV)/bin/mypy

bench: setup
	$(PY) benchmarks/bench_ingest.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .mypy_cache .ruff_cache
