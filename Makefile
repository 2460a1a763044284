# Developer habits; each target uses the project's virtual environment (.venv).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup test test-unit test-fast lint format typecheck bench

setup:            ## everything the tests need (as root: Vulkan, Slurm; venv, editable install + dev)
	bash scripts/setup.sh --all

test:             ## the README's test command: lint, types, every tier
	bash scripts/test.sh

test-unit:        ## seconds, no Ray
	$(PY) -m pytest tests/unit -q

test-fast:        ## unit + integration (local Ray, 2 CPUs), no learning/cluster tests
	$(PY) -m pytest tests -q -m "not learning and not cluster"

lint:
	$(VENV)/bin/ruff check bidirpen_ray tests scripts
	$(VENV)/bin/ruff format --check bidirpen_ray tests scripts

format:
	$(VENV)/bin/ruff format bidirpen_ray tests scripts
	$(VENV)/bin/ruff check --fix bidirpen_ray tests scripts

typecheck:
	$(VENV)/bin/mypy

bench:            ## benchmarks; results go into docs/benchmarks.md by hand, with the command
	$(PY) scripts/bench_penalties.py
	$(PY) scripts/bench_penalty_overhead.py
	$(PY) scripts/bench_learner_connector.py
