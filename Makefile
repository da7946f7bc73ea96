# hil-bench: the two commands a user starts with (README.md), and a few more.
#   make run    set up (system packages, .venv) and run the main job
#   make test   set up and run the whole test suite (what CI runs)
PY := .venv/bin/python
RUN_DIR ?= runs/latest
FUZZ_SECONDS ?= 10

.PHONY: setup run test lint reproduce robustness faults bench clean
setup:
	@bash scripts/bootstrap.sh
	@$(MAKE) -s -C firmware host

# The main job: paper-delay2 with mpc+tdc, real time, against the virtual MCU, 10 s.
run: setup
	$(PY) -m hil_bench run --scenario paper-delay2 --duration 10 --out $(RUN_DIR) --force

test: setup
	.venv/bin/ruff check .
	bash scripts/check-c-format.sh
	$(PY) -m pytest -q
	$(MAKE) -s -C firmware fuzz FUZZ_SECONDS=$(FUZZ_SECONDS)

lint: setup
	.venv/bin/ruff check .
	bash scripts/check-c-format.sh
	.venv/bin/ruff format --check hil_bench tests scripts

reproduce: setup
	QT_QPA_PLATFORM=offscreen $(PY) -m hil_bench reproduce --out docs/figures

# The robustness map: Dask sweeps of 2 x 28,800 SIL runs in lanes (today's estimator and issue
# 22's, 80 seeds a cell; about 60 s on 2 cores), then docs/robustness.md and its figures.
# Results are kept in runs/robustness (resumed).
robustness: setup
	rm -rf runs/robustness
	QT_QPA_PLATFORM=offscreen $(PY) scripts/robustness.py

# The fault table: every plant fault kind under the paper's controller, fixed cases and
# threshold sweeps in 10 s and 30 s runs, with the defaults and with issue 22's estimator and
# lower layer (Dask sweeps of ~3,400 SIL runs, about 90 s
# on 2 cores), then docs/faults.md and its figure. Results are kept in runs/faults (resumed).
faults: setup
	rm -rf runs/faults
	QT_QPA_PLATFORM=offscreen $(PY) scripts/fault_table.py

bench: setup
	$(PY) -m hil_bench bench --out runs/bench

clean:
	$(MAKE) -C firmware clean
	rm -rf runs .pytest_cache
