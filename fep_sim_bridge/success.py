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
  In put Y on Y either cube of colour Y on the other: the two look the same, and the
  sentence names only their colour.

``failure_tag(goal, scene_before, scene_after)`` says how a failed attempt failed, one of
``FAILURE_TAGS``, from the start and final scenes alone, with the judge's geometry: a cube
*moved* if its centre is more than ``MOVE_TOL`` from where it started, the cube the arm acted
on is the one held by both fingers, else the one that moved most, and a cube *rests on*
another if it touches it with its centre more than half a cube above the other's.  The first
four tags are the paper's failures "at the abstract level" (the colour of the object or the
action confused, the motion itself well formed), the next two are failures of the motion:

- ``wrong object``: the cube acted on is not the sentence's noun.
- ``wrong verb``: the right cube did another action: grasped (held, not carried away from its
  start) instead of moved or put; put on a cube instead of grasped or moved; left on the
  table nearer a move target than its start (grasp) and than the base (put).
- ``wrong direction``: move: the right cube went (or was carried) mostly along another
  direction.
- ``wrong base``: put: the right cube rests on another cube than the base.
- ``short``: the right cube and the right action, but the goal's test missed: not far enough
  (or too far), not lifted high enough, not released, dropped or pushed instead of carried,
  off the base, tilted.
- ``nothing moved``: no cube moved and none is held.
- ``swapped``: put: the base was put on the cube to move, what the sentence says with the
  roles of its two cubes swapped (``put yellow on green``: green put on yellow; in ``put Y on
  Y`` carrying the other cube of colour Y is the sentence too, and it is tagged as that).
