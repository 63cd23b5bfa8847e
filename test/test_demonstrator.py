"""The scripted demonstrator: every cell succeeds, the T-frame rule, failures are caught, and
the success test's thresholds one at a time."""

import numpy as np
import pytest

from fep_language_robot.core.episode import episode_duration
from fep_language_robot.core.joints import JOINT_LIMITS
from fep_language_robot.core.language import ALL_TASKS
from fep_sim_bridge.demonstrator import PlanError, ScriptedPlanner, phase_table, run_offline
from fep_sim_bridge.sim import CUBE_SIZE, HOME, MOVE_DISTANCE
from fep_sim_bridge.success import (GRASP_MIN_Z, MOVE_TOL, REST_TOL, TILT_MAX_DEG, Goal, judge,
                                    task_goal)


@pytest.mark.slow
@pytest.mark.timeout(400)
@pytest.mark.parametrize('grid', ['train', 'test'])
def test_demonstrator_succeeds_on_every_cell_for_seeds_0_to_2(sim, planner, grid):
    failures = []
    for seed in range(3):
        for task in ALL_TASKS:
            plan, ok, reason = run_offline(sim, planner, task.sentence, seed, grid)
            if not ok:
                failures.append(f'{task.sentence} seed {seed}: {reason}')
    assert not failures, '\n'.join(failures)


def test_plans_last_exactly_T_frames_and_short_tasks_hold(sim, planner):
    sim.reset(0, 'train', 'grasp red')
    scene = sim.scene()
    for T in (50, 30):
        plan = planner.plan('grasp red', scene, T)
        assert plan.duration == pytest.approx(episode_duration(T)) == pytest.approx((T - 1) / 10)
        assert np.allclose(plan.positions[0], HOME)
        assert np.all(plan.positions >= JOINT_LIMITS[:, 0]) and np.all(
            plan.positions <= JOINT_LIMITS[:, 1])
        end_of_motion = phase_table('grasp', plan.duration)[-1][2]
        held = plan.times >= end_of_motion
        assert held.sum() > 10 and np.allclose(plan.positions[held], plan.positions[-1])
    move = planner.plan('move red left', sim.reset(0, 'train', 'move red left') and sim.scene())
    assert phase_table('move', move.duration)[-1][2] == pytest.approx(move.duration)


def test_judge_rejects_a_demo_that_did_not_happen(sim, planner):
    for sentence in ('grasp red', 'move red left', 'put red on blue', 'put blue on blue'):
        sim.reset(2, 'train', sentence)
        sim.step(10)
        scene = sim.scene()
        plan = planner.plan(sentence, scene)
        ok, reason = judge(plan.goal, scene)      # the arm never moved
        assert not ok and reason
    plan = planner.plan('grasp red', scene)
    assert str(GRASP_MIN_Z) in judge(plan.goal, scene)[1]


def test_goal_comes_from_the_sentence_and_the_scene(sim):
    # No planner: the goal is read off the start scene (what demo and evaluate judge with).
    sim.reset(1, 'train', 'put blue on blue')
    scene = sim.scene()
    red = next(c for c in scene['cubes'] if c['id'] == 'red')['position']
    assert task_goal('move red left', scene) == Goal('move red left .', 'red',
                                                     (red[0], red[1] + MOVE_DISTANCE))
    assert task_goal('put blue on blue', scene) == Goal('put blue on blue .', 'blue', None,
                                                        'blue2')
    assert task_goal('grasp red', scene) == Goal('grasp red .', 'red')
    with pytest.raises(KeyError, match='no cube "green2"'):
        task_goal('put green on green', scene)


def test_plan_errors_name_the_problem(sim, planner):
    sim.reset(0, 'train', 'grasp red')
    scene = sim.scene()
    with pytest.raises(PlanError, match='no cube "green2"'):
        planner.plan('put green on green', scene)
    far = dict(scene, cubes=[dict(c, position=[1.5, 0.0, 0.025]) for c in scene['cubes']])
    with pytest.raises(PlanError, match='out of reach'):
        planner.plan('grasp red', far)


def test_same_scene_gives_the_same_plan(sim, planner):
    sim.reset(3, 'test', 'put yellow on green')
    a = planner.plan('put yellow on green', sim.scene())
    other = ScriptedPlanner()
    try:
        b = other.plan('put yellow on green', sim.scene())
    finally:
        other.close()
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.times, b.times)


# -- the success test's thresholds, one at a time, on hand-made final scenes -------------------

HALF = CUBE_SIZE / 2
BASE_XY = (0.50, 0.10)
TARGET_XY = (0.45, -0.05)
LEVEL = [0.0, 0.0, 0.0, 1.0]
HELD = ['panda_leftfinger', 'panda_rightfinger']


