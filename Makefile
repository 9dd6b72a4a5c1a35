# The two commands of the README. Each does all set-up first (idempotent).
SHELL := /bin/bash
PY := .venv/bin/python
export PYTHONUNBUFFERED := 1

.PHONY: setup demo test test-fast bench
setup:
	bash scripts/setup.sh

# Main job on the built-in scene: datagen renders it, relight harmonizes it,
# nerfcast reconstructs it, eval prints the table.
demo: setup
	$(PY) -m launch.demo --out runs/demo

# The whole suite on 2 cores (CI runs exactly this through .ci/run).
test: setup
	$(PY) -m pytest -n 2 --dist loadgroup -q -m "not serial" tests
	$(PY) -m pytest -q -m serial tests

test-fast: setup
	$(PY) -m pytest -n 2 --dist loadgroup -q -m "not slow" tests

bench: setup
	for b in bench/*.py; do $(PY) $$b || exit 1; done
