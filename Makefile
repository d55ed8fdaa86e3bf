# armctl: `make run` sets up and runs the whole stack on a simulated arm with the TUI;
# `make test` sets up and runs the tests. Both create .venv and install armctl into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test lint firmware bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"
	touch $@

run: $(BIN)/.installed
	$(BIN)/armctl up --sim --tui

test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

firmware:
	$(MAKE) -C firmware

clean:
	rm -rf $(VENV) firmware/build firmware/sim/build .pytest_cache .hypothesis
