"""The PyBullet scene: a 5-DOF Franka Panda, a table and 5 cm cubes, stepped at a fixed rate.

``ArmSim`` is plain Python (no ROS).  It owns one DIRECT PyBullet connection; every call must
come from the thread that created it (a PyBullet connection is not thread-safe).

The robot's frame (the one place where directions are defined)
    The Panda's base stands at the origin on the table top (z = 0) and faces +x.
    ``front`` is +x (away from the robot), ``back`` is -x (towards it), ``left`` is +y (the
    robot's left when it faces front) and ``right`` is -y.  The camera stands in front of the
    robot looking back at it, so the robot's left appears on the image's right.

The arm
    ``franka_panda/panda.urdf`` from ``pybullet_data`` in a generated copy (written to a cache
    directory, never into the repository) in which ``panda_joint3`` and ``panda_joint5`` are
    fixed (5 rotary joints + the gripper, as in the paper) and the visuals are the collision
    meshes (3.4k instead of 100k triangles, 10x faster TinyRenderer images).

The gripper (``core.episode.GRIPPER_SEMANTICS``)
    Coupled and symmetric like the real Panda hand: a gear constraint (ratio -1, PyBullet's
    own Panda example) ties ``panda_finger_joint2`` to ``panda_finger_joint1`` and both finger
    motors get the same target with ``GRIP_FORCE``, so a held cube stays centred (the fingers
    differ by about 0.03 mm while carrying one).  The gripper value, ``panda_finger_joint1`` in
    ``JOINT_NAMES``, is the *commanded* opening of each finger (0 closed .. 0.04 m open): what
    the trajectory asked for, not where the fingers stopped.  Closed on a cube the fingers
    stop at 0.025 m while the command stays 0, and it is the command that squeezes: replaying
    the recorded value through a position controller (``follow``) grips the cube again,
    whereas replaying the measured 0.025 m would hold it with no force.  ``joint_state``
    reports it, so a recording and a replay carry the same value; the fingers' measured
    positions are ``finger_positions``.

Scenes
    All five colours in every scene, plus a second cube of colour Y for ``put Y on Y``.  Cube
    centres lie on the cell centres of a 10x10 grid (``train``) or an 8x8 grid (``test``) over
    the same workspace ``WORKSPACE``, so test positions are never training positions.  Cubes are
    axis-aligned, at least ``MIN_SPACING`` apart, and a ``move`` task's target (``MOVE_DISTANCE``
    along the direction) lies inside the workspace and ``MIN_SPACING`` from every other cube.

Scenes shared by sentences (``layout``)
    A scene seed's five cubes do not depend on the task: draw k of seed s places them from
    ``numpy.random.default_rng([s, k])``, and a task gets the first draw k = 0, 1, ... that it
    fits (``task_fits``: a move's target free and inside the workspace; ``put Y on Y`` adds its
    second Y cube on a free cell, from its own generator, so the five cubes stay the same).
    Every grasp and every ``put X on Y`` fits draw 0, a move fits it in about half the seeds:
    all the tasks that fit draw 0 of a seed see the same five cubes (``shares_scene``), so that
    only the sentence tells them apart.

Determinism
    ``reset`` clears the whole simulation and rebuilds it, and time advances only in fixed
    240 Hz steps (never wall-clock time), so the same (seed, grid, task) and the same commands
    give bit-identical joint angles and images, in any process and after any history.
"""

import contextlib
import ctypes
import hashlib
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def quiet_stdout(fds=(1,)):
    """Silence C-level prints to file descriptors ``fds`` (PyBullet writes to 1, its banner to 2).

    The C library's buffers are flushed before the descriptors are restored, so nothing leaks.
    """
    libc = ctypes.CDLL(None)
    saved = []
    try:
        with open(os.devnull, 'w') as null:
            libc.fflush(None)
            for fd in fds:
                saved.append((fd, os.dup(fd)))
                os.dup2(null.fileno(), fd)
            yield
    finally:
        libc.fflush(None)
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


with quiet_stdout((1, 2)):
    import pybullet
import pybullet_data  # noqa: E402
from pybullet_utils import bullet_client  # noqa: E402

