# magheading developer commands. Everything runs inside .venv, created on demand.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv demo test test-slow lint bench faults realdata numbers clean clean-jit

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[all,dev]"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m magheading.demo --out demo_output

# the default suite over TEST_WORKERS processes (pytest-xdist; one module per worker, so a module's
# fixtures are built once); TEST_WORKERS=0 runs it in this process
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

faults: $(STAMP)
	$(BIN)/python -m pytest -m faults -p no:cacheprovider

realdata: $(STAMP)
	$(BIN)/python -m magheading.analysis.realdata --data ../shared/data/broad --out docs/realdata.md

# every figure the README quotes -> docs/results.md + docs/results.json (README copies the blocks)
numbers: $(STAMP)
	$(BIN)/python -m magheading.numbers --out docs/results.md --readme README.md

lint: $(STAMP)
	$(BIN)/ruff check magheading tests
	$(BIN)/mypy magheading

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_ekf.py | $(BIN)/python benchmarks/bench_live.py --merge \
		| $(BIN)/python benchmarks/bench_estimate.py --merge

clean: clean-jit
	rm -rf $(VENV) demo_output .pytest_cache

# numba's cached kernels (see docs/CONTRIBUTING.md: a kernel's cache does not see its callees)
clean-jit:
	find magheading -name '*.nbi' -delete -o -name '*.nbc' -delete
