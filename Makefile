# The two commands of README.md: `make demo` and `make test`. Both build .venv from nothing when missing
# (Debian 12, Python 3.11, as root) and install only what changed since the last time: the dependency
# stamp is keyed on the requirement files, the package stamp on the package's own files.

PYTHON ?= python3
VENV := .venv
UV := $(VENV)/bin/uv
UV_VERSION := 0.13.14
APT_PACKAGES := libusb-1.0-0
REQUIREMENTS := requirements/base.txt requirements/lock.txt requirements/overrides.txt
# Bytecode compiled at install: where PYTHONDONTWRITEBYTECODE is set (it is on the development machines) nothing
# else writes it, and every node start compiled lerobot, transformers and torch from source again (43 s of CPU
# for the VLA's imports; 3 min with the rest of the graph starting beside it).
UV_INSTALL := $(UV) pip install --python $(VENV)/bin/python --compile-bytecode
DEPS_STAMP := $(VENV)/.stamp-deps-$(shell (cat $(REQUIREMENTS); echo '$(UV_INSTALL)') | sha256sum | cut -c1-16)
PKG_FILES := setup.py setup.cfg package.xml resource/skipvla_ros $(shell find config launch skipvla_ros -type f -not -path '*/__pycache__/*' 2>/dev/null | sort)
PKG_STAMP := $(VENV)/.stamp-pkg-$(shell cat $(PKG_FILES) | sha256sum | cut -c1-16)

.PHONY: demo test bench install colcon-check clean

demo: install
	$(VENV)/bin/skipvla demo

test: install
	$(VENV)/bin/pytest test

bench: install
	$(VENV)/bin/skipvla bench all --quick

install: $(PKG_STAMP)

# The venv is done when uv is in it: a creation that failed half way (no uv yet) is done again by the next make.
$(UV):
	@for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q uv==$(UV_VERSION)

$(DEPS_STAMP): $(UV)
	$(UV_INSTALL) -r requirements/base.txt -c requirements/lock.txt --override requirements/overrides.txt
	rm -f $(VENV)/.stamp-deps-* $(VENV)/.stamp-pkg-*
	touch $@

# setuptools builds in build/lib and never removes from it: a module deleted from the tree stayed in the wheel.
# (colcon's own build folders, build/<package>, stay.)
$(PKG_STAMP): $(DEPS_STAMP)
	rm -rf build/lib build/bdist.*
	$(UV_INSTALL) --no-deps --reinstall-package skipvla_ros .
	rm -f $(VENV)/.stamp-pkg-*
	touch $@

clean:
	rm -rf $(VENV) build install log
