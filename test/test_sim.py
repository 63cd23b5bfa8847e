"""The PyBullet scene: layouts, camera, trajectory validation and following, determinism."""

import numpy as np
import pytest

from fep_language_robot.core.joints import JOINT_NAMES
from fep_language_robot.core.language import ALL_TASKS, parse
from fep_language_robot.core.episode import GRIDS
from fep_sim_bridge.sim import (CUBE_SIZE, HOME, IMAGE_SIZE, MIN_SPACING, PHYSICS_HZ,
                                ArmSim, Trajectory, TrajectoryError, five_cubes, grid_positions,
                                in_workspace, layout, move_target, shares_scene, task_fits)


def test_train_and_test_grids_share_the_workspace_but_no_position():
    train, test = grid_positions('train'), grid_positions('test')
    assert train.shape == (10, 10, 2) and test.shape == (8, 8, 2)
    d = np.linalg.norm(train.reshape(-1, 1, 2) - test.reshape(1, -1, 2), axis=-1)
    assert d.min() > 0.003
    assert np.allclose(train.reshape(-1, 2).mean(0), test.reshape(-1, 2).mean(0))
    with pytest.raises(ValueError, match='unknown grid'):
        grid_positions('val')


@pytest.mark.parametrize('grid', sorted(GRIDS))
def test_layouts_are_spaced_and_leave_move_targets_free(grid):
    pos = grid_positions(grid)
    for task in ALL_TASKS:
        for seed in range(3):
            cells = layout(seed, grid, task)
            ids = set(cells)
            assert set(['red', 'green', 'blue', 'purple', 'yellow']) <= ids
            if task.action == 'put' and task.base == task.noun:
                assert task.base + '2' in ids and len(ids) == 6
            else:
                assert len(ids) == 5
            xy = {k: pos[c] for k, c in cells.items()}
            keys = sorted(xy)
            for i, a in enumerate(keys):
                for b in keys[i + 1:]:
                    assert np.linalg.norm(xy[a] - xy[b]) >= MIN_SPACING - 1e-9
            if task.action == 'move':
                target = np.array(move_target(xy[task.noun], task.direction))
                assert in_workspace(target)
                assert all(np.linalg.norm(target - xy[k]) >= MIN_SPACING - 1e-9
                           for k in keys if k != task.noun)
    assert layout(5, grid, 'grasp red') == layout(5, grid, 'grasp red')
    assert layout(5, grid, 'grasp red') != layout(6, grid, 'grasp red')


@pytest.mark.parametrize('grid', sorted(GRIDS))
def test_sentences_share_the_scene_of_a_seed(grid):
    for seed in range(5):
        scene = five_cubes(seed, grid)
        assert layout(seed, grid) == scene
        # Grasps and puts onto another colour always share draw 0 of the seed.
        for sentence in ('grasp red', 'grasp blue', 'put red on green', 'put purple on yellow'):
            assert layout(seed, grid, sentence) == scene and shares_scene(sentence, seed, grid)
        # put Y on Y: the same five cubes plus a second Y on a free cell.
        cells = layout(seed, grid, 'put blue on blue')
        if shares_scene('put blue on blue', seed, grid):
            assert {k: v for k, v in cells.items() if k != 'blue2'} == scene
        assert 'blue2' in cells and task_fits('put blue on blue', cells, grid)
        # A move shares the seed's scene exactly when its target is free there; otherwise it
        # gets a later draw of the same seed that it fits.
        for task in ALL_TASKS:
            if task.action == 'move':
                fits = task_fits(task, scene, grid)
                assert shares_scene(task, seed, grid) == fits
                assert (layout(seed, grid, task) == scene) == fits
                assert task_fits(task, layout(seed, grid, task), grid)
    assert five_cubes(0, grid) != five_cubes(1, grid) and five_cubes(0, grid, 1) != five_cubes(
        0, grid, 0)
    assert not task_fits('put blue on blue', five_cubes(0, grid), grid)


