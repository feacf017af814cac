# Two entry points: `make demo` and `make test`. Both create .venv when it is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[ifc,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/vgm demo

test: $(STAMP)
	$(BIN)/lint-imports  # the layers of docs/architecture.md (pyproject.toml [tool.importlinter])
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/map_build.py

clean:
	rm -rf $(VENV) maps out .pytest_cache
