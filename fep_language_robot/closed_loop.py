"""Executing a plan in the simulator with perturbations and replanning (no ROS).

``execute_closed_loop`` runs a ``Plan`` from the scene's first observation in an ``ArmSim``,
step by step at the plan's rate (0.1 s), recording the camera and the joint state at each
instant.  A perturbation happens once, ``PERTURB_STEP`` instants in (0.8 s: during the reach,
before the gripper descends at 1.1 s and closes at 1.6-2.0 s):

- ``cube``: the sentence's cube is moved ``CUBE_SHIFT`` (3-5 cm, a direction and distance drawn
  from the episode's seed) and left at rest;
- ``arm``: the arm's joints are pushed ``ARM_PUSH`` radians off their path (the position
  controller then pulls them back to the trajectory).

With ``replan_every`` k > 0, from the perturbation on (or from the start without one), every k
instants the planner replans from everything observed so far (``Planner.replan``, warm-started
from the plan being executed) and the arm follows the new remainder from now, as a trajectory
controller replaces a running trajectory (``past``: how the observations enter the replan,
``Planner.replan``).  The simulation waits while the planner works (the
time a cycle takes is measured and returned, not simulated).  The success test's goal is taken
from the scene after the perturbation: "move red left" means left of where red is now.
"""

import time

import numpy as np

from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import parse
from fep_language_robot.inference import DEFAULT_REPLAN_PAST
from fep_sim_bridge.sim import PHYSICS_HZ, Trajectory, TrajectoryError
from fep_sim_bridge.success import judge, task_goal

PERTURBATIONS = ('none', 'cube', 'arm')
PERTURB_STEP = 8
CUBE_SHIFT = (0.03, 0.05)         # metres, drawn uniformly
ARM_PUSH = 0.15                   # radians on each of the 5 arm joints, signs drawn
SETTLE_S = 0.5                    # after the last point, before judging


def _follow(sim, joints, dt):
    """Make the arm follow ``joints`` (n, J) from now, one point every ``dt``."""
    sim.follow(Trajectory(JOINT_NAMES, np.arange(len(joints)) * dt, joints))


def perturb_scene(sim, sentence, kind, seed):
    """Apply one perturbation of ``kind`` to the running scene; return what was done."""
    rng = np.random.default_rng([int(seed), 7])
    if kind == 'cube':
        noun = parse(sentence).noun
        angle = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(*CUBE_SHIFT)
        sim.move_cube(noun, dist * np.cos(angle), dist * np.sin(angle))
        return f'{noun} moved {100 * dist:.1f} cm'
    if kind == 'arm':
        push = ARM_PUSH * rng.choice([-1.0, 1.0], size=5)
        sim.push_arm(push)
        return f'arm pushed {np.round(push, 2).tolist()} rad'
    if kind != 'none':
        raise ValueError(f'unknown perturbation "{kind}", expected one of '
                         f'{", ".join(PERTURBATIONS)}')
    return 'none'


def execute_closed_loop(sim, planner, plan, perturb='none', replan_every=0, seed=0,
                        at=PERTURB_STEP, past=DEFAULT_REPLAN_PAST):
    """Execute ``plan`` from the current state with a perturbation and replanning.

    The scene must be at the plan's first observation (``evaluate.observe_start``).  Return a
    dict: success, reason, what the perturbation did, the number of replans, the seconds of
    each replanning cycle, the ``goal`` judged (taken after the perturbation) and
    ``scene_start``, the scene it was taken from (for ``success.failure_tag``).
    """
    if perturb not in PERTURBATIONS:
        raise ValueError(f'unknown perturbation "{perturb}", expected one of '
                         f'{", ".join(PERTURBATIONS)}')
    start = sim.scene()
    goal = task_goal(plan.sentence, start)
    try:
        _follow(sim, plan.joints, plan.dt)
    except TrajectoryError as e:
        return {'success': False, 'reason': f'not executable: {e}', 'perturbation': None,
                'replans': 0, 'cycle_seconds': [], 'goal': goal, 'scene_start': start}
    frames, joints = [sim.render()], [sim.joint_state()[0]]
    steps = int(round(plan.dt * PHYSICS_HZ))
    first = at if perturb != 'none' else 1
    done, cycles = None, []
    for k in range(1, len(plan.joints)):
        sim.step(steps)
        if k == at and perturb != 'none':
            done = perturb_scene(sim, plan.sentence, perturb, seed)
            start = sim.scene()
            goal = task_goal(plan.sentence, start)
        frames.append(sim.render())
        joints.append(sim.joint_state()[0])
        # Replan while at least two points are left to plan (the model's last steps).
        if replan_every and k >= first and (k - first) % replan_every == 0 \
                and k + 1 < planner.cfg.steps:
            t = time.perf_counter()
            plan = planner.replan(plan, np.stack(frames), np.stack(joints), past=past)
            cycles.append(round(time.perf_counter() - t, 3))
            try:
                _follow(sim, plan.joints[k:], plan.dt)
            except TrajectoryError as e:
                return {'success': False, 'reason': f'replan not executable: {e}',
                        'perturbation': done, 'replans': len(cycles),
                        'cycle_seconds': cycles, 'goal': goal, 'scene_start': start}
    sim.step(int(round(SETTLE_S * PHYSICS_HZ)))
    ok, reason = judge(goal, sim.scene())
    return {'success': bool(ok), 'reason': reason, 'perturbation': done,
            'replans': len(cycles), 'cycle_seconds': cycles, 'goal': goal,
            'scene_start': start}