def test_coupled_fingers_stay_symmetric_while_a_cube_is_carried(sim, planner):
    sentence = 'move red right'
    seed = next(s for s in range(50) if shares_scene(sentence, s, 'train'))
    sim.reset(seed, 'train', sentence)
    plan = planner.plan(sentence, sim.scene())
    sim.follow(plan.trajectory())
    carry = [(a, b) for name, a, b in plan.phases if name in ('lift', 'carry', 'lower')]
    start, end = carry[0][0], carry[-1][1]
    gaps, openings, commands = [], [], []
    for k in range(int(round(plan.duration * PHYSICS_HZ))):
        sim.step(1)
        t = (k + 1) / PHYSICS_HZ
        if start <= t <= end:
            f1, f2 = sim.finger_positions()
            gaps.append(abs(f1 - f2))
            openings.append(f1 + f2)
            commands.append(sim.joint_state()[0][5])
    # Both fingers touch the 5 cm cube, mirrored (0.03 mm measured; 9-40 mm before coupling).
    assert max(gaps) < 2e-4, max(gaps)
    assert np.allclose(openings, CUBE_SIZE, atol=2e-3)
    # The recorded gripper value is the commanded opening: closed while carrying.
    assert max(commands) == 0.0
    red = next(c for c in sim.scene()['cubes'] if c['id'] == 'red')
    assert np.hypot(*(np.array(red['position'][:2]) - plan.goal.target)) < 0.01


def test_directions_are_in_the_robot_frame():
    assert move_target((0.5, 0.0), 'front')[0] > 0.5     # away from the robot: +x
    assert move_target((0.5, 0.0), 'back')[0] < 0.5
    assert move_target((0.5, 0.0), 'left')[1] > 0.0      # the robot's left: +y
    assert move_target((0.5, 0.0), 'right')[1] < 0.0


@pytest.mark.timeout(120)
def test_every_cube_is_at_least_5x5_pixels(sim):
    smallest = IMAGE_SIZE
    for grid in sorted(GRIDS):
        for seed in range(10):
            task = ALL_TASKS[(seed * 7) % len(ALL_TASKS)]
            sim.reset(seed, grid, task)
            seg = sim.segmentation()
            for cid, body in sim.cubes.items():
                rows, cols = np.nonzero(seg == body)
                assert rows.size, f'{cid} invisible (seed {seed}, {grid})'
                h = rows.max() - rows.min() + 1
                w = cols.max() - cols.min() + 1
                smallest = min(smallest, h, w)
    assert smallest >= 5


@pytest.mark.timeout(120)
def test_gripper_stays_in_view(sim, planner):
    links = ('panda_hand', 'panda_leftfinger', 'panda_rightfinger', 'panda_grasptarget')
    for sentence in ('put red on green', 'move blue front', 'move yellow back',
                     'move purple left', 'move green right', 'grasp red'):
        for grid in sorted(GRIDS):
            sim.reset(1, grid, sentence)
            plan = planner.plan(sentence, sim.scene())
            sim.follow(plan.trajectory())
            for _ in range(int(plan.duration * 20) + 1):
                for link in links:
                    u, v = sim.project(sim.link_position(link))
                    assert 0 <= u < IMAGE_SIZE and 0 <= v < IMAGE_SIZE, (sentence, link, u, v)
                sim.step(12)


def test_render_and_joint_state_shapes(sim):
    sim.reset(0, 'train', None)
    rgb = sim.render()
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    q, v = sim.joint_state()
    assert q.shape == v.shape == (len(JOINT_NAMES),)
    assert np.allclose(q, HOME, atol=1e-6)
    sim.step(10)                  # contacts exist once the physics has run
    scene = sim.scene()
    assert scene['seed'] == 0 and scene['grid'] == 'train' and scene['task'] is None
    for c in scene['cubes']:
        assert abs(c['position'][2] - CUBE_SIZE / 2) < 1e-3 and c['touching'] == ['table']


def good_points():
    return [[0.2, -0.1, -2.3, 2.2, 1.0, 0.02], [0.3, 0.0, -2.0, 2.0, 1.2, 0.01]]


@pytest.mark.parametrize('names, times, positions, match', [
    (('panda_joint1', 'elbow'), [1.0], [[0.0, 0.0]], 'unknown joints'),
    (JOINT_NAMES, [1.0], [[0.0, 0.0, -2.0, 2.0, 0.0, 0.5]], 'panda_finger_joint1 outside'),
    (JOINT_NAMES, [1.0], [[9.0, 0.0, -2.0, 2.0, 0.0, 0.01]], 'panda_joint1 outside'),
    (JOINT_NAMES, [1.0], [[np.nan, 0.0, -2.0, 2.0, 0.0, 0.01]], 'NaN'),
    (JOINT_NAMES, [], np.zeros((0, 6)), 'empty'),
    ((), [1.0], [[]], 'no joints'),
    (JOINT_NAMES, [1.0, 1.0], good_points(), 'strictly increasing'),
    (JOINT_NAMES, [1.0], [[0.0, 0.0]], 'shape'),
])
def test_bad_trajectories_are_refused_with_a_clear_error(names, times, positions, match):
    with pytest.raises(TrajectoryError, match=match):
        Trajectory(names, times, positions)


