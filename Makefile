# Radiosity. On a fresh machine: `make demo` and `make test` (each creates the venv it needs).
#   make test PYTHON=python3.13        # Blender 5.3 (with pyenv: PYENV_VERSION=3.13.0)
#   make test VENV_DIR=/somewhere/venv # venv elsewhere
#   make build                         # dist/radiosity-<version>-<platform>.zip

PYTHON ?= python3
PYTAG := $(shell $(PYTHON) -c 'import sys; print("py%d%d" % sys.version_info[:2])')
VENV_DIR ?= .venv/$(PYTAG)
REQUIREMENTS ?= requirements/$(PYTAG).txt
VENV_PY := $(VENV_DIR)/bin/python
PYTEST_ARGS ?= -q

.PHONY: help venv test test-core test-blender demo build bench clean

help:
	@echo "make demo   - solve and render the Cornell box into out/ (creates the venv)"
	@echo "make test   - run the whole test suite (tests/core and tests/blender)"
	@echo "make build  - build the installable extension zips into dist/"
	@echo "PYTHON=$(PYTHON) ($(PYTAG)) VENV_DIR=$(VENV_DIR)"

venv:
	@$(PYTHON) tools/venv.py --venv "$(VENV_DIR)" --requirements "$(REQUIREMENTS)"

test: venv
	"$(VENV_PY)" -m pytest tests $(PYTEST_ARGS)

test-core: venv
	"$(VENV_PY)" -m pytest tests/core $(PYTEST_ARGS)

test-blender: venv
	"$(VENV_PY)" -m pytest tests/blender tests/test_package.py $(PYTEST_ARGS)

demo: venv
	"$(VENV_PY)" tools/demo.py

build: venv
	"$(VENV_PY)" tools/build.py --output-dir dist

clean:
	rm -rf dist out build .pytest_cache

bench: venv
	"$(VENV_PY)" -m pip install -q -r requirements/bench-$(PYTAG).txt
	"$(VENV_PY)" bench/run.py $(BENCH_ARGS)
