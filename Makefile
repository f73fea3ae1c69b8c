# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv if missing and install fimp from this folder with its test extras.
PYTHON ?= python3
VENV ?= .venv
# The CPU wheel on CI machines; GPU users: `make demo TORCH_SPEC=torch` keeps pip's CUDA build.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.fimp-installed

.PHONY: demo test lint bench clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m fimp.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/latency.py

clean-venv:
	rm -rf $(VENV)