def test_trajectory_interpolates_like_a_controller():
    t = Trajectory(JOINT_NAMES, [1.0, 2.0], good_points())
    start = np.array(HOME)
    assert np.allclose(t.sample(0.0, start), start)
    assert np.allclose(t.sample(0.5, start), (start + np.array(good_points()[0])) / 2)
    assert np.allclose(t.sample(1.5, start), np.mean(good_points(), axis=0))
    assert np.allclose(t.sample(5.0, start), good_points()[1])


@pytest.mark.timeout(60)
def test_follows_a_trajectory_to_its_final_point(sim):
    sim.reset(0, 'train', None)
    names = JOINT_NAMES[:5]
    final = [0.3, 0.0, -2.0, 2.0, 1.2]
    sim.follow(Trajectory(names, [1.0, 2.0], [[0.2, -0.1, -2.3, 2.2, 1.0], final]))
    sim.step(int(2.5 * 240))
    q, v = sim.joint_state()
    assert np.max(np.abs(q[:5] - final)) < 0.01
    assert abs(q[5] - HOME[5]) < 0.002       # joints the trajectory does not name hold
    assert sim.trajectory_done


@pytest.mark.timeout(120)
def test_same_seed_gives_bit_identical_frames_and_joints(planner):
    def run(sim, seed):
        sim.reset(seed, 'test', 'put red on blue')
        plan = planner.plan('put red on blue', sim.scene())
        sim.follow(plan.trajectory())
        frames, joints = [], []
        for _ in range(25):
            frames.append(sim.render())
            joints.append(sim.joint_state()[0])
            sim.step(48)
        return np.array(frames), np.array(joints)

    a, b = ArmSim(), ArmSim()
    try:
        fa, ja = run(a, 4)
        run(b, 9)                  # another history first
        b.step(100)
        fb, jb = run(b, 4)
        assert np.array_equal(fa, fb) and np.array_equal(ja, jb)
        fc, _ = run(b, 5)
        assert not np.array_equal(fa, fc)
    finally:
        a.close()
        b.close()


def test_unknown_sentence_in_reset_names_the_word(sim):
    with pytest.raises(ValueError, match='unknown colour "pink"'):
        sim.reset(0, 'train', 'grasp pink')
    assert parse('grasp red').sentence == 'grasp red .'


def test_named_cube_points_land_on_their_cubes_in_the_camera_image(sim):
    """The pointers' targets (``data.named_cube_points``, from a demo's recorded cells through
    the camera) are pixels of the object and base cubes in the simulator's own segmentation."""
    import torch
    from fep_language_robot.data import DatasetError, SequenceData, named_cube_points
    sentences = ['put red on green .', 'put yellow on yellow .', 'move blue left .']
    for grid in sorted(GRIDS):
        for seed in range(4):
            for sentence in sentences:
                cells = sim.reset(seed, grid, sentence)
                seg = sim.segmentation()
                meta = [{'cells': {k: list(v) for k, v in cells.items()}, 'grid': grid}]
                data = SequenceData(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1),
                                    torch.zeros(1, 5), [sentence], meta)
                targets, mask = named_cube_points(data, IMAGE_SIZE)
                task = parse(sentence)
                names = [task.noun] + ([{'put red on green .': 'green',
                                         'put yellow on yellow .': 'yellow2'}[sentence]]
                                       if task.action == 'put' else [])
                assert mask[0].tolist() == [1.0, float(len(names) == 2)]
                for k, name in enumerate(names):
                    col, row = ((targets[0, k] + 1) / 2 * (IMAGE_SIZE - 1)).round().long()
                    assert seg[row, col] == sim.cubes[name], (sentence, seed, grid, name)
    with pytest.raises(DatasetError, match='records no scene cells'):
        named_cube_points(SequenceData(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1),
                                       torch.zeros(1, 5), ['grasp red .'], [{'bag': 'b'}]), 32)
