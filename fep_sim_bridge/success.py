"""The success test of the 40 tasks: a goal from the sentence and the scene, judged on the end.

``task_goal(task, scene)`` says what a task asks of the scene it starts in (which cube moves,
where it should end, on which cube); ``judge(goal, final_scene)`` decides from the final scene
alone, in the style of Ravens and CALVIN.  Neither needs inverse kinematics, so the demo, the
evaluation and the demonstrator judge a result the same way whoever moved the arm:

- grasp X: X's centre at least ``GRASP_MIN_Z`` above the table and X touching both fingers.
- move X D: X within ``MOVE_TOL`` (horizontal) of its start moved ``MOVE_DISTANCE`` along D,
  resting on the table (centre within ``REST_TOL`` of half a cube, touching the table),
  tilted less than ``TILT_MAX_DEG``, not touching the hand or fingers.
- put X on Y: X within ``MOVE_TOL`` (horizontal) of Y, its centre one cube size above Y's
  (within ``REST_TOL``), tilted less than ``TILT_MAX_DEG``, released (not touching the hand).
"""

from dataclasses import dataclass

import numpy as np

from fep_language_robot.core.episode import cube
from fep_language_robot.core.language import parse
from fep_sim_bridge.sim import CUBE_SIZE, HAND_LINKS, move_target, tilt_deg

GRASP_MIN_Z = 0.10
MOVE_TOL = 0.02
REST_TOL = 0.005
TILT_MAX_DEG = 10.0


@dataclass(frozen=True)
class Goal:
    """What a task asks of its scene: the cube that moves, where it ends, the cube below."""

    sentence: str
    moved: str                        # id of the cube the arm carries
    target: tuple = None              # (x, y) where it should end (move), else None
    base: str = None                  # id of the cube below (put), else None


def task_goal(task, scene):
    """Return the ``Goal`` of ``task`` (sentence or ``Task``) in its start ``scene`` (a dict).

    Raises KeyError naming a cube the scene lacks.
    """
    task = parse(task)
    src = cube(scene, task.noun)['position']
    target, base = None, None
    if task.action == 'move':
        target = move_target(src[:2], task.direction)
    elif task.action == 'put':
        base = task.base + '2' if task.base == task.noun else task.base
        cube(scene, base)
    return Goal(sentence=task.sentence, moved=task.noun, target=target, base=base)


def judge(goal, final_scene):
    """Return (success, reason) for a ``Goal`` on the final scene dict."""
    task = parse(goal.sentence)
    c = cube(final_scene, goal.moved)
    p = np.array(c['position'])
    touching = set(c['touching'])
    tilt = tilt_deg(c['orientation'])
    half = CUBE_SIZE / 2
    if task.action == 'grasp':
        if p[2] < GRASP_MIN_Z:
            return False, f'{goal.moved} at {p[2]:.3f} m, below {GRASP_MIN_Z} m'
        if not {'panda_leftfinger', 'panda_rightfinger'} <= touching:
            return False, f'{goal.moved} not held by both fingers (touching {sorted(touching)})'
        return True, 'held'
    if touching & set(HAND_LINKS):
        return False, f'{goal.moved} still touches the hand'
    if tilt > TILT_MAX_DEG:
        return False, f'{goal.moved} tilted {tilt:.1f} deg'
    if task.action == 'move':
        d = float(np.hypot(*(p[:2] - np.array(goal.target))))
        if d > MOVE_TOL:
            return False, f'{goal.moved} {d * 100:.1f} cm from its target'
        if abs(p[2] - half) > REST_TOL or 'table' not in touching:
            return False, f'{goal.moved} not resting on the table (z {p[2]:.3f} m)'
        return True, 'moved'
    b = np.array(cube(final_scene, goal.base)['position'])
    d = float(np.hypot(*(p[:2] - b[:2])))
    if d > MOVE_TOL:
        return False, f'{goal.moved} {d * 100:.1f} cm off {goal.base}'
    if abs(p[2] - b[2] - CUBE_SIZE) > REST_TOL:
        return False, f'{goal.moved} not resting on {goal.base} (dz {p[2] - b[2]:.3f} m)'
    return True, 'stacked'
