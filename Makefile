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

.PHONY: test venv install clean lint demo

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

venv: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The closed loop: sim, planner and describer nodes, a few goals, a table and PNGs in runs/demo.
demo: $(VENV)/.installed
	$(PY) -m fep_language_robot.cli demo $(DEMO_ARGS)

lint: $(VENV)/.installed
	$(PY) -m pytest -q test/test_flake8.py test/test_pep257.py

clean:
	rm -rf $(VENV) build install log *.egg-info
