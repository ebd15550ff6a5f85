# Two entry points for a fresh machine (README.md): `make demo` and `make test`.
# Each sets up .venv (and Mesa's EGL libraries for headless rendering) when missing.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEB_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6
STAMP := $(VENV)/.installed

.PHONY: demo test setup system-deps lint clean

demo: setup
	PYOPENGL_PLATFORM=egl $(BIN)/camnet demo --out out/demo --force

test: setup
	PYOPENGL_PLATFORM=egl $(BIN)/python -m pytest --runslow --durations=15

setup: system-deps $(STAMP)

# Installs only the Debian packages that are missing (needs root or sudo for apt).
system-deps:
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; fi

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,distributed]'
	touch $(STAMP)

lint: setup
	$(BIN)/ruff check pipeline synth tests benchmarks

clean:
	rm -rf $(VENV) out