from fep_language_robot.core.atomic import write_text  # noqa: E402
from fep_language_robot.core.episode import GRIDS, scene_changed, scene_dict  # noqa: E402
from fep_language_robot.core.joints import JOINT_LIMITS, JOINT_NAMES  # noqa: E402
from fep_language_robot.core.language import NOUNS, parse  # noqa: E402

PHYSICS_HZ = 240
SOLVER_ITERATIONS = 50
GRAVITY = -9.81

# Table: a box whose top is z = 0; the robot stands on it at the origin.
TABLE_HALF_EXTENTS = (0.6, 0.6, 0.025)
TABLE_CENTRE = (0.35, 0.0, -0.025)
TABLE_RGBA = (0.55, 0.45, 0.35, 1.0)

CUBE_SIZE = 0.05
CUBE_MASS = 0.1
CUBE_FRICTION = 1.0
FINGER_FRICTION = 1.5
COLOUR_RGBA = {'red': (0.9, 0.1, 0.1, 1.0), 'green': (0.1, 0.75, 0.15, 1.0),
               'blue': (0.1, 0.25, 0.95, 1.0), 'purple': (0.6, 0.15, 0.8, 1.0),
               'yellow': (0.95, 0.85, 0.1, 1.0)}
# Cube centres: cell centres of a grid over this rectangle (metres, robot frame).
WORKSPACE = {'x': (0.38, 0.62), 'y': (-0.16, 0.16)}
MIN_SPACING = 0.10
MOVE_DISTANCE = 0.10
DIRECTION_VECTORS = {'front': (1.0, 0.0), 'back': (-1.0, 0.0),
                     'left': (0.0, 1.0), 'right': (0.0, -1.0)}
LAYOUT_TRIES = 1000

# Arm: the joints that stay movable, and the home pose: grasp point at (0.45, 0, 0.25) pointing
# down, fingers open (``panda_joint1..7`` without 3 and 5, then the gripper).
ARM_JOINTS = JOINT_NAMES[:5]
GRIPPER_JOINT = JOINT_NAMES[5]
FINGER_JOINTS = ('panda_finger_joint1', 'panda_finger_joint2')
LOCKED_JOINTS = ('panda_joint3', 'panda_joint5')
HOME = (0.0, -0.1876, -2.495, 2.3074, 0.7854, 0.0375)
GRIPPER_OPEN = 0.0375
GRIP_FORCE = 40.0
# The gear constraint that mirrors finger 2 on finger 1 (PyBullet's Panda example values).
FINGER_GEAR_ERP = 0.1
FINGER_GEAR_FORCE = 50.0
# Position control at the Panda's force limits (N m), from its URDF.
ARM_FORCES = (87.0, 87.0, 87.0, 12.0, 12.0)
GRASP_LINK = 'panda_grasptarget'
HAND_LINKS = ('panda_hand', 'panda_leftfinger', 'panda_rightfinger')

# Camera: fixed, in front of the robot looking back at the workspace.
IMAGE_SIZE = 64
CAMERA_EYE = (1.1, 0.0, 0.8)
CAMERA_TARGET = (0.45, 0.0, 0.15)
CAMERA_UP = (0.0, 0.0, 1.0)
CAMERA_FOV_DEG = 32.0
CAMERA_NEAR, CAMERA_FAR = 0.05, 3.0
LIGHT_DIRECTION = (0.4, -0.3, 1.0)

URDF_CACHE = Path(tempfile.gettempdir()) / 'fep_sim_bridge'


class TrajectoryError(ValueError):
    """A joint trajectory that cannot be executed; the message names the problem."""


