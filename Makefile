# The commands of the README: `make demo`, `make test` (and its inner loop `make test-fast`). All create/refresh
# .venv first.
PY := .venv/bin/python
PYTEST_ARGS ?=
# pytest-xdist: one worker more than the cores (at most 4): a worker waiting on a child process, a timeout or
# the disk leaves its core to the others (2 cores: 608 s with 3 workers against 697 s with 2, docs/measurements/
# tests.md); tests sharing a module's fixture stay on one worker (tests/conftest.py). JOBS=0 runs in one
# process (pdb, -x); e.g. make test PYTEST_ARGS=--durations=25
JOBS ?= $(shell echo $$(( $$(nproc 2>/dev/null || echo 1) + 1 )))
XDIST := -n $(JOBS) --maxprocesses 4 --dist loadgroup
FAST := -m "not realdata and not multiprocess and not slow"

.PHONY: env test test-fast demo bench clean

env:
	@bash scripts/setup_env.sh

test: env
	$(PY) -m ruff check .
	$(PY) -m pytest -q $(XDIST) $(PYTEST_ARGS)

test-fast: env
	$(PY) -m ruff check .
	$(PY) -m pytest -q $(XDIST) $(FAST) $(PYTEST_ARGS)

demo: env
	$(PY) scripts/demo.py

bench: env
	$(PY) scripts/bench_conditioning.py

clean:
	rm -rf demo_out .pytest_cache
