# `make train` and `make test` set up what is missing (a virtual environment with scarlib installed), then run.
PYTHON ?= python3
VENV ?= .venv
RUNTIME := $(VENV)/.scarlib-runtime
DEV := $(VENV)/.scarlib-dev

.PHONY: train test lint clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# The runtime install (what `scarlib-train` needs); the dev install adds pytest, ruff and the launcher plugins.
$(RUNTIME): pyproject.toml | $(VENV)/bin/python
	$(VENV)/bin/pip install --quiet -e .
	touch $@

$(DEV): pyproject.toml | $(VENV)/bin/python
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	touch $@ $(RUNTIME)

train: $(RUNTIME)
	$(VENV)/bin/scarlib-train $(ARGS)

test: $(DEV)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -q

lint: $(DEV)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
