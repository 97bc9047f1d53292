# Two commands on a fresh clone: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: run test test-loaded lint bench paper paper-quick campaign clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The real-time demo: heavy 9-DOF plant, FPBSMC + SMDO, BLDC servos, fault (c), 20 s at 1 kHz.
# Overrun policy skip: when the machine stalls, simulated time pauses with it instead of running
# the plant open loop in a catch-up burst (measured: 0.7 s outside the bound against 5.6 s on a
# stalling host); the skipped periods are counted in the summary. `hil run` defaults to catch_up.
run: $(STAMP)
	$(BIN)/hil run --scenario demo_realtime --overrun-policy skip --summary logs/demo-summary.json

paper-quick: $(STAMP)
	$(BIN)/hil paper --quick --out logs/paper-quick

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The suite on a machine with no idle CPU: one busy-loop process per CPU of the affinity set,
# started by the test session before the first test and stopped after the last, on a failure or
# Ctrl-C too (tests/conftest.py, --load-cpus). No test may fail here that passes on a quiet machine.
test-loaded: $(STAMP)
	$(BIN)/python -m pytest -q --load-cpus all

# What tests/test_lint.py checks, alone: ruff, the format, mypy.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy hil

paper: $(STAMP)
	$(BIN)/hil paper --out logs/paper

# The paper's IV-B2 comparison over 20 seeds, then inertia-mismatch, fault-size x delay and servo-speed
# sweeps (hil/campaigns/iv_b2_comparison.toml): 2640 runs on a Dask LocalCluster. Resumable.
campaign: $(STAMP)
	$(BIN)/hil campaign iv_b2_comparison --out logs/campaigns/iv_b2_comparison

bench: $(STAMP)
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
