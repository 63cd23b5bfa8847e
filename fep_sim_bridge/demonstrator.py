"""The scripted demonstrator: a joint trajectory for each of the 40 tasks by inverse kinematics.

``ScriptedPlanner.plan(task, scene)`` turns a sentence and the scene dict of ``/sim/scene`` (see
``core.episode``) into a ``ScriptedPlan``: times and the 6 joint positions in ``JOINT_NAMES``
order.  The same plan runs offline (``ArmSim.follow``) and live (sent to ``sim_node`` on
``/arm_controller/joint_trajectory``), so both give the same motion.  The planner owns its own
DIRECT PyBullet connection holding a kinematic copy of the arm (no physics), used for inverse
kinematics only.

The motion: the grasp point (``panda_grasptarget``, between the fingertips) follows straight
Cartesian segments with minimum-jerk timing, pointing straight down with the fingers closing
along y (cubes are axis-aligned); inverse kinematics every 1 / ``POINT_RATE_HZ`` s gives the
trajectory's points.  The cube is held by friction alone: the fingers are driven towards
closed with ``GRIP_FORCE``.  Phases (seconds for the default T = 50, i.e. 4.9 s)::

    reach 1.1 | descend 0.5 | close 0.4 | lift 0.6          -> grasp ends here (2.6 s)
    carry 0.8 | lower 0.5 | open 0.3 | retreat 0.4 | hold   -> move / put end at 4.9 s

The T-frame rule: every demo lasts exactly ``episode_duration(T)`` = (T - 1) / 10 Hz seconds,
so it becomes exactly T frames at the data rate.  Tasks that finish earlier (grasp) hold their
final pose until the end.  For another T every phase is scaled by the same factor
duration / 4.9 s (so T = 50 is the reference speed; much smaller T makes the arm faster).

Its success test is ``fep_sim_bridge.success`` (``judge`` of the plan's ``goal``), which judges
any motion of the arm, this planner's or the model's.  (The model's own planner is
``fep_language_robot.inference.Planner``.)
"""

from dataclasses import dataclass, field

import numpy as np

from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES
from fep_language_robot.core.language import parse
from fep_language_robot.core.episode import DEFAULT_T, cube, episode_duration
# PyBullet comes through sim, which imports it with its start-up banner silenced.
from fep_sim_bridge.sim import (ARM_JOINTS, CUBE_SIZE, GRASP_LINK, GRIPPER_OPEN, HOME,
                                PHYSICS_HZ, Trajectory, bullet_client, panda_urdf, pybullet,
                                quiet_stdout)
from fep_sim_bridge.success import Goal, judge, task_goal

POINT_RATE_HZ = 40.0
# Phases: (name, seconds at the reference duration).
PHASES = (('reach', 1.1), ('descend', 0.5), ('close', 0.4), ('lift', 0.6), ('carry', 0.8),
          ('lower', 0.5), ('open', 0.3), ('retreat', 0.4), ('hold', 0.3))
GRASP_PHASES = 4
REFERENCE_DURATION = 4.9
# The gripper closes (and opens) over this fraction of its phase, then holds.
GRIPPER_RAMP = 0.6
GRIPPER_CLOSED = 0.0
# Grasp-point heights relative to the cube's centre: gripping, and above it on the approach.
GRIP_OFFSET = 0.005
APPROACH_HEIGHT = 0.10
# Where a held cube's centre is carried (m above the table) and how high it is let go above its
# resting place.
CARRY_Z = 0.15
DROP_HEIGHT = 0.004
RETREAT_HEIGHT = 0.10
# The hand points straight down, the fingers close along the world's y axis.
DOWN = pybullet.getQuaternionFromEuler([np.pi, 0.0, 0.0])
IK_ITERATIONS = 100
IK_REFINES = 8
IK_TOLERANCE = 1e-4


class PlanError(ValueError):
    """A task the demonstrator cannot plan in this scene; the message says why."""


