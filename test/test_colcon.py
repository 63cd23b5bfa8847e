"""Build both packages with colcon in a temporary workspace, as a ROS 2 user would.

The interface package lives in ``interfaces/fep_interfaces`` of the repository, whose root is
the package ``fep_language_robot``: colcon does not look inside a package's folder, so the
build names both base paths, as the README says.  Here the ROS wheels of the venv stand in for
a ROS installation: their cmake configs are found through the venv prefix.
"""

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
@pytest.mark.timeout(400)
def test_colcon_build_installs_every_executable(tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    assert colcon.exists(), 'colcon is not installed in the venv'
    src = tmp_path / 'ws' / 'src' / 'fep_language_robot'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'runs', '__pycache__', '*.egg-info', 'bags'))
    env = dict(os.environ, PATH=f'{colcon.parent}:{os.environ["PATH"]}',
               AMENT_PREFIX_PATH=sys.prefix, CMAKE_PREFIX_PATH=sys.prefix)
    proc = subprocess.run([str(colcon), 'build', '--base-paths', 'src/fep_language_robot',
                           'src/fep_language_robot/interfaces', '--cmake-args',
                           f'-DPython3_EXECUTABLE={sys.executable}', '-DBUILD_TESTING=OFF'],
                          cwd=tmp_path / 'ws', env=env, capture_output=True, text=True,
                          timeout=360)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for pkg in ('fep_interfaces', 'fep_language_robot'):    # both found, interfaces first
        assert f'Finished <<< {pkg}' in proc.stdout, proc.stdout + proc.stderr
    assert proc.stdout.index('Finished <<< fep_interfaces') < proc.stdout.index(
        'Starting >>> fep_language_robot')
    # The interface package: its Python module, libraries and ament index entry.
    ifaces = tmp_path / 'ws' / 'install' / 'fep_interfaces'
    assert (ifaces / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'fep_interfaces').exists()
    assert (ifaces / 'share' / 'fep_interfaces' / 'action' / 'PlanSentence.action').exists()
    assert list((ifaces / 'lib').glob('libfep_interfaces__rosidl_typesupport_c.so'))
    iface_site = next(ifaces.glob('lib/python3*/site-packages'))
    install = tmp_path / 'ws' / 'install' / 'fep_language_robot'
    lib = install / 'lib' / 'fep_language_robot'
    share = install / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'fep_language_robot').exists()
    assert (share / 'fep_language_robot' / 'package.xml').exists()
    assert list((share / 'fep_language_robot' / 'params').glob('*.yaml'))
    site = next(install.glob('lib/python3*/site-packages'))
    # What ``source install/setup.bash`` sets: both packages first, then the venv's ROS.
    run_env = dict(env, PYTHONPATH=f'{site}:{iface_site}:{os.environ.get("PYTHONPATH", "")}',
                   AMENT_PREFIX_PATH=f'{install}:{ifaces}:{sys.prefix}',
                   LD_LIBRARY_PATH=f'{ifaces / "lib"}:{os.environ.get("LD_LIBRARY_PATH", "")}')
    code = ('import fep_interfaces, rclpy.type_support as ts; from fep_interfaces.action import '
            'PlanSentence; ts.check_for_type_support(PlanSentence); '
            'print(fep_interfaces.__file__)')
    out = subprocess.run([sys.executable, '-c', code], env=run_env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.strip().startswith(str(iface_site)), out.stdout   # the colcon build's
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