def tilted(deg):
    """Return the quaternion of a turn of ``deg`` degrees about the x axis."""
    a = np.radians(deg) / 2
    return [float(np.sin(a)), 0.0, 0.0, float(np.cos(a))]


def final_scene(position, orientation=LEVEL, touching=('table',)):
    """A final scene: red (the moved cube) where given, blue (a base) resting at BASE_XY."""
    cubes = [{'id': 'red', 'colour': 'red', 'cell': [0, 0], 'position': list(position),
              'orientation': list(orientation), 'touching': sorted(touching)},
             {'id': 'blue', 'colour': 'blue', 'cell': [1, 1],
              'position': [BASE_XY[0], BASE_XY[1], HALF], 'orientation': LEVEL,
              'touching': ['table']}]
    return {'seed': 0, 'grid': 'train', 'grid_size': 10, 'task': None, 'time': 4.9,
            'cubes': cubes}


def hand_goal(sentence):
    """The goal ``judge`` reads: the sentence, the moved cube, target and base."""
    verb = sentence.split()[0]
    return Goal(sentence=sentence, moved='red', target=TARGET_XY if verb == 'move' else None,
                base='blue' if verb == 'put' else None)


EPS = 1e-4
ON_BLUE = BASE_XY[0], BASE_XY[1], HALF + CUBE_SIZE
THRESHOLD_CASES = [
    # grasp: GRASP_MIN_Z and both fingers
    ('grasp red', (0.4, 0.0, GRASP_MIN_Z + EPS), LEVEL, HELD, True, 'held'),
    ('grasp red', (0.4, 0.0, GRASP_MIN_Z - EPS), LEVEL, HELD, False, f'below {GRASP_MIN_Z}'),
    ('grasp red', (0.4, 0.0, 0.15), LEVEL, HELD[:1], False, 'not held by both fingers'),
    ('grasp red', (0.4, 0.0, 0.15), LEVEL, HELD[1:], False, 'not held by both fingers'),
    # move: MOVE_TOL from the target, REST_TOL of resting height, on the table, TILT_MAX_DEG,
    # released
    ('move red left', (TARGET_XY[0] + MOVE_TOL - EPS, TARGET_XY[1], HALF), LEVEL, ['table'],
     True, 'moved'),
    ('move red left', (TARGET_XY[0], TARGET_XY[1] - MOVE_TOL - EPS, HALF), LEVEL, ['table'],
     False, 'from its target'),
    ('move red left', (*TARGET_XY, HALF + REST_TOL - EPS), LEVEL, ['table'], True, 'moved'),
    ('move red left', (*TARGET_XY, HALF + REST_TOL + EPS), LEVEL, ['table'], False,
     'not resting on the table'),
    ('move red left', (*TARGET_XY, HALF), LEVEL, ['blue'], False, 'not resting on the table'),
    ('move red left', (*TARGET_XY, HALF), tilted(TILT_MAX_DEG - 0.1), ['table'], True, 'moved'),
    ('move red left', (*TARGET_XY, HALF), tilted(TILT_MAX_DEG + 0.1), ['table'], False,
     'tilted'),
    ('move red left', (*TARGET_XY, HALF), LEVEL, ['panda_leftfinger', 'table'], False,
     'still touches the hand'),
    ('move red left', (*TARGET_XY, HALF), LEVEL, ['panda_hand', 'table'], False,
     'still touches the hand'),
    # put: MOVE_TOL off the base, REST_TOL of one cube above it, TILT_MAX_DEG, released
    ('put red on blue', (ON_BLUE[0] + MOVE_TOL - EPS, *ON_BLUE[1:]), LEVEL, ['blue'], True,
     'stacked'),
    ('put red on blue', (ON_BLUE[0] + MOVE_TOL + EPS, *ON_BLUE[1:]), LEVEL, ['blue'], False,
     'off blue'),
    ('put red on blue', (*ON_BLUE[:2], ON_BLUE[2] - REST_TOL + EPS), LEVEL, ['blue'], True,
     'stacked'),
    ('put red on blue', (*ON_BLUE[:2], ON_BLUE[2] - REST_TOL - EPS), LEVEL, ['blue'], False,
     'not resting on blue'),
    ('put red on blue', ON_BLUE, tilted(TILT_MAX_DEG - 0.1), ['blue'], True, 'stacked'),
    ('put red on blue', ON_BLUE, tilted(TILT_MAX_DEG + 0.1), ['blue'], False, 'tilted'),
    ('put red on blue', ON_BLUE, LEVEL, ['blue', 'panda_rightfinger'], False,
     'still touches the hand'),
]


@pytest.mark.parametrize('sentence, position, orientation, touching, ok, reason',
                         THRESHOLD_CASES)
def test_success_thresholds_one_at_a_time(sentence, position, orientation, touching, ok,
                                          reason):
    got, why = judge(hand_goal(sentence), final_scene(position, orientation, touching))
    assert got is ok and reason in why, why
