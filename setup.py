"""Installs the ROS 2 package fep_language_robot (ament_python) and its executables."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'fep_language_robot'

# Every executable: ROS nodes and the ``fep`` command line (``ros2 run fep_language_robot <exe>``).
EXECUTABLES = {
    'fep': 'fep_language_robot.cli:main',
    'recorder_node': 'fep_sim_bridge.recorder_node:main',
    'player_node': 'fep_sim_bridge.player_node:main',
    'planner_node': 'fep_language_robot.planner_node:main',
    'describer_node': 'fep_language_robot.describer_node:main',
    'sim_node': 'fep_sim_bridge.sim_node:main',
    'demonstrator_node': 'fep_sim_bridge.demonstrator_node:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['fep_language_robot', 'fep_language_robot.*',
                                    'fep_sim_bridge', 'fep_sim_bridge.*']),
    package_data={'fep_language_robot': ['pretrained/*.pt']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/params', sorted(glob('params/*.yaml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fep_language_robot maintainers',
    maintainer_email='maintainers@fep-language-robot.org',
    description='Language-grounded robot planning by active inference (PV-RNN), ROS 2 nodes.',
    license='Apache-2.0',
    entry_points={'console_scripts': [f'{k} = {v}' for k, v in EXECUTABLES.items()]},
)
