# Two commands do everything on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all install bench clean test-studio studio

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch is pinned to the CPU build that these machines carry on disk.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/keydance demo --out keydance-demo

# The quick suite; `make test-all` adds the slow integration tests (marked `slow`).
test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

test-all: test
	$(BIN)/python -m pytest -m slow

# keydance studio: its extra (FastAPI, uvicorn, Selenium) in the same venv, then its API tests and
# the end-to-end test in Debian's chromium + chromium-driver (skipped where those are missing).
STUDIO_STAMP := $(VENV)/.installed-studio

$(STUDIO_STAMP): $(STAMP) pyproject.toml
	$(BIN)/pip install -q -e '.[test,studio]'
	touch $@

# The studio on the melody clips beside the checkout (CLIPS=... for others).
CLIPS ?= ../shared/data/melody
studio: $(STUDIO_STAMP)
	$(BIN)/keydance studio $(CLIPS)

test-studio: $(STUDIO_STAMP)
	$(BIN)/python -m pytest tests/test_studio.py tests/test_studio_browser.py

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_convert.py
	$(BIN)/python benchmarks/bench_generate.py
	$(BIN)/python benchmarks/bench_follow.py

clean:
	rm -rf $(VENV) keydance-demo .pytest_cache

# The Blender add-on (blender/keydance_blender, an extension): a zip to install from disk, and its
# tests in a venv with Blender as a module (bpy 5.0.1 needs Python 3.11).
PY_BLENDER ?= python3.11
BLENDER_VENV := .venv-blender
BLENDER_STAMP := $(BLENDER_VENV)/.installed
ADDON_FILES := $(wildcard blender/keydance_blender/*.py blender/keydance_blender/*.toml)

.PHONY: blender-addon test-blender

blender-addon: dist/keydance_blender.zip

dist/keydance_blender.zip: $(ADDON_FILES)
	mkdir -p dist
	rm -f $@
	# Blender's own builder where it is installed; else a plain zip, manifest at the top level.
	if command -v blender >/dev/null 2>&1; then \
		blender --background --factory-startup --command extension build \
			--source-dir blender/keydance_blender --output-filepath $@; \
	else \
		cd blender/keydance_blender && $(PY) -m zipfile -c ../../$@ $(notdir $(ADDON_FILES)); \
	fi

$(BLENDER_STAMP):
	$(PY_BLENDER) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install -q bpy==5.0.1 numpy pytest
	touch $@

# The studio extra too: tests/blender/test_studio_export.py imports the BVH that `keydance studio` exports.
test-blender: $(BLENDER_STAMP) $(STUDIO_STAMP)
	$(BLENDER_VENV)/bin/python -m pytest tests/blender -o addopts= -q
