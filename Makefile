# Two commands do everything on a fresh machine:
#   make demo   create .venv, install slicejax, run the main job in miniature
#   make test   same set-up, then the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
BASE   := $(VENV)/.installed-base
STAMP  := $(VENV)/.installed-stamp
DEMO   ?= demo

.PHONY: demo test test-all lint bench placement-table clean

# the demo needs slicejax and its dependencies only; the tests add the test extras
$(BASE): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	touch $(BASE)

$(STAMP): $(BASE)
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(BASE)
	@mkdir -p $(DEMO)
	$(BIN)/slicejax simulate --material kurt-brushed-aluminium --n 8911 --out $(DEMO)/run.h5
	$(BIN)/slicejax reconstruct $(DEMO)/run.h5 --out $(DEMO)/brdf.h5
	@echo "demo: measurement table $(DEMO)/run.h5, dense BRDF $(DEMO)/brdf.h5"

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

lint: $(STAMP)
	$(BIN)/ruff check slicejax tests notebooks studies

bench: $(BASE)
	$(BIN)/python -m slicejax.study bench

# The placement table slicejax ships (the default of plan/simulate --table) is a copy of the
# placement study's result; a study run never changes it: copy it on purpose, then commit.
placement-table:
	cp studies/placement-quick/table1.csv slicejax/data/placement/table1.csv

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
