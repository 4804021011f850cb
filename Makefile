# The two quick-start commands: `make sim` and `make test`.
# Both create .venv on first use and install wocfd with its pinned dependencies, every
# driver's vendor library (the 'all' extra) and the test tools into it.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: sim test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[all,test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/wocfd calibrate --sim

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/wocfd bench --scenes 50 --seed 1

clean:
	rm -rf $(VENV) build *.egg-info
