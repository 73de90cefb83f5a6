# The two commands for a fresh machine: `make demo` (install everything, run the main job) and
# `make test` (install everything, run the tests).
VENV ?= .venv
export MUJOCO_GL ?= egl

.PHONY: setup demo test bench docs

setup:
	bash scripts/setup.sh

demo: setup
	$(VENV)/bin/rocoda demo

test: setup
	$(VENV)/bin/ruff check .
	ROCODA_REQUIRE_ROBOSUITE=1 ROCODA_REQUIRE_RAY=1 ROCODA_REQUIRE_NATIVE=1 $(VENV)/bin/python -m pytest -q

bench: setup
	$(VENV)/bin/python benchmarks/sim_speed.py --quick
	$(VENV)/bin/python benchmarks/expert_success.py --quick

docs: setup
	$(VENV)/bin/python scripts/make_task_pictures.py