def panda_urdf():
    """Return the path of the 5-DOF Panda URDF, generating it in the cache directory once.

    The copy fixes ``LOCKED_JOINTS``, uses the collision meshes as visuals and names meshes by
    absolute path.  It is written atomically under a name that hashes its content.
    """
    src = Path(pybullet_data.getDataPath()) / 'franka_panda' / 'panda.urdf'
    text = src.read_text()
    mesh_dir = (src.parent / 'meshes').as_posix()
    text = text.replace('package://meshes/visual/', 'package://meshes/collision/')
    text = text.replace('package://meshes/', mesh_dir + '/')
    for joint in LOCKED_JOINTS:
        text, n = re.subn(f'<joint name="{joint}" type="revolute">',
                          f'<joint name="{joint}" type="fixed">', text)
        if n != 1:
            raise RuntimeError(f'{src}: joint {joint} not found, cannot lock it')
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = URDF_CACHE / f'panda_5dof_{digest}.urdf'
    if not path.exists():
        URDF_CACHE.mkdir(parents=True, exist_ok=True)
        write_text(path, text)
    return str(path)


def camera_matrices():
    """Return the fixed camera's (view, projection) matrices, as PyBullet's flat 16-tuples."""
    return (pybullet.computeViewMatrix(CAMERA_EYE, CAMERA_TARGET, CAMERA_UP),
            pybullet.computeProjectionMatrixFOV(CAMERA_FOV_DEG, 1.0, CAMERA_NEAR, CAMERA_FAR))


def camera_pixel(xyz):
    """Return the camera image's continuous (column, row) of a world point, in pixels."""
    view, proj = (np.array(m).reshape(4, 4).T for m in camera_matrices())
    p = proj @ view @ np.array([*xyz, 1.0])
    ndc = p[:3] / p[3]
    return ((ndc[0] + 1) / 2 * IMAGE_SIZE, (1 - ndc[1]) / 2 * IMAGE_SIZE)


def grid_axis(n, lo, hi):
    """Cell centres of an n-cell grid axis over [lo, hi]."""
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def grid_positions(grid):
    """Return the (n, n, 2) cell-centre positions (x, y) of the ``train`` or ``test`` grid."""
    if grid not in GRIDS:
        raise ValueError(f'unknown grid "{grid}", expected one of {", ".join(GRIDS)}')
    n = GRIDS[grid]
    xs = grid_axis(n, *WORKSPACE['x'])
    ys = grid_axis(n, *WORKSPACE['y'])
    return np.stack(np.meshgrid(xs, ys, indexing='ij'), axis=-1)


def in_workspace(xy, eps=1e-9):
    """Return whether a point (x, y) lies inside the workspace rectangle."""
    return (WORKSPACE['x'][0] - eps <= xy[0] <= WORKSPACE['x'][1] + eps
            and WORKSPACE['y'][0] - eps <= xy[1] <= WORKSPACE['y'][1] + eps)


def move_target(xy, direction):
    """Return where ``move X direction`` puts a cube that stands at ``xy``."""
    d = DIRECTION_VECTORS[direction]
    return (xy[0] + MOVE_DISTANCE * d[0], xy[1] + MOVE_DISTANCE * d[1])


def colour_of(cube_id):
    """Return the colour of a cube id (``green2`` is the second green cube)."""
    return cube_id.rstrip('2')


def cube_ids(task):
    """Return the cube ids of a scene: the five colours, plus ``Y2`` for ``put Y on Y``."""
    ids = list(NOUNS)
    if task is not None and task.action == 'put' and task.base == task.noun:
        ids.append(task.base + '2')
    return ids


def named_cubes(task):
    """Return the ids of the cubes a task names: its object, then a put's base (``Y2``: Y on Y)."""
    if task.action != 'put':
        return [task.noun]
    return [task.noun, task.base + '2' if task.base == task.noun else task.base]


def twin_scene(task, scene):
    """Return ``scene`` (a dict) with the two cubes of ``put Y on Y`` under each other's ids.

    The two look the same, so the scene is the same scene, and a demonstrator planning in it
    carries the other one (``Y2`` onto ``Y``): the sentence's second demonstration.  Any other
    task's scene is returned as it is.
    """
    task = parse(task)
    if task.action != 'put' or task.base != task.noun:
        return scene
    swap = {task.noun: task.noun + '2', task.noun + '2': task.noun}
    return {**scene, 'cubes': [{**c, 'id': swap.get(c['id'], c['id'])} for c in scene['cubes']]}


