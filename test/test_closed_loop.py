"""Replanning during execution, on the shipped model in the simulator (no ROS)."""

import numpy as np
import pytest

from fep_language_robot.closed_loop import execute_closed_loop, perturb_scene
from fep_language_robot.evaluate import observe_start
from fep_language_robot.inference import Planner, resize_frames
from fep_sim_bridge.sim import ArmSim


@pytest.fixture(scope='module')
def loop():
    planner = Planner(None, device='cpu')       # the shipped checkpoint
    sim = ArmSim()
    yield planner, sim
    sim.close()


@pytest.mark.timeout(300)
def test_replan_keeps_the_observed_past_and_plans_the_rest(loop):
    planner, sim = loop
    f0, q0 = observe_start(sim, 'grasp blue .', 2, 'test')
    plan = planner.plan(['grasp blue .'], f0[None], q0[None])[0]
    assert plan.observed == 1 and plan.latents[0].shape == (planner.T - 1, planner.cfg.z_dim)
    frames, joints = [f0], [q0]
    from fep_language_robot.closed_loop import _follow
    _follow(sim, plan.joints, plan.dt)
    for _ in range(6):
        sim.step(24)
        frames.append(sim.render())
        joints.append(sim.joint_state()[0])
    new = planner.replan(plan, np.stack(frames), np.stack(joints), iterations=2)
    assert new.joints.shape == plan.joints.shape and new.frames.shape == plan.frames.shape
    assert new.observed == 7 and new.iterations <= 2 and np.isfinite(new.loss)
    np.testing.assert_array_equal(new.joints[:7], np.stack(joints))
    np.testing.assert_array_equal(new.frames[:7],    # at the model's frame size
                                  resize_frames(np.stack(frames), planner.image_size))
    assert set(new.terms) == {'vision', 'joints', 'language', 'binding', 'kl'}
    # The remainder goes on from where the arm is (a small step), not from the plan's start.
    assert np.abs(new.joints[7, :5] - new.joints[6, :5]).max() < 0.2
    with pytest.raises(ValueError, match='observed frames'):
        planner.replan(plan, np.stack(frames[:1]), np.stack(joints[:1]))
    with pytest.raises(ValueError, match='past must be one of'):
        planner.replan(plan, np.stack(frames), np.stack(joints), past='dreams')
    # Fed to the rollout as well (not only through its errors), the past changes the future.
    fed = planner.replan(plan, np.stack(frames), np.stack(joints), iterations=1, past='inputs')
    assert fed.observed == 7 and np.abs(fed.joints[7:] - new.joints[7:]).max() > 1e-4


@pytest.mark.timeout(600)
def test_replanning_recovers_a_cube_moved_before_the_grasp(loop):
    """The sentence's cube moved 4.2 cm during the reach: the open-loop plan closes the gripper
    where the cube was; replanning every 0.5 s with the observed past fed to the rollout
    (``past='inputs'``, the pointers reading the latest frame) follows it and grasps it.
    Unperturbed, replanning keeps this plan's success.  (Holds on this scene for the shipped
    checkpoint, on an AMD EPYC; over 9 grasp scenes, red with seeds 0-4 and green with 0, 2-4,
    it recovered 4 and kept 4 unperturbed plans of the 9 that open loop kept:
    docs/experiments.md.)
    """
    planner, sim = loop
    sentence, seed = 'grasp green .', 3
    f0, q0 = observe_start(sim, sentence, seed, 'test')
    plan = planner.plan([sentence], f0[None], q0[None])[0]
    results = {}
    for perturb, every in (('cube', 0), ('cube', 5), ('none', 5)):
        observe_start(sim, sentence, seed, 'test')
        results[perturb, every] = r = execute_closed_loop(sim, planner, plan, perturb, every,
                                                          seed, past='inputs')
        assert r['replans'] == (0 if not every else r['replans']) and len(r['cycle_seconds']) \
            == r['replans']
    assert not results['cube', 0]['success'], results
    assert results['cube', 0]['perturbation'] == results['cube', 5]['perturbation']
    assert results['cube', 5]['success'] and results['cube', 5]['replans'] >= 5, results
    assert results['none', 5]['success'], results
    with pytest.raises(ValueError, match='unknown perturbation'):
        perturb_scene(sim, sentence, 'wind', 0)
