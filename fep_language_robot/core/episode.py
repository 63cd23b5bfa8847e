"""The one place where scene and episode JSON are built and read, shared by nodes and tools.

Scene (``/sim/scene``, ``std_msgs/String``), from ``scene_dict``::

    {"seed": 3, "grid": "train", "grid_size": 10, "task": "grasp red ." or null,
     "time": 0.5,                       # simulated seconds since the reset
     "cubes": [{"id": "red", "colour": "red", "cell": [i, j],   # laid-out grid cell
                "position": [x, y, z], "orientation": [qx, qy, qz, qw],   # robot frame, m
                "touching": ["panda_leftfinger", "table", ...]}, ...]}

``id`` is the colour, and ``Y2`` for the second cube of ``put Y on Y``.  A scene is published
after every reset and, at the publishing rate, whenever it changed (``scene_changed``).

Episode markers (``/task/episode``, ``std_msgs/String``), from ``episode_marker``::

    {"phase": "start" | "end" | "error", "sentence": "grasp red .", "seed": 3,
     "grid": "train", "cells": {"red": [i, j], ...}, "T": 50, "rate_hz": 10.0,
     "duration": 4.9, "success": null (start) | true | false (end), "reason": "...",
     "source": "live" | "offline", "gripper": "coupled-command",
     "stamp_ns": 1765780000123456789}   # live only: the start or end on the stamps' clock

An episode runs from its start marker to its end marker, ``duration`` = (T - 1) / rate_hz
seconds apart; its sentence, seed and grid regenerate it (``ArmSim.reset(seed, grid,
sentence)`` and ``plan``).  ``error`` markers (unknown sentence, busy, ...) carry ``error``.
``stamp_ns`` (live markers) times the episode by the clock of the frames' header stamps,
whenever the recorder heard the messages (``fep_sim_bridge.bags.stamped``): the frames of an
episode are those stamped from its start marker's ``stamp_ns`` to its end marker's.  Offline
markers need none: ``fep dataset`` writes every message at its stamp.

``gripper`` names what the recorded ``panda_finger_joint1`` means (``GRIPPER_SEMANTICS``, see
``fep_sim_bridge.sim``).  Bags of this simulator recorded before the fingers were coupled have
markers with a ``source`` and no ``gripper``: the loader refuses them (``check_gripper``).
"""

import json

import numpy as np

from fep_language_robot.core.language import parse

# The scene grids: cube centres on the cells of a 10x10 (train) or 8x8 (test) grid.
GRIDS = {'train': 10, 'test': 8}
# The data rate of datasets and the default number of frames per demo (the project's conventions).
DATA_RATE_HZ = 10.0
DEFAULT_T = 50
# The rate of the live topics (/joint_states, /camera/image_raw).
LIVE_RATE_HZ = 20.0
# A scene counts as changed when a cube moved or turned more than this, or its contacts changed.
SCENE_MOVE_M = 0.001
SCENE_TURN_RAD = 0.01
# Floats in the scene JSON are rounded to this many decimals (10 um, 1e-6 of a quaternion).
SCENE_DECIMALS = 6
# What the recorded gripper value means: coupled fingers, the commanded opening of each finger.
GRIPPER_SEMANTICS = 'coupled-command'
# The ``source`` of markers written by this project's simulator (live nodes, ``fep dataset``).
SIM_SOURCES = ('live', 'offline')


def episode_duration(T=DEFAULT_T):
    """Return the seconds from an episode's start marker to its end marker: (T - 1) / 10 Hz."""
    if int(T) < 2:
        raise ValueError(f'T must be at least 2 frames, got {T}')
    return (int(T) - 1) / DATA_RATE_HZ


