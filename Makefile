# corevla: `make demo` and `make test` each install what is missing, then run.
SHELL := /bin/bash
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1
# pytest-xdist workers (one process per core, at most 4; whole files go to one worker so that a
# module's simulator fixture is built once). TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= $(shell n=$$(nproc); echo $$(( n < 4 ? n : 4 )))
PYTEST := $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

.PHONY: setup demo test test-slow bench lerobot-env clean

setup:
	@bash tools/setup.sh

demo: setup
	$(PY) -m corevla.cli demo --out out/demo

test: setup lerobot-env
	$(PYTEST)

test-slow: setup
	$(PYTEST) -m slow

bench: setup
	$(PY) benchmarks/bench_env.py

lerobot-env:
	@bash tools/lerobot_env.sh

clean:
	rm -rf out .pytest_cache
