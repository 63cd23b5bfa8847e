"""The scripted demonstrator: every cell succeeds, the T-frame rule, and failures are caught."""

import numpy as np
import pytest

from fep_language_robot.joints import JOINT_LIMITS
from fep_language_robot.language import ALL_TASKS
from fep_sim_bridge.demonstrator import (GRASP_MIN_Z, PlanError, Planner, judge, phase_table,
                                         run_offline)
from fep_sim_bridge.episode import episode_duration
from fep_sim_bridge.sim import HOME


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
        ok, reason = judge(plan, scene)           # the arm never moved
        assert not ok and reason
    plan = planner.plan('grasp red', scene)
    assert str(GRASP_MIN_Z) in judge(plan, scene)[1]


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
    other = Planner()
    try:
        b = other.plan('put yellow on green', sim.scene())
    finally:
        other.close()
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.times, b.times)
