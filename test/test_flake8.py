"""Lint: flake8 over the package and tests, as ament_flake8 does for ROS packages."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    proc = subprocess.run([sys.executable, '-m', 'flake8', 'fep_language_robot', 'fep_sim_bridge',
                           'test', 'setup.py'], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, 'flake8 found problems:\n' + proc.stdout + proc.stderr
