# Two entry points: `make demo` and `make test`. Both create .venv when it is missing. `make interop` (after
# `make test` in CI) builds the Rust ROS 2 peer of tests/ros2_peer with cargo and runs it against the agent.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test interop bench clean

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

interop: $(STAMP)
	$(BIN)/python tests/ros2_peer/interop.py

bench: $(STAMP)
	$(BIN)/python bench/map_build.py

clean:
	rm -rf $(VENV) maps out .pytest_cache tests/ros2_peer/target
