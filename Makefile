# Two entry points on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
export MPLBACKEND := Agg

.PHONY: demo test lint install clean bench sample-logs

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Re-install when the project's metadata or the pinned versions change.
$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

DEMO_LOG := sample_logs/arm4.mcap
demo: $(STAMP)
	$(BIN)/deflect run configs/arm4_imu_ee.toml $(DEMO_LOG) -o demo_out/run --force
	$(BIN)/deflect compare configs/arm4_imu_ee.toml $(DEMO_LOG) -o demo_out/compare --force
	@echo
	@echo "report: $(CURDIR)/demo_out/run (estimate.csv, summary.json, plots/)"
	@echo "        $(CURDIR)/demo_out/compare (metrics.csv, plots/)"

# The sample recordings, deterministic: the same 40 s of the sample arm in three formats.
SIM := $(BIN)/deflect simulate configs/arm4_imu_ee.toml --seed 7 --force
sample-logs: $(STAMP)
	$(SIM) -o sample_logs/arm4.bag
	$(SIM) -o sample_logs/arm4.mcap
	$(SIM) -o sample_logs/arm4_ros2

lint: $(STAMP)
	$(BIN)/ruff check deflect_cli tests benchmarks
	$(BIN)/mypy

# both cores: the suite's slow tests are whole simulations and filter runs
test: $(STAMP) lint
	$(BIN)/pytest -n 2

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_filter.py
	$(BIN)/python benchmarks/bench_reader.py
	$(BIN)/python benchmarks/bench_calibrate.py
	$(BIN)/python benchmarks/bench_run.py

clean:
	rm -rf $(VENV) .numba_cache demo_out
