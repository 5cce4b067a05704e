# The two set-up commands of the README. Each does all of its own set-up on a fresh machine:
# Debian packages, the virtual env (torch pinned first), the body-model build (cached once per machine).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
WORKSPACE ?= $(CURDIR)/circle-workspace
# One model cache for tests and demo, so the ~3 minute anny build happens once per machine.
export CIRCLE_MODEL_CACHE ?= $(WORKSPACE)/models
# OSMesa/EGL for offscreen rendering (pyrender's pyglet loads X11 libraries even headless);
# chromium for the QA-report screenshot test.
APT_PACKAGES := libosmesa6 libgl1 libgl1-mesa-dri libxrender1 libegl1 libegl-mesa0 chromium

.PHONY: demo test acceptance setup system-deps models clean lock

demo: setup
	$(BIN)/circle demo --workspace $(WORKSPACE)

test: setup
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The issues' full-size figures (e.g. fitting accuracy over >= 100 studio clips); not part of CI.
acceptance: setup
	$(BIN)/python -m pytest -m acceptance -s $(PYTEST_ARGS)

setup: system-deps $(VENV)/.stamp models

system-deps:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:" $$missing; \
	  SUDO=$$([ "$$(id -u)" -eq 0 ] || echo sudo); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(VENV)/.stamp: requirements.lock requirements-nodeps.txt pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first: the pinned local CPU wheel (an unpinned one pulled by anny is a multi-GB CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -r requirements.lock
	$(BIN)/pip install -q --no-deps -r requirements-nodeps.txt
	$(BIN)/pip install -q --no-deps -e .
	touch $@

models: $(VENV)/.stamp
	$(BIN)/circle models build --workspace $(WORKSPACE)

# Re-resolve requirements.lock from requirements.in (maintainers only).
lock:
	$(BIN)/pip install -q -r requirements.in
	$(BIN)/pip freeze --exclude-editable | grep -v '^-e' | grep -v '^pyrender==' > requirements.lock

clean:
	rm -rf $(VENV) $(WORKSPACE)
