# Two set-up commands that work on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN := torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: install demo test test-unit test-integration test-all lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first, pinned: on these machines that takes the CPU wheel; unpinned it pulls a CUDA build.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e ".[sim,train,orca,plot,distributed,ros2,dev]"
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/mardpg demo

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Test tiers (tests/conftest.py): unit, integration (subprocesses, UDP, wall clock), slow.
# The pinned simulator digests depend on numpy's SIMD math kernels: every machine runs the
# tests on the AVX2 (X86_V3) kernels, whatever wider ones its CPU has.
export NPY_DISABLE_CPU_FEATURES := X86_V4 AVX512_ICL AVX512_SPR
test: install lint
	$(BIN)/python -m pytest -n 2 --durations=15 -m "(unit or integration) and not slow" tests

test-unit: install
	$(BIN)/python -m pytest -n 2 -m "unit and not slow" tests

test-integration: install
	$(BIN)/python -m pytest -n 2 -m "integration and not slow" tests

test-all: install
	$(BIN)/python -m pytest -n 2 -m "" tests

bench: install
	$(BIN)/mardpg bench sim --json out/bench_sim.json

clean:
	rm -rf $(VENV) build *.egg-info