def _place(rng, ids, pos, placed=None):
    """Place ``ids`` one by one on random cells ``MIN_SPACING`` from the cubes placed so far.

    The free cells are taken in row-major order.  Return {id: (i, j)} including ``placed``, or
    None when a cube found no free cell.
    """
    n = pos.shape[0]
    flat = pos.reshape(-1, 2)
    cells = dict(placed or {})
    free = np.ones(n * n, dtype=bool)
    for c in cells.values():
        free &= np.linalg.norm(flat - pos[c], axis=1) >= MIN_SPACING - 1e-9
    for cid in ids:
        options = np.flatnonzero(free)
        if not options.size:
            return None
        k = int(options[rng.integers(options.size)])
        cells[cid] = (k // n, k % n)
        free &= np.linalg.norm(flat - flat[k], axis=1) >= MIN_SPACING - 1e-9
    return cells


def five_cubes(seed, grid, draw=0):
    """Return the cells {colour: (i, j)} of the five cubes of draw ``draw`` of a scene seed."""
    pos = grid_positions(grid)
    rng = np.random.default_rng([int(seed), int(draw)])
    for _ in range(LAYOUT_TRIES):
        cells = _place(rng, NOUNS, pos)
        if cells is not None:
            return cells
    raise RuntimeError(f'no layout found for seed {seed}, grid {grid}')  # pragma: no cover


def task_fits(task, cells, grid):
    """Return whether ``task`` can be done in a layout {cube id: (i, j)} of ``grid``.

    Its cubes must be there (``Y2`` for ``put Y on Y``) and a move's target must lie inside the
    workspace and ``MIN_SPACING`` from every other cube.
    """
    task = parse(task)
    if any(cid not in cells for cid in cube_ids(task)):
        return False
    if task.action != 'move':
        return True
    pos = grid_positions(grid)
    target = np.array(move_target(pos[cells[task.noun]], task.direction))
    return in_workspace(target) and all(
        np.linalg.norm(target - pos[c]) >= MIN_SPACING - 1e-9
        for cid, c in cells.items() if cid != task.noun)


def layout(seed, grid, task=None):
    """Return the grid cells {cube id: (i, j)} of the scene of (seed, grid, task).

    The five cubes of the first draw of the seed (``five_cubes``) that the task fits
    (``task_fits``), plus ``Y2`` for ``put Y on Y`` on a free cell drawn from
    ``default_rng([seed, draw, 1 + colour index])``.  No task (None): draw 0.
    """
    task = parse(task) if task is not None else None
    pos = grid_positions(grid)
    ids = cube_ids(task)
    for draw in range(LAYOUT_TRIES):
        cells = five_cubes(seed, grid, draw)
        if len(ids) > len(NOUNS):
            extra = ids[len(NOUNS):]
            rng = np.random.default_rng([int(seed), draw, 1 + NOUNS.index(task.base)])
            cells = _place(rng, extra, pos, cells)
            if cells is None:
                continue
        if task is None or task_fits(task, cells, grid):
            return {cid: cells[cid] for cid in ids}
    raise RuntimeError(f'no layout found for seed {seed}, grid {grid}, task {task}')


def shares_scene(task, seed, grid):
    """Return whether ``task``'s scene of ``seed`` has the five cubes of draw 0 of the seed."""
    cells = layout(seed, grid, task)
    return all(cells[c] == v for c, v in five_cubes(seed, grid, 0).items())


class Trajectory:
    """A validated joint trajectory: joint names, times from start (s) and target positions.

    Interpolated linearly between points by time from start, as a joint trajectory controller
    does with positions only; before the first point it moves from where the joints were
    commanded when the trajectory started, after the last it holds the last point.
    """

    def __init__(self, names, times, positions):
        names = tuple(names)
        if not names:
            raise TrajectoryError('trajectory names no joints')
        unknown = [n for n in names if n not in JOINT_NAMES]
        if unknown:
            raise TrajectoryError(
                f'unknown joints {unknown}, expected some of {list(JOINT_NAMES)}')
        if len(set(names)) != len(names):
            raise TrajectoryError(f'joint names repeat: {list(names)}')
        times = np.asarray(times, dtype=np.float64)
        positions = np.asarray(positions, dtype=np.float64)
        if times.size == 0:
            raise TrajectoryError('empty trajectory: no points')
        if positions.shape != (times.size, len(names)):
            raise TrajectoryError(f'{times.size} points of {len(names)} joints need positions '
                                  f'of shape {(times.size, len(names))}, got {positions.shape}')
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(positions))):
            raise TrajectoryError('trajectory holds NaN or infinite values')
        if times[0] < 0 or np.any(np.diff(times) <= 0):
            raise TrajectoryError('time_from_start must be >= 0 and strictly increasing')
        idx = [JOINT_NAMES.index(n) for n in names]
        lo, hi = JOINT_LIMITS[idx, 0], JOINT_LIMITS[idx, 1]
        bad = np.nonzero(np.any((positions < lo - 1e-9) | (positions > hi + 1e-9), axis=0))[0]
        if bad.size:
            j = bad[0]
            raise TrajectoryError(
                f'{names[j]} outside its limits [{lo[j]}, {hi[j]}]: '
                f'{positions[:, j].min():.4f} .. {positions[:, j].max():.4f}')
        self.names, self.times, self.positions, self.index = names, times, positions, idx

    @property
    def duration(self):
        """Time from start of the last point (s)."""
        return float(self.times[-1])

    def sample(self, t, start):
        """Return the positions (len(names),) at ``t`` s from start.

        ``start`` is the commanded position when the trajectory began: the motion towards a
        first point with ``time_from_start`` > 0 starts there.
        """
        times, pos = self.times, self.positions
        if times[0] > 0:
            times, pos = np.concatenate([[0.0], times]), np.vstack([start, pos])
        if t >= times[-1]:
            return pos[-1].copy()
        k = max(0, int(np.searchsorted(times, t, side='right')) - 1)
        a = (t - times[k]) / (times[k + 1] - times[k])
        return pos[k] + a * (pos[k + 1] - pos[k])


