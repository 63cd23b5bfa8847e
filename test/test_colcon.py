"""Build the package with colcon in a temporary workspace, as a ROS 2 user would."""

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def declared_executables():
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == 'EXECUTABLES':
            return sorted(ast.literal_eval(node.value))
    raise AssertionError('setup.py has no EXECUTABLES table')


@pytest.mark.slow
def test_colcon_build_installs_every_executable(tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    assert colcon.exists(), 'colcon is not installed in the venv'
    src = tmp_path / 'ws' / 'src' / 'fep_language_robot'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'runs', '__pycache__', '*.egg-info', 'bags'))
    env = dict(os.environ, PATH=f'{colcon.parent}:{os.environ["PATH"]}')
    proc = subprocess.run([str(colcon), 'build'],
                          cwd=tmp_path / 'ws', env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    install = tmp_path / 'ws' / 'install' / 'fep_language_robot'
    lib = install / 'lib' / 'fep_language_robot'
    share = install / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'fep_language_robot').exists()
    assert (share / 'fep_language_robot' / 'package.xml').exists()
    assert list((share / 'fep_language_robot' / 'params').glob('*.yaml'))
    site = next(install.glob('lib/python3*/site-packages'))
    run_env = dict(env, PYTHONPATH=f'{site}:{os.environ.get("PYTHONPATH", "")}',
                   AMENT_PREFIX_PATH=f'{install}:{sys.prefix}')
    exes = declared_executables()
    assert 'fep' in exes
    for exe in exes:
        path = lib / exe
        assert path.exists(), f'{exe} is not in {lib}'
        out = subprocess.run([str(path), '--help'], env=run_env, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, f'{exe} --help failed:\n{out.stdout}{out.stderr}'
        assert 'usage' in out.stdout.lower(), exe
    # The installed tree is complete: the model, its presets (from share/) and the CLI work.
    out = subprocess.run([str(lib / 'fep'), 'model-info', '--preset', 'cpu', '--json'],
                         env=run_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert json.loads(out.stdout)['total_params'] > 0
