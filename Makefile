# `make train` and `make test` set up what is missing (a virtual environment with scarlib installed), then run.
# Installs are constrained by the lock (constraints.txt: the exact tested version of every package), so a new
# environment gets what CI tested; pyproject.toml only declares ranges.
PYTHON ?= python3
VENV ?= .venv
LOCK ?= constraints.txt
RUNTIME := $(VENV)/.scarlib-runtime
DEV := $(VENV)/.scarlib-dev

.PHONY: train test test-fast lint docs lock clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# The runtime install (what `scarlib-train` needs); the dev install adds pytest, ruff, mypy, the launcher plugins, the
# wandb and mlflow loggers and pdoc.
$(RUNTIME): pyproject.toml $(LOCK) | $(VENV)/bin/python
	$(VENV)/bin/pip install --quiet -c $(LOCK) -e .
	touch $@

$(DEV): pyproject.toml $(LOCK) | $(VENV)/bin/python
	$(VENV)/bin/pip install --quiet -c $(LOCK) -e '.[dev]'
	# marl-eval's own layout checks for the report tests; it pins pandas==1.4.4 (no build here): no deps
	$(VENV)/bin/pip install --quiet --no-deps id-marl-eval==0.0.4 colorama==0.4.6
	touch $@ $(RUNTIME)

train: $(RUNTIME)
	$(VENV)/bin/scarlib-train $(ARGS)

# the fast tier on two pytest-xdist workers, then the slow tier on two as well, by groups (--dist loadgroup): tests
# marked xdist_group("name") run on one worker, one after another (those sharing an expensive module fixture, and
# the Ray tests, whose clusters must not overlap). The kill/resume tests wait for files, not for set times.
test: $(DEV)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -q -m "not slow" -n 2
	$(VENV)/bin/python -m pytest -q -m slow -n 2 --dist loadgroup --durations=12

test-fast: $(DEV)
	$(VENV)/bin/python -m pytest -q -m "not slow" -n auto

lint: $(DEV)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# The API reference from the docstrings: docs/api/index.html (pdoc; no network needed). docs/pdoc_modules.py
# names the modules (a package's __all__ would hide its submodules from pdoc).
docs: $(DEV)
	rm -rf docs/api
	$(VENV)/bin/pdoc --docformat restructuredtext --footer-text "scarlib API reference" -o docs/api \
		$$($(VENV)/bin/python docs/pdoc_modules.py)

# Rewrite the lock from the current environment: after changing pyproject.toml, install it (pip install -e
# '.[dev]', unconstrained where the old pins conflict), run the tests, then `make lock`.
lock: | $(VENV)/bin/python
	$(VENV)/bin/python scripts/write_lock.py $(LOCK)

clean:
	rm -rf $(VENV) build *.egg-info docs/api
