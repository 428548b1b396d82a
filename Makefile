# liplab — set-up and main entry points.
#   make reproduce   create .venv, install everything, run the main job on the default data
#   make test        same set-up, then the test suite
#   make test-dcc    build the Blender (bpy) venv and run the DCC import tests
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.liplab-installed
PROFILE ?= default
WORKERS ?= 2

.PHONY: reproduce test test-slow test-dcc sysdeps venv clean

# Open3D's wheel links libusb-1.0 (a system library); install it when missing.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "liplab: installing system library libusb-1.0-0 (needed by Open3D)"; \
	  SUDO=""; [ "$$(id -u)" = "0" ] || SUDO=sudo; \
	  $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	  ( $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null ); \
	fi

$(STAMP): pyproject.toml
	$(MAKE) --no-print-directory sysdeps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/liplab reproduce --profile $(PROFILE) --workers $(WORKERS)

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# Blender's bpy wheel needs Python 3.11 and numpy<2: it lives in its own venv, used by the dcc tests.
BLENDER_VENV := .venv-blender
test-dcc: $(STAMP)
	@if [ ! -x $(BLENDER_VENV)/bin/python ] || ! $(BLENDER_VENV)/bin/python -c 'import bpy' >/dev/null 2>&1; then \
	  echo "liplab: building $(BLENDER_VENV) (Python 3.11 + bpy + numpy<2)"; \
	  command -v python3.11 >/dev/null || { echo "liplab: python3.11 is needed for Blender's bpy wheel" >&2; exit 1; }; \
	  python3.11 -m venv $(BLENDER_VENV) && $(BLENDER_VENV)/bin/pip install -q bpy 'numpy<2'; \
	fi
	LIPLAB_BLENDER_PYTHON=$(CURDIR)/$(BLENDER_VENV)/bin/python $(BIN)/python -m pytest -q -m dcc

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
