# Two commands: `make test` (venv + install + whole test suite) and `make demo`.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q
SOURCES := $(shell find fep_language_robot fep_sim_bridge -name '*.py' -o -name '*.pt' 2>/dev/null) \
           setup.py setup.cfg package.xml $(wildcard params/*.yaml) resource/fep_language_robot
PYTEST_ARGS ?=
DEMO_ARGS ?=

# The interface package (the planner's action), built with plain cmake and installed into the venv.
IFACE := interfaces/fep_interfaces
IFACE_SOURCES := $(IFACE)/package.xml $(IFACE)/CMakeLists.txt $(wildcard $(IFACE)/action/*.action)
IFACE_BUILD := $(VENV)/build/fep_interfaces
PREFIX = $(abspath $(VENV))
JOBS ?= 2
# Test processes (pytest-xdist), one a core: each test runs torch on one thread; the tests of a
# file share one process (and its module fixtures).  TEST_JOBS=0 runs them in this process.
TEST_JOBS ?= $(shell nproc)

.PHONY: test venv install interfaces clean lint demo

# Dependencies: reinstalled only when the requirement files change (the stamp is older).
$(VENV)/.deps: requirements.txt requirements-test.txt
	@test -x $(PY) && $(PY) -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null \
	  || { rm -rf $(VENV); $(PYTHON) -m venv $(VENV); }
	$(PIP) install -r requirements.txt -r requirements-test.txt 2>&1 | sed '/^WARNING: Location/d'
	$(PY) -c 'import torch, pybullet, rclpy, rosbags, mcap_ros2' >/dev/null
	@# The ROS wheels need AMENT_PREFIX_PATH; a .pth file sets it for every interpreter of the venv.
	echo "import os, sys; os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)" \
	  > $$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/fep_ament_prefix.pth
	touch $@

# The project itself: a normal (non-editable) install so that it lands in the ament index.
$(VENV)/.installed: $(VENV)/.deps $(SOURCES)
	$(PIP) install --no-deps --no-build-isolation . 2>&1 | sed '/^WARNING: Location/d'
	rm -rf build *.egg-info
	touch $@

# The interfaces: rebuilt only when their files (or the dependencies) change.  The wheels' cmake
# exports name the Python they were built with (/opt/python/cp311-cp311): pointed at this venv's
# Python include and numpy first.  The full cmake output goes to $(IFACE_BUILD).log.
$(VENV)/.interfaces: $(VENV)/.deps $(IFACE_SOURCES)
	@set -e; start=$$(date +%s); log=$(IFACE_BUILD).log; \
	inc=$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["include"])'); \
	np=$$($(PY) -c 'import numpy; print(numpy.get_include())'); \
	fixed=$$(grep -rlF /opt/python/cp311-cp311/ $(VENV)/share/*/cmake || true); \
	echo "fep_interfaces: cmake include paths of the ROS wheels -> $$inc, $$np ($$(echo $$fixed | wc -w) files)"; \
	[ -z "$$fixed" ] || sed -i -e "s|/opt/python/cp311-cp311/include/python3.11|$$inc|g" \
	  -e "s|/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include|$$np|g" $$fixed; \
	rm -rf $(IFACE_BUILD); mkdir -p $(IFACE_BUILD); \
	echo "fep_interfaces: cmake configure, build (-j$(JOBS)) and install into $(VENV) (log: $$log)"; \
	{ AMENT_PREFIX_PATH=$(PREFIX) CMAKE_PREFIX_PATH=$(PREFIX) cmake -S $(IFACE) -B $(IFACE_BUILD) \
	    -DCMAKE_INSTALL_PREFIX=$(PREFIX) -DPython3_EXECUTABLE=$(PREFIX)/bin/python \
	    -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
	  && cmake --build $(IFACE_BUILD) -j$(JOBS) && cmake --install $(IFACE_BUILD); } > $$log 2>&1 \
	  || { tail -n 40 $$log; echo "fep_interfaces: build failed, see $$log"; exit 1; }; \
	$(PY) -c 'from fep_interfaces.action import PlanSentence'; \
	echo "fep_interfaces: installed in $$(( $$(date +%s) - start )) s"
	touch $@

interfaces: $(VENV)/.interfaces

venv: $(VENV)/.installed $(VENV)/.interfaces

test: $(VENV)/.installed $(VENV)/.interfaces
	$(PY) -m pytest -q --durations=15 -n $(TEST_JOBS) --dist loadfile $(PYTEST_ARGS)

# The closed loop: sim, planner and describer nodes, a few goals, a table and PNGs in runs/demo.
demo: $(VENV)/.installed $(VENV)/.interfaces
	$(PY) -m fep_language_robot.cli demo $(DEMO_ARGS)

lint: $(VENV)/.installed $(VENV)/.interfaces
	$(PY) -m pytest -q test/test_flake8.py test/test_pep257.py

clean:
	rm -rf $(VENV) build install log *.egg-info