@dataclass
class ScriptedPlan:
    """A demo's joint trajectory and what regenerates and judges it."""

    sentence: str
    seed: int
    grid: str
    cells: dict
    T: int
    times: np.ndarray                 # (N,) seconds from the start
    positions: np.ndarray             # (N, 6) in JOINT_NAMES order
    goal: Goal                        # what the task asks of the scene (``success``)
    phases: list = field(default_factory=list)   # (name, start s, end s)

    @property
    def duration(self):
        """Seconds from the first to the last point."""
        return float(self.times[-1])

    def trajectory(self):
        """Return the plan as a ``sim.Trajectory`` of all six joints."""
        return Trajectory(JOINT_NAMES, self.times, self.positions)


def min_jerk(s):
    """Minimum-jerk time scaling of s in [0, 1]."""
    return s * s * s * (10 - 15 * s + 6 * s * s)


def phase_table(action, duration):
    """Return [(name, start, end)] of the phases of ``action`` scaled to ``duration``."""
    scale = duration / REFERENCE_DURATION
    phases = PHASES[:GRASP_PHASES] if action == 'grasp' else PHASES
    out, t = [], 0.0
    for name, d in phases:
        out.append((name, t * scale, (t + d) * scale))
        t += d
    return out


class ScriptedPlanner:
    """The demonstrator's planner: inverse kinematics on a kinematic copy of the arm.

    It owns its own DIRECT PyBullet connection (no physics).
    """

    def __init__(self):
        with quiet_stdout():
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
            self.robot = self.client.loadURDF(panda_urdf(), useFixedBase=True)
        c = self.client
        joints = {}
        self.movable = []
        for j in range(c.getNumJoints(self.robot)):
            info = c.getJointInfo(self.robot, j)
            joints[info[1].decode()] = j
            if info[12].decode() == GRASP_LINK:
                self.grasp_link = j
            if info[2] != pybullet.JOINT_FIXED:
                self.movable.append(info[1].decode())
        self.joints = joints
        self.arm_slots = [self.movable.index(n) for n in ARM_JOINTS]
        self.home_point = self.fk(HOME[:5])

    def close(self):
        """Disconnect from PyBullet."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def _set(self, arm_q):
        for name, q in zip(ARM_JOINTS, arm_q):
            self.client.resetJointState(self.robot, self.joints[name], float(q))

    def fk(self, arm_q):
        """Return the grasp point (x, y, z) for the 5 arm joint angles."""
        self._set(arm_q)
        st = self.client.getLinkState(self.robot, self.grasp_link, computeForwardKinematics=True)
        return np.array(st[4])

    def ik(self, point, seed_q):
        """Return the 5 arm joint angles that put the grasp point at ``point``, pointing down.

        Starts from ``seed_q`` and refines until within ``IK_TOLERANCE``; raises ``PlanError``
        for an unreachable point.
        """
        q = np.asarray(seed_q, dtype=np.float64)
        for _ in range(IK_REFINES):
            err = np.linalg.norm(self.fk(q) - point)
            if err < IK_TOLERANCE:
                return q
            sol = self.client.calculateInverseKinematics(
                self.robot, self.grasp_link, [float(v) for v in point], DOWN,
                maxNumIterations=IK_ITERATIONS, residualThreshold=1e-7)
            q = np.array(sol, dtype=np.float64)[self.arm_slots]
        err = np.linalg.norm(self.fk(q) - point)
        lo, hi = JOINT_LIMITS[:5, 0], JOINT_LIMITS[:5, 1]
        if err >= IK_TOLERANCE or np.any(q < lo) or np.any(q > hi):
            raise PlanError(f'grasp point {np.round(point, 3).tolist()} is out of reach '
                            f'(error {err * 1000:.1f} mm)')
        return q

    def waypoints(self, task, scene):
        """Return the grasp point at the end of every phase and the task's ``Goal``."""
        goal = task_goal(task, scene)
        src = np.array(cube(scene, goal.moved)['position'])
        half = CUBE_SIZE / 2
        above = src + [0, 0, APPROACH_HEIGHT]
        grip = src + [0, 0, GRIP_OFFSET]
        carried = np.array([src[0], src[1], CARRY_Z + GRIP_OFFSET])
        if task.action == 'move':
            rest = np.array([goal.target[0], goal.target[1], half])
        elif task.action == 'put':
            rest = np.array(cube(scene, goal.base)['position']) + [0, 0, CUBE_SIZE]
        else:
            rest = None
        points = {'reach': above, 'descend': grip, 'close': grip, 'lift': carried}
        if rest is not None:
            release = rest + [0, 0, GRIP_OFFSET + DROP_HEIGHT]
            points.update({'carry': np.array([rest[0], rest[1], carried[2]]), 'lower': release,
                           'open': release, 'retreat': release + [0, 0, RETREAT_HEIGHT]})
            points['hold'] = points['retreat']
        return points, goal

    def plan(self, task, scene, T=DEFAULT_T):
        """Plan ``task`` (sentence or ``Task``) in ``scene`` (a scene dict), starting at HOME.

        Raises ``PlanError`` when the scene lacks a cube or a point is out of reach.
        """
        task = parse(task)
        try:
            points, goal = self.waypoints(task, scene)
        except KeyError as e:
            raise PlanError(str(e.args[0]))
        duration = episode_duration(T)
        phases = phase_table(task.action, duration)
        n = int(round(duration * POINT_RATE_HZ))
        times = np.linspace(0.0, duration, n + 1)
        q = np.array(HOME[:5], dtype=np.float64)
        positions = np.empty((len(times), len(JOINT_NAMES)))
        starts = [self.home_point] + [points[name] for name, _, _ in phases[:-1]]
        for k, t in enumerate(times):
            i = next((i for i, (_, a, b) in enumerate(phases) if t < b), len(phases) - 1)
            name, a, b = phases[i]
            s = min(1.0, max(0.0, (t - a) / (b - a)))
            point = starts[i] + min_jerk(s) * (points[name] - starts[i])
            q = self.ik(point, q)
            positions[k, :5] = q
            positions[k, 5] = gripper_at(name, s)
        return ScriptedPlan(sentence=task.sentence, seed=scene['seed'], grid=scene['grid'],
                            cells={c['id']: list(c['cell']) for c in scene['cubes']}, T=int(T),
                            times=times, positions=positions, goal=goal, phases=phases)


