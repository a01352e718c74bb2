# Semantic Bodies: every target installs what it needs on a bare machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BODIES := $(VENV)/bin/bodies
MODEL ?= model_store/default
HOST ?= 127.0.0.1
PORT ?= 8000
WORKERS ?= 1

.PHONY: venv install assets model studio chromium egl postgresql blender image run test test-fast bench readme openapi clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[train,dev]'
	touch $@

node_modules/.installed: package.json
	npm install --no-audit --no-fund --silent
	touch $@

venv: $(VENV)/.installed

install: venv node_modules/.installed

assets: venv
	$(BODIES) assets

$(MODEL)/manifest.json: | $(VENV)/.installed
	$(BODIES) assets
	$(BODIES) train --out $(MODEL)

model: $(MODEL)/manifest.json

# The Studio's and the docs' vendored files (three.js, swagger-ui-dist), copied from node_modules.
STUDIO_BUILT := service/api/studio/vendor/.built
$(STUDIO_BUILT): node_modules/.installed tools/build_studio.py
	$(PYTHON) tools/build_studio.py
	touch $@

studio: $(STUDIO_BUILT)

# The browser tests (tests/studio) drive Debian's Chromium (Playwright cannot download browsers here).
chromium:
	@command -v chromium >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }
	@command -v chromium >/dev/null 2>&1 || { echo "make test needs Chromium for the browser tests" \
		"(tests/studio): install Debian's package as root (apt-get install -y chromium), then rerun"; exit 1; }

# The PostgreSQL job store's tests start a real server from Debian's package.
postgresql:
	@command -v /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql; }

# Blender as a Python module for the engine-client test (tests/deploy/test_blender.py), in a venv of
# its own: bpy pins numpy < 2, which the service's dependencies do not allow.
BLENDER_VENV := .venv-blender
$(BLENDER_VENV)/.installed:
	test -x $(BLENDER_VENV)/bin/python || $(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install --quiet 'bpy>=4.2'
	touch $@

blender: $(BLENDER_VENV)/.installed

# The service image, built and smoke-tested as CI does it (podman + debootstrap, as root).
image:
	.ci/image.sh

# Dataset renders (service/render) use moderngl on EGL: Mesa's surfaceless platform and llvmpipe on CPU.
EGL_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1
egl:
	@ldconfig -p | grep -q 'libEGL_mesa.so.0' || [ "$$(id -u)" != 0 ] || \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(EGL_PACKAGES); }
	@ldconfig -p | grep -q 'libEGL_mesa.so.0' || { echo "make test needs Mesa EGL for the dataset renders" \
		"(tests/datasets): install as root: apt-get install -y $(EGL_PACKAGES), then rerun"; exit 1; }

run: venv model studio
	$(BODIES) serve --host $(HOST) --port $(PORT) --workers $(WORKERS) --model $(MODEL)

test: install studio chromium egl postgresql blender
	$(BODIES) assets
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check service bench tools tests
	$(PY) -m pytest -q

# Skips the `slow` tests (training, live servers, subprocess CLIs): under a minute. The small test
# model is kept between runs, keyed by the code that trains it, so a change there retrains it.
TEST_MODEL = .cache/test-model-$(shell cat service/body/*.py service/training/*.py tests/conftest.py | sha256sum | cut -c1-12)
test-fast: install studio
	$(BODIES) assets
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check service bench tools tests
	BODIES_TEST_MODEL=$(TEST_MODEL) $(PY) -m pytest -q -m "not slow"

bench: install model
	$(PY) -m bench.run --model $(MODEL)

# The README's settings, accuracy and performance tables, from the latest report and bench results.
readme: venv
	$(PY) tools/readme_tables.py --snapshot

openapi: venv
	$(PY) tools/export_openapi.py

clean:
	rm -rf $(VENV) $(BLENDER_VENV) node_modules .pytest_cache service/api/studio/vendor
