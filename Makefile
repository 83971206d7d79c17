# graphcal: every target does its own set-up from nothing (venv, system library, install).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo docs test bench bench-matrix clean

$(STAMP): pyproject.toml
	@bash scripts/install_system_deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/graphcal demo --out demo_out --force

# The README's pictures: the demo's residuals.png and cross_section.png, copied under docs/.
docs: demo
	mkdir -p docs
	cp demo_out/calibration/residuals.png demo_out/calibration/cross_section.png docs/

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python scripts/bench.py
	$(BIN)/python scripts/bench_matrix.py
	$(BIN)/python scripts/bench_scale.py
	$(BIN)/python scripts/bench_spinning.py

bench-matrix: $(STAMP)
	$(BIN)/python scripts/bench_matrix.py

clean:
	rm -rf $(VENV) demo_out bench/out