class ArmSim:
    """The scene in one DIRECT PyBullet connection, stepped at ``PHYSICS_HZ``."""

    def __init__(self):
        with quiet_stdout():
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self.urdf = panda_urdf()
        self.step_count = 0
        self.seed, self.grid, self.task, self.cells = None, None, None, {}
        self.robot = None
        self._build_camera()
        self.reset(0, 'train', None)

    def close(self):
        """Disconnect from PyBullet."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def _build_camera(self):
        self.view, self.proj = camera_matrices()

    # -- scene --------------------------------------------------------------------------------

    def reset(self, seed, grid='train', task=None):
        """Lay out a new scene for (seed, grid, task) with the arm at ``HOME``; return the cells.

        ``task`` (a sentence, a ``Task`` or None) decides the extra cube of ``put Y on Y`` and
        keeps a ``move`` target free; None lays out the five cubes only.
        """
        task = parse(task) if task is not None else None
        cells = layout(seed, grid, task)
        c = self.client
        c.resetSimulation()
        c.setPhysicsEngineParameter(fixedTimeStep=1.0 / PHYSICS_HZ,
                                    numSolverIterations=SOLVER_ITERATIONS,
                                    deterministicOverlappingPairs=1)
        c.setGravity(0, 0, GRAVITY)
        table_col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS)
        table_vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS,
                                        rgbaColor=TABLE_RGBA)
        self.table = c.createMultiBody(0, table_col, table_vis, TABLE_CENTRE)
        with quiet_stdout():
            self.robot = c.loadURDF(self.urdf, useFixedBase=True,
                                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        self._index_joints()
        for name, q in zip(JOINT_NAMES, HOME):
            for j in (FINGER_JOINTS if name == GRIPPER_JOINT else (name,)):
                c.resetJointState(self.robot, self.joint_index[j], q)
        for link in (self.link_index['panda_leftfinger'], self.link_index['panda_rightfinger']):
            c.changeDynamics(self.robot, link, lateralFriction=FINGER_FRICTION)
        gear = c.createConstraint(self.robot, self.finger_idx[0], self.robot, self.finger_idx[1],
                                  jointType=pybullet.JOINT_GEAR, jointAxis=[1, 0, 0],
                                  parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0])
        c.changeConstraint(gear, gearRatio=-1, erp=FINGER_GEAR_ERP, maxForce=FINGER_GEAR_FORCE)
        pos = grid_positions(grid)
        half = CUBE_SIZE / 2
        self.cubes = {}
        for cid, cell in cells.items():
            col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[half] * 3)
            vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[half] * 3,
                                      rgbaColor=COLOUR_RGBA[colour_of(cid)])
            xy = pos[cell]
            body = c.createMultiBody(CUBE_MASS, col, vis, [float(xy[0]), float(xy[1]), half])
            c.changeDynamics(body, -1, lateralFriction=CUBE_FRICTION)
            self.cubes[cid] = body
        self.seed, self.grid, self.task, self.cells = int(seed), grid, task, cells
        self.step_count = 0
        self.command = np.array(HOME, dtype=np.float64)
        self.trajectory, self.traj_start_step, self.traj_from = None, 0, None
        self._apply_command()
        return cells

    def _index_joints(self):
        c = self.client
        self.joint_index, self.link_index = {}, {}
        for j in range(c.getNumJoints(self.robot)):
            info = c.getJointInfo(self.robot, j)
            self.joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
        self.arm_idx = [self.joint_index[n] for n in ARM_JOINTS]
        self.finger_idx = [self.joint_index[n] for n in FINGER_JOINTS]
        self.hand_links = {self.link_index[n]: n for n in HAND_LINKS}

    # -- state ------------------------------------------------------------------------------

    @property
    def time(self):
        """Simulated seconds since the last reset."""
        return self.step_count / PHYSICS_HZ

    def joint_state(self):
        """Return (positions, velocities), float64 (6,), in ``JOINT_NAMES`` order.

        The arm joints are measured; the gripper's position is the commanded opening and its
        velocity the first finger's measured one (see the module docstring).
        """
        states = self.client.getJointStates(self.robot, self.arm_idx + self.finger_idx[:1])
        q = np.array([s[0] for s in states], dtype=np.float64)
        v = np.array([s[1] for s in states], dtype=np.float64)
        q[5] = self.command[5]
        return q, v

    def finger_positions(self):
        """Return the measured positions (m) of ``panda_finger_joint1`` and ``2``."""
        return np.array([s[0] for s in self.client.getJointStates(self.robot, self.finger_idx)])

    def render(self):
        """Return the camera image: uint8 (64, 64, 3) RGB, TinyRenderer."""
        _, _, rgba, _, _ = self.client.getCameraImage(
            IMAGE_SIZE, IMAGE_SIZE, self.view, self.proj, lightDirection=LIGHT_DIRECTION,
            shadow=0, renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_NO_SEGMENTATION_MASK)
        return np.asarray(rgba, dtype=np.uint8).reshape(IMAGE_SIZE, IMAGE_SIZE, 4)[..., :3].copy()

    def segmentation(self):
        """Return the camera's segmentation mask (64, 64) of body ids (-1: background)."""
        _, _, _, _, seg = self.client.getCameraImage(
            IMAGE_SIZE, IMAGE_SIZE, self.view, self.proj, renderer=pybullet.ER_TINY_RENDERER)
        return np.asarray(seg, dtype=np.int64).reshape(IMAGE_SIZE, IMAGE_SIZE)

    def part_masks(self, seg=None):
        """Return {'arm', 'cubes'}: boolean (64, 64) masks of the camera's pixels of each.

        From the segmentation mask ``seg`` of this scene (default: ``segmentation()`` now):
        the arm is the robot's body (hand and fingers included), the cubes every cube's.
        """
        seg = self.segmentation() if seg is None else np.asarray(seg)
        return {'arm': seg == self.robot, 'cubes': np.isin(seg, list(self.cubes.values()))}

    def project(self, xyz):
        """Return the image (column, row) of a world point, in pixels."""
        return camera_pixel(xyz)

    def link_position(self, name):
        """Return the world position of a robot link by name."""
        st = self.client.getLinkState(self.robot, self.link_index[name],
                                      computeForwardKinematics=True)
        return np.array(st[4])

    def _touching(self, body):
        names = set()
        for cp in self.client.getContactPoints(bodyA=body):
            other, link = cp[2], cp[4]
            if other == self.table:
                names.add('table')
            elif other == self.robot:
                names.add(self.hand_links.get(link, 'arm'))
            else:
                names.update(k for k, b in self.cubes.items() if b == other)
        return sorted(names)

    def scene(self):
        """Return the scene as a JSON-able dict (see ``core.episode.scene_dict``)."""
        cubes = []
        for cid, body in self.cubes.items():
            p, q = self.client.getBasePositionAndOrientation(body)
            cubes.append({'id': cid, 'colour': colour_of(cid), 'cell': list(self.cells[cid]),
                          'position': list(p), 'orientation': list(q),
                          'touching': self._touching(body)})
        return scene_dict(self.seed, self.grid, self.task, self.time, cubes)

    def move_cube(self, cid, dx, dy):
        """Move cube ``cid`` by (dx, dy) metres on the table, at rest (a perturbation)."""
        if cid not in self.cubes:
            raise KeyError(f'no cube "{cid}" in the scene (cubes: {", ".join(self.cubes)})')
        body = self.cubes[cid]
        p, q = self.client.getBasePositionAndOrientation(body)
        self.client.resetBasePositionAndOrientation(body, [p[0] + dx, p[1] + dy, p[2]], q)
        self.client.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])

    def push_arm(self, offsets):
        """Push the 5 arm joints by ``offsets`` (radians) at once (a perturbation).

        The position controller keeps its command, so it pulls the arm back toward its path.
        """
        states = self.client.getJointStates(self.robot, self.arm_idx)
        for j, s, d in zip(self.arm_idx, states, np.asarray(offsets, dtype=np.float64)):
            self.client.resetJointState(self.robot, j, s[0] + float(d), 0.0)

    def observe(self, last_scene, render=True):
        """Return what one publishing tick sends: (positions, velocities, image, scene, last).

        ``image`` is None unless ``render``; ``scene`` is the current scene dict if it changed
        since ``last_scene`` (``core.episode.scene_changed``), else None; ``last`` is the scene to
        compare the next tick with.  Shared by ``sim_node`` and ``fep dataset``.
        """
        q, v = self.joint_state()
        rgb = self.render() if render else None
        scene = self.scene()
        if scene_changed(last_scene, scene):
            return q, v, rgb, scene, scene
        return q, v, rgb, None, last_scene

    # -- control ------------------------------------------------------------------------------

    def follow(self, trajectory):
        """Start following a ``Trajectory`` now (the next step is its time 0)."""
        if not isinstance(trajectory, Trajectory):
            raise TypeError('follow() needs a Trajectory')
        self.trajectory = trajectory
        self.traj_start_step = self.step_count
        self.traj_from = self.command[trajectory.index].copy()

    @property
    def trajectory_done(self):
        """Return whether no trajectory runs (none given, or past its last point)."""
        return (self.trajectory is None
                or (self.step_count - self.traj_start_step) / PHYSICS_HZ
                >= self.trajectory.duration)

    def _apply_command(self):
        c = self.client
        q = self.command
        c.setJointMotorControlArray(self.robot, self.arm_idx, pybullet.POSITION_CONTROL,
                                    targetPositions=list(q[:5]), forces=list(ARM_FORCES))
        c.setJointMotorControlArray(self.robot, self.finger_idx, pybullet.POSITION_CONTROL,
                                    targetPositions=[q[5], q[5]], forces=[GRIP_FORCE] * 2)

    def step(self, n=1):
        """Advance the physics by ``n`` fixed steps, following the current trajectory."""
        for _ in range(n):
            if self.trajectory is not None:
                t = (self.step_count - self.traj_start_step) / PHYSICS_HZ
                self.command[self.trajectory.index] = self.trajectory.sample(t, self.traj_from)
                self._apply_command()
            self.client.stepSimulation()
            self.step_count += 1


def tilt_deg(quaternion):
    """Return the angle (degrees) between a body's z axis and the world's vertical."""
    m = np.array(pybullet.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
    # A cube is symmetric: its most vertical axis is the one that counts.
    return math.degrees(math.acos(min(1.0, float(np.max(np.abs(m[2, :]))))))