def scene_dict(seed, grid, task, time, cubes):
    """Build the scene dict (see the module docstring) from the simulator's cube list."""
    def r(v):
        return [round(float(x), SCENE_DECIMALS) for x in v]
    return {'seed': int(seed), 'grid': grid, 'grid_size': GRIDS[grid],
            'task': parse(task).sentence if task is not None else None,
            'time': round(float(time), SCENE_DECIMALS),
            'cubes': [dict(c, position=r(c['position']), orientation=r(c['orientation']),
                           cell=[int(i) for i in c['cell']], touching=sorted(c['touching']))
                      for c in cubes]}


def scene_json(scene):
    """Serialise a scene dict to the text of a ``/sim/scene`` message."""
    return json.dumps(scene, sort_keys=True)


def cube(scene, cid):
    """Return the cube ``cid`` of a scene dict; KeyError naming it if absent."""
    for c in scene['cubes']:
        if c['id'] == cid:
            return c
    raise KeyError(f'no cube "{cid}" in the scene (cubes: {[c["id"] for c in scene["cubes"]]})')


def scene_changed(prev, cur):
    """Return whether ``cur`` differs from ``prev`` enough to be published again."""
    if prev is None or prev['seed'] != cur['seed'] or prev['task'] != cur['task'] \
            or [c['id'] for c in prev['cubes']] != [c['id'] for c in cur['cubes']]:
        return True
    for a, b in zip(prev['cubes'], cur['cubes']):
        if a['touching'] != b['touching']:
            return True
        if np.linalg.norm(np.subtract(a['position'], b['position'])) > SCENE_MOVE_M:
            return True
        dot = abs(float(np.dot(a['orientation'], b['orientation'])))
        if 2 * np.arccos(min(1.0, dot)) > SCENE_TURN_RAD:
            return True
    return False


def episode_marker(phase, sentence, seed, grid, cells, T=DEFAULT_T, success=None, reason='',
                   source='offline', stamp_ns=None, **extra):
    """Build an episode marker dict (see the module docstring); no ``stamp_ns`` if None."""
    if phase not in ('start', 'end', 'error'):
        raise ValueError(f'unknown episode phase "{phase}"')
    marker = {'phase': phase, 'sentence': sentence, 'seed': None if seed is None else int(seed),
              'grid': grid, 'cells': {k: [int(i) for i in v] for k, v in (cells or {}).items()},
              'T': int(T), 'rate_hz': DATA_RATE_HZ, 'duration': episode_duration(T),
              'success': success, 'reason': reason, 'source': source,
              'gripper': GRIPPER_SEMANTICS}
    if stamp_ns is not None:
        marker['stamp_ns'] = int(stamp_ns)
    marker.update(extra)
    return marker


def marker_json(marker):
    """Serialise an episode marker to the text of a ``/task/episode`` message."""
    return json.dumps(marker, sort_keys=True)


def parse_marker(text):
    """Parse an ``/task/episode`` marker (JSON with at least ``phase``); None if it is not one."""
    try:
        marker = json.loads(text)
    except (json.JSONDecodeError, TypeError):
        return None
    if not isinstance(marker, dict) or marker.get('phase') not in ('start', 'end'):
        return None
    return marker


def check_gripper(marker):
    """Return None if an episode marker's gripper values can be used, else the reason why not.

    Markers of this project's simulator (``source`` live or offline) must carry the current
    ``GRIPPER_SEMANTICS``; markers without a ``source`` come from elsewhere (a real robot's
    recording) and are taken as they are.
    """
    if marker.get('source') not in SIM_SOURCES or marker.get('gripper') == GRIPPER_SEMANTICS:
        return None
    found = marker.get('gripper')
    found = 'no "gripper" field' if found is None else f'gripper "{found}"'
    return (f'recorded with the old gripper semantics ({found}: uncoupled fingers, one '
            f'finger\'s measured position) instead of "{GRIPPER_SEMANTICS}" (coupled fingers, '
            'the commanded opening); such bags are refused, not converted: regenerate them '
            'with fep dataset (its sentences, seeds and grids are in the markers)')