"""

from dataclasses import dataclass

import numpy as np

from fep_language_robot.core.episode import cube
from fep_language_robot.core.language import parse
from fep_sim_bridge.sim import (CUBE_SIZE, DIRECTION_VECTORS, HAND_LINKS, colour_of,
                                move_target, named_cubes, tilt_deg)

GRASP_MIN_Z = 0.10
MOVE_TOL = 0.02
REST_TOL = 0.005
TILT_MAX_DEG = 10.0
FINGERS = ('panda_leftfinger', 'panda_rightfinger')
FAILURE_TAGS = ('wrong object', 'wrong verb', 'wrong direction', 'wrong base', 'short',
                'nothing moved', 'swapped')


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
        base = named_cubes(task)[1]
        cube(scene, base)
    return Goal(sentence=task.sentence, moved=task.noun, target=target, base=base)


def judge(goal, final_scene):
    """Return (success, reason) for a ``Goal`` on the final scene dict."""
    ok, reason = _judge(goal, final_scene)
    if not ok and goal.base is not None and colour_of(goal.base) == goal.moved:
        # put Y on Y: Y2 on Y is the sentence too (the cubes look the same).
        if _judge(Goal(goal.sentence, goal.base, None, goal.moved), final_scene)[0]:
            return True, f'stacked ({goal.base} on {goal.moved})'
    return ok, reason


def _judge(goal, final_scene):
    task = parse(goal.sentence)
    c = cube(final_scene, goal.moved)
    p = np.array(c['position'])
    touching = set(c['touching'])
    tilt = tilt_deg(c['orientation'])
    half = CUBE_SIZE / 2
    if task.action == 'grasp':
        if p[2] < GRASP_MIN_Z:
            return False, f'{goal.moved} at {p[2]:.3f} m, below {GRASP_MIN_Z} m'
        if not set(FINGERS) <= touching:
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


def _held(c):
    """Return whether a cube dict touches both fingers (the grasp test's hold)."""
    return set(FINGERS) <= set(c['touching'])


def _below(c, cubes):
    """Return the ids of the cubes that cube dict ``c`` rests on ({id: cube dict})."""
    return [o for o in c['touching'] if o in cubes
            and c['position'][2] - cubes[o]['position'][2] > CUBE_SIZE / 2]


def _cm(metres):
    return f'{metres * 100:.1f} cm'


def failure_tag(goal, scene_before, scene_after):
    """Return (tag, reason): how an attempt at ``goal`` failed (see the module docstring).

    ``scene_before``: the scene the attempt started in (the one ``task_goal`` read),
    ``scene_after``: its final scene.  ``tag`` is one of ``FAILURE_TAGS``, or None when
    ``judge`` calls the attempt a success (``reason`` then is the judge's).
    """
    ok, why = judge(goal, scene_after)
    if ok:
        return None, why
    task = parse(goal.sentence)
    start = {c['id']: np.array(c['position']) for c in scene_before['cubes']}
    end = {c['id']: c for c in scene_after['cubes'] if c['id'] in start}
    shift = {cid: float(np.linalg.norm(np.array(c['position']) - start[cid]))
             for cid, c in end.items()}
    held = sorted((cid for cid, c in end.items() if _held(c)), key=lambda cid: -shift[cid])
    most = max(shift, key=shift.get)
    if held:
        acted, how = held[0], f'{held[0]} is held'
    elif shift[most] > MOVE_TOL:
        acted, how = most, f'{most} moved most ({_cm(shift[most])})'
    else:
        return 'nothing moved', (f'no cube moved more than {_cm(MOVE_TOL)} ({most}: '
                                 f'{_cm(shift[most])}) and none is held')
    if acted == goal.base and colour_of(acted) == goal.moved:
        goal = Goal(goal.sentence, acted, None, goal.moved)     # put Y on Y: the other Y carried
        why = _judge(goal, scene_after)[1]
    c = end[acted]
    below = _below(c, end)
    if acted != goal.moved:
        if acted == goal.base and goal.moved in below:
            return 'swapped', f'{acted} put on {goal.moved} instead of {goal.moved} on {acted}'
        return 'wrong object', f'{how}, not {goal.moved}'
    p, p0 = np.array(c['position']), start[acted]
    d = p[:2] - p0[:2]
    dist = float(np.hypot(*d))
    way = max(DIRECTION_VECTORS, key=lambda k: float(np.dot(DIRECTION_VECTORS[k], d)))

    def nearer_move_target(than):
        """Whether the cube is nearer where moving it ``way`` puts it than to ``than`` (x, y)."""
        to_target = np.hypot(*(p[:2] - np.array(move_target(p0[:2], way))))
        return to_target < np.hypot(*(p[:2] - np.asarray(than)[:2]))
    went = f'{acted} went {_cm(dist)} {way}'
    asked = {'grasp': 'grasped', 'move': f'moved {task.direction}',
             'put': f'put on {goal.base}'}[task.action]
    if _held(c):
        if dist <= MOVE_TOL and task.action != 'grasp':
            return 'wrong verb', f'{acted} grasped and held in place instead of {asked}'
        if task.action == 'move' and way != task.direction:
            return 'wrong direction', f'{went} (still held), not {task.direction}'
        return 'short', f'{acted} still held ({why})' if task.action != 'grasp' else why
    if below:
        if task.action != 'put':
            return 'wrong verb', f'{acted} put on {below[0]} instead of {asked}'
        if below[0] != goal.base:
            return 'wrong base', f'{acted} put on {below[0]}, not on {goal.base}'
        return 'short', why
    if task.action == 'move':
        if dist > MOVE_TOL and way != task.direction:
            return 'wrong direction', f'{went}, not {task.direction}'
        return 'short', f'{went}: {why}' if dist > MOVE_TOL else why
    if task.action == 'grasp':
        if nearer_move_target(p0):
            return 'wrong verb', f'{went} on the table instead of grasped'
        return 'short', f'{acted} not held at the end (left {_cm(dist)} from its start): {why}'
    if nearer_move_target(p0) and nearer_move_target(end[goal.base]['position']):
        return 'wrong verb', f'{went} on the table instead of put on {goal.base}'
    return 'short', f'{acted} left on the table {_cm(dist)} from its start: {why}'
