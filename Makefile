# The two commands of the README: `make demo` and `make test`. Both create/refresh .venv first.
PY := .venv/bin/python
PYTEST_ARGS ?=

.PHONY: env test demo bench clean

env:
	@bash scripts/setup_env.sh

test: env
	$(PY) -m ruff check .
	$(PY) -m pytest -q $(PYTEST_ARGS)

demo: env
	$(PY) scripts/demo.py

bench: env
	$(PY) scripts/bench_conditioning.py

clean:
	rm -rf demo_out .pytest_cache
