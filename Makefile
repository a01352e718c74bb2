# Semantic Bodies: every target installs what it needs on a bare machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BODIES := $(VENV)/bin/bodies
MODEL ?= model_store/default
HOST ?= 127.0.0.1
PORT ?= 8000
WORKERS ?= 1

.PHONY: install assets model run test bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

node_modules/.installed: package.json
	npm install --no-audit --no-fund --silent
	touch $@

install: $(VENV)/.installed node_modules/.installed

assets: $(VENV)/.installed
	$(BODIES) assets

$(MODEL)/manifest.json: | $(VENV)/.installed
	$(BODIES) assets
	$(BODIES) train --out $(MODEL)

model: $(MODEL)/manifest.json

run: install model
	$(BODIES) serve --host $(HOST) --port $(PORT) --workers $(WORKERS) --model $(MODEL)

test: install
	$(BODIES) assets
	$(PY) -m pytest -q

bench: install model
	$(PY) -m bench.run --model $(MODEL)

clean:
	rm -rf $(VENV) node_modules .pytest_cache
