"""Lint: pydocstyle (PEP 257) over the package, as ament_pep257 does for ROS packages."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The pep257 convention, missing docstrings allowed (as ament_pep257 allows them).
IGNORE = 'D100,D101,D102,D103,D104,D105,D106,D107'


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    proc = subprocess.run([sys.executable, '-m', 'pydocstyle', '--convention=pep257',
                           f'--add-ignore={IGNORE}',
                           'fep_language_robot', 'fep_sim_bridge', 'test', 'setup.py'],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, 'pydocstyle found problems:\n' + proc.stdout + proc.stderr