def gripper_at(phase, s):
    """Return the gripper command during ``phase`` at progress ``s`` in [0, 1]."""
    ramp = min(1.0, s / GRIPPER_RAMP)
    if phase in ('reach', 'descend'):
        return GRIPPER_OPEN
    if phase == 'close':
        return GRIPPER_OPEN + ramp * (GRIPPER_CLOSED - GRIPPER_OPEN)
    if phase == 'open':
        return GRIPPER_CLOSED + ramp * (GRIPPER_OPEN - GRIPPER_CLOSED)
    if phase in ('retreat', 'hold'):
        return GRIPPER_OPEN
    return GRIPPER_CLOSED


def run_offline(sim, planner, sentence, seed, grid, T=DEFAULT_T, settle_steps=0, on_tick=None,
                tick_steps=None):
    """Lay out, plan and execute one demo in ``sim`` directly; return (plan, success, reason).

    ``on_tick(k)`` is called after the k-th tick of ``tick_steps`` physics steps (k = 0 before
    the first step) when given; the demo runs for exactly the plan's duration.
    """
    sim.reset(seed, grid, sentence)
    sim.step(settle_steps)
    plan = planner.plan(sentence, sim.scene(), T)
    sim.follow(plan.trajectory())
    total = int(round(plan.duration * PHYSICS_HZ))
    tick_steps = tick_steps or total
    if on_tick:
        on_tick(0)
    done, k = 0, 0
    while done < total:
        n = min(tick_steps, total - done)
        sim.step(n)
        done += n
        k += 1
        if on_tick:
            on_tick(k)
    ok, reason = judge(plan.goal, sim.scene())
    return plan, ok, reason
