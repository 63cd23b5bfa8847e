"""``fep evaluate``'s analysis: failure tags of failed plans, visual error on arm and cubes.

The failure tags (``success.failure_tag``) are checked on scenes made in the simulator: the
end scenes of the demonstrator's demos judged against other sentences (a well formed motion,
the wrong object, verb, direction or base) and scenes whose cubes were set down by hand (too
short, the other way, nothing).  The visual errors of the arm and of the cubes are checked on
a demo recorded with its segmentation masks, against imagined frames that differ from it on
one part only.
"""

import numpy as np
import pytest

from fep_language_robot.evaluate import (SegmentingRunner, at_size, count_failures, markdown,
                                         part_errors, resample_demo, resample_masks,
                                         select_tasks, summarise, visual_error)
from fep_sim_bridge.dataset import START_NS, DemoRunner
from fep_sim_bridge.demonstrator import run_offline
from fep_sim_bridge.sim import CUBE_SIZE, MOVE_DISTANCE, shares_scene
from fep_sim_bridge.success import FAILURE_TAGS, MOVE_TOL, failure_tag, task_goal

GRID = 'test'
# The first test-grid seed whose scene "move red left" shares with every grasp and put.
SEED = next(s for s in range(100) if shares_scene('move red left', s, GRID))


def demo_scenes(sim, planner, sentence, seed=SEED):
    """Run the demonstrator's demo of ``sentence``; return (start scene, final scene)."""
    start = {}
    _, ok, reason = run_offline(sim, planner, sentence, seed, GRID,
                                on_tick=lambda k: start.setdefault(k, sim.scene()))
    assert ok, reason
    return start[0], sim.scene()


def set_down(sim, sentence, offsets, seed=SEED, on=None):
    """Lay out ``sentence``'s scene, put cubes down shifted by ``offsets`` {id: (dx, dy)}.

    ``on`` (id, base id, (dx, dy)): also stand a cube on another, shifted from its centre.
    Return (start scene, scene after 0.2 s of settling); the arm stays at home.
    """
    sim.reset(seed, GRID, sentence)
    before = sim.scene()
    c = sim.client
    for cid, (dx, dy) in offsets.items():
        p, q = c.getBasePositionAndOrientation(sim.cubes[cid])
        c.resetBasePositionAndOrientation(sim.cubes[cid], (p[0] + dx, p[1] + dy, p[2]), q)
    if on is not None:
        cid, base, (dx, dy) = on
        b, q = c.getBasePositionAndOrientation(sim.cubes[base])
        c.resetBasePositionAndOrientation(sim.cubes[cid],
                                          (b[0] + dx, b[1] + dy, b[2] + CUBE_SIZE), q)
    sim.step(48)
    return before, sim.scene()


def tag(sentence, before, after):
    return failure_tag(task_goal(sentence, before), before, after)


def test_failure_tags_of_well_formed_motions_on_the_wrong_goal(sim, planner):
    seen = set()

    def check(sentence, before, after, expected, *words):
        t, reason = tag(sentence, before, after)
        assert t == expected, (sentence, t, reason)
        assert all(w in reason for w in words), reason
        seen.add(t)
    grasped = demo_scenes(sim, planner, 'grasp red')
    assert tag('grasp red', *grasped) == (None, 'held')             # a success has no tag
    check('grasp blue', *grasped, 'wrong object', 'red is held', 'not blue')
    check('move red left', *grasped, 'wrong verb', 'grasped', 'instead of moved left')
    check('put red on blue', *grasped, 'wrong verb', 'instead of put on blue')
    moved = demo_scenes(sim, planner, 'move red left')
    assert tag('move red left', *moved) == (None, 'moved')
    check('move red right', *moved, 'wrong direction', '10.0 cm left', 'not right')
    check('move red front', *moved, 'wrong direction', 'left')
    check('grasp red', *moved, 'wrong verb', 'on the table instead of grasped')
    check('move blue left', *moved, 'wrong object', 'red moved most')
    stacked = demo_scenes(sim, planner, 'put red on blue')
    assert tag('put red on blue', *stacked) == (None, 'stacked')
    check('put red on green', *stacked, 'wrong base', 'put on blue', 'not on green')
    check('grasp red', *stacked, 'wrong verb', 'put on blue instead of grasped')
    check('move red back', *stacked, 'wrong verb', 'instead of moved back')
    check('put green on blue', *stacked, 'wrong object', 'not green')
    # The start scene as the final one: the plan moved nothing.
    check('put red on blue', stacked[0], stacked[0], 'nothing moved', 'none is held')
    assert seen == set(FAILURE_TAGS) - {'short', 'swapped'}       # those: the next test


def test_failure_tags_of_cubes_set_down_short_of_or_off_the_goal(sim):
    d = MOVE_DISTANCE
    half_way = set_down(sim, 'move red left', {'red': (0.0, d / 2)})
    assert tag('move red left', *half_way) == ('short', 'red went 5.0 cm left: red 5.0 cm from '
                                                        'its target')
    assert tag('move red right', *half_way)[0] == 'wrong direction'
    # Within the judge's tolerance of the start: nothing moved as far as the test can tell.
    nudged = set_down(sim, 'move red left', {'red': (0.0, MOVE_TOL / 2)})
    assert tag('move red left', *nudged)[0] == 'nothing moved'
    # Another cube went where red should have gone (a free place in this layout).
    start = sim.reset(SEED, GRID, 'move red left') and sim.scene()
    target = np.array(task_goal('move red left', start).target)
    blue = next(c for c in start['cubes'] if c['id'] == 'blue')['position']
    other = set_down(sim, 'move red left', {'blue': tuple(target - blue[:2])})
    t, reason = tag('move red left', *other)
    assert t == 'wrong object' and reason.startswith('blue moved most') and 'not red' in reason
    # Standing on its base, but further off its centre than the tolerance: short of stacked.
    off = set_down(sim, 'put red on blue', {}, on=('red', 'blue', (MOVE_TOL * 1.1, 0.0)))
    t, reason = tag('put red on blue', *off)
    assert t == 'short' and 'off blue' in reason
    assert tag('put red on green', *off)[0] == 'wrong base'
    # Set down on the table near the start: a grasp that dropped it, a put that fell short.
    dropped = set_down(sim, 'grasp red', {'red': (MOVE_TOL * 1.5, 0.0)})
    t, reason = tag('grasp red', *dropped)
    assert t == 'short' and 'not held' in reason
    assert tag('put red on blue', *dropped)[0] == 'short'
    # A cube moved the full distance on the table is a move, whatever the sentence asked.
    assert tag('grasp red', *set_down(sim, 'grasp red', {'red': (-d, 0.0)}))[0] == 'wrong verb'
    # put Y on Y: the second cube (the base) put on the first is the sentence too (the two look
    # the same), and is judged as that when it fails; put X on Y with Y put on X is the swap; a
    # base of another colour moved anywhere else is another object.
    swapped = set_down(sim, 'put yellow on yellow', {}, on=('yellow2', 'yellow', (0.0, 0.0)))
    assert tag('put yellow on yellow', *swapped) == (None, 'stacked (yellow2 on yellow)')
    assert tag('put red on yellow', *swapped)[0] == 'wrong object'
    blue_on_green = set_down(sim, 'put green on blue', {}, on=('blue', 'green', (0.0, 0.0)))
    assert tag('put green on blue', *blue_on_green) == (
        'swapped', 'blue put on green instead of green on blue')
    assert tag('put blue on green', *blue_on_green) == (None, 'stacked')
    off = set_down(sim, 'put yellow on yellow', {}, on=('yellow2', 'yellow', (0.022, 0.0)))
    t, reason = tag('put yellow on yellow', *off)      # the other yellow, carried short
    assert t == 'short' and 'yellow2 2.2 cm off yellow' in reason, reason
    away = set_down(sim, 'put yellow on yellow', {}, on=('yellow2', 'red', (0.0, 0.0)))
    assert tag('put yellow on yellow', *away) == ('wrong base',
                                                  'yellow2 put on red, not on yellow')
    assert tag('put red on yellow', *away)[0] == 'wrong object'


@pytest.fixture(scope='module')
def recorded():
    """Return a demo recorded with masks and the same demo without: (masked, plain) messages."""
    runs = []
    for cls in (SegmentingRunner, DemoRunner):
        runner = cls()
        try:
            messages, _, end = runner.run('put red on blue', SEED, GRID, START_NS)
        finally:
            runner.close()
        assert end['success'], end['reason']
        runs.append(messages)
    return runs


def test_masks_are_recorded_with_the_frames_and_leave_the_demo_unchanged(recorded):
    masked, plain = recorded
    rest = [m for m in masked if m[0] != '/camera/segmentation']
    assert len(rest) == len(plain) and len(masked) > len(plain)
    for (topic, t, kind, a), b in zip(rest, plain):
        assert (topic, t, kind) == b[:3]
        if kind == 'text':
            assert a == b[3]
        else:       # joints (positions, velocities) or an image
            assert np.array_equal(np.stack(a) if kind == 'joints' else a,
                                  np.stack(b[3]) if kind == 'joints' else b[3])
    frames, _ = resample_demo(masked, 50)
    masks = resample_masks(masked, 50)
    assert resample_masks(plain, 50) is None
    arm, cubes = masks['arm'], masks['cubes']
    assert arm.shape == cubes.shape == frames.shape[:3] and arm.dtype == bool
    assert not (arm & cubes).any()
    assert all(a.sum() > 50 and c.sum() > 50 for a, c in zip(arm, cubes))
    assert not np.array_equal(arm[0], arm[-1])             # the arm moved between them
    # The cubes' pixels are the cubes' colours, not the table's: red, green or blue dominate.
    rgb = frames[0][cubes[0]].astype(int)
    assert np.mean(rgb.max(axis=1) - rgb.min(axis=1) > 60) > 0.9


def test_arm_error_is_measured_on_the_arm_pixels_only(recorded):
    masked, _ = recorded
    reference, _ = resample_demo(masked, 50)
    masks = resample_masks(masked, 50)
    for part, other in (('arm', 'cubes'), ('cubes', 'arm')):
        imagined = reference.copy()
        where = masks[part]
        # Every channel of the part's pixels off by exactly 128 of 255.
        imagined[where] = (reference[where].astype(int) + 128) % 256
        e = part_errors(imagined, reference, masks)
        assert e[f'visual_error_{other}'] == 0.0
        assert e[f'visual_error_{part}'] == pytest.approx((128 / 255) ** 2, rel=1e-9)
        share = where[1:].mean()
        assert visual_error(imagined, reference) == pytest.approx((128 / 255) ** 2 * share,
                                                                  rel=1e-9)
    # Frame 0 (the observation) is left out, as in the visual error.
    imagined = reference.copy()
    imagined[0] = 255 - reference[0]
    assert part_errors(imagined, reference, masks) == {'visual_error_arm': 0.0,
                                                       'visual_error_cubes': 0.0}
    assert part_errors(imagined, reference, None) == {'visual_error_arm': None,
                                                      'visual_error_cubes': None}
    nowhere = np.zeros_like(masks['arm'])
    assert visual_error(imagined, reference, nowhere) is None


def test_a_smaller_model_is_judged_at_its_own_resolution(recorded):
    # A model of 32 x 32 images plans 32 x 32 frames: the 64 x 64 demo and its masks are
    # brought to that size (the loader's resize), and its own frames score nothing.
    masked, _ = recorded
    reference, _ = resample_demo(masked, 50)
    masks = resample_masks(masked, 50)
    same, same_masks = at_size(reference, masks, 64)
    assert same is reference and same_masks is masks
    small, small_masks = at_size(reference, masks, 32)
    assert small.shape == (50, 32, 32, 3) and small.dtype == np.uint8
    for part in ('arm', 'cubes'):
        m = small_masks[part]
        assert m.shape == (50, 32, 32) and m.dtype == bool
        # A quarter of the pixels, each set where 3 or 4 of its four were: about the same share.
        assert abs(m.mean() - masks[part].mean()) < 0.3 * masks[part].mean()
    assert not (small_masks['arm'] & small_masks['cubes']).any()
    # The frames are the demo's, averaged: a 2 x 2 block's mean, within rounding.
    block = reference.reshape(50, 32, 2, 32, 2, 3).mean((2, 4))
    assert np.abs(small.astype(float) - block).max() <= 1.0
    # Frames and masks still line up: a plan off by 128 of 255 on the arm's pixels only.
    imagined = small.copy()
    arm = small_masks['arm']
    imagined[arm] = (small[arm].astype(int) + 128) % 256
    e = part_errors(imagined, small, small_masks)
    assert e['visual_error_arm'] == pytest.approx((128 / 255) ** 2, rel=1e-9)
    assert e['visual_error_cubes'] < 1e-12


def test_summary_and_markdown_count_the_failure_tags():
    def row(sentence, tag, failure, arm=0.02, cubes=0.001):
        return {'sentence': sentence, 'seed': 0, 'tag': tag, 'success': failure is None,
                'reason': 'r', 'failure': failure, 'failure_reason': failure and 'because',
                'visual_error': 0.005, 'visual_error_arm': arm, 'visual_error_cubes': cubes,
                'proprio_error': 0.01, 'vp_error': 0.015, 'described_ok': None,
                'plan_seconds': 1.0}
    rows = [row('grasp red .', 'U-P', None), row('move red left .', 'U-C', 'wrong direction'),
            row('put red on blue .', 'U-P', 'short', arm=0.04),
            row('put red on green .', 'U-C', 'wrong base'),
            row('put blue on green .', 'U-C', 'wrong base', arm=None)]
    tags = {t['tag']: t for t in summarise(rows, key='tag')}
    assert tags['U-P']['failures'] == dict.fromkeys(FAILURE_TAGS, 0) | {'short': 1}
    assert tags['U-C']['failures']['wrong base'] == 2
    assert tags['U-C']['failures']['wrong direction'] == 1
    assert tags['U-P']['visual_error_arm'] == pytest.approx(0.03)
    assert tags['U-C']['visual_error_arm'] == pytest.approx(0.02)     # None left out
    assert count_failures(rows) == {'wrong object': 0, 'wrong verb': 0, 'wrong direction': 1,
                                    'wrong base': 2, 'short': 1, 'nothing moved': 0,
                                    'swapped': 0}
    report = {'checkpoint': 'ckpt', 'grid': 'test', 'seed': 0, 'iterations': 1, 'samples': 1,
              'device': 'cpu', 'cells': summarise(rows, key='sentence'),
              'tags': list(tags.values()), 'failures': count_failures(rows), 'scenes': rows}
    table = markdown(report)
    assert '| visual error | visual arm | visual cubes |' in table
    assert '| **all U-P** | U-P | 2 | 0.50 | 0.0050 | 0.0300 | 0.0010 |' in table
    assert 'Failures (4 of 5 scenes' in table
    assert '| failure | U-P | U-C | all |' in table
    assert '| wrong base | 0 | 2 | 2 |' in table and '| short | 1 | 0 | 1 |' in table
    assert '- put red on green . seed 0 (U-C): **wrong base**, because' in table
    report['scenes'] = rows[:1]
    assert markdown(report).endswith('Failures: none.\n')


@pytest.mark.timeout(180)
def test_evaluate_reports_failure_tags_and_part_errors_per_scene():
    import torch
    from fep_language_robot.evaluate import evaluate
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        r = evaluate(cells=['grasp red', 'move red left'], iterations=1, samples=1,
                     describe=False, device='cpu')
    finally:
        torch.set_num_threads(threads)
    assert set(r['failures']) == set(FAILURE_TAGS)
    assert sum(r['failures'].values()) == sum(not s['success'] for s in r['scenes'])
    for s in r['scenes']:
        assert (s['failure'] is None) == s['success'] == (s['failure_reason'] is None)
        assert s['failure'] is None or s['failure'] in FAILURE_TAGS
        assert 0 < s['visual_error_arm'] < 1 and 0 < s['visual_error_cubes'] < 1
    for t in r['tags']:
        assert set(t['failures']) == set(FAILURE_TAGS) and t['visual_error_arm'] > 0
    assert '| visual arm | visual cubes |' in markdown(r)


def test_cells_are_selected_by_sentence_set_and_action():
    """learned / unlearned follow the trained sentences; --actions narrows; bad input is named."""
    trained = {'grasp red .', 'put red on green .', 'move blue left .'}
    learned = select_tasks(['learned'], trained)
    assert [t.sentence for t in learned] == ['grasp red .', 'put red on green .',
                                             'move blue left .']
    unlearned = select_tasks(['unlearned'], trained)
    assert len(unlearned) == 37 and not {t.sentence for t in unlearned} & trained
    puts = select_tasks(['learned'], trained, ['put'])
    assert [t.sentence for t in puts] == ['put red on green .']
    # Sentences and sets mix without repeats, in the order given (a set in ALL_TASKS' order);
    # all 40 by default.
    mixed = select_tasks(['put red on green', 'learned'], trained)
    assert [t.sentence for t in mixed] == ['put red on green .', 'grasp red .',
                                           'move blue left .']
    assert [t.sentence for t in select_tasks(['move blue left', 'grasp red'])] == [
        'move blue left .', 'grasp red .']
    assert len(select_tasks()) == 40 and len(select_tasks(actions=['move'])) == 20
    with pytest.raises(ValueError, match='needs a checkpoint'):
        select_tasks(['learned'])
    with pytest.raises(ValueError, match='unknown action "jump"'):
        select_tasks(actions=['jump'])
    with pytest.raises(ValueError, match='no cells selected'):
        select_tasks(['grasp red'], trained, ['put'])


def test_put_y_on_y_has_a_twin_demo_and_a_plan_is_held_to_the_nearer():
    """put Y on Y's twin demo carries the other cube of colour Y from the same first frame (a
    success too); a plan's errors are those against the demo it is nearer."""
    from types import SimpleNamespace
    from fep_language_robot.core.joints import JOINT_LIMITS
    from fep_language_robot.evaluate import reference_errors
    runner = SegmentingRunner()
    demos = []
    try:
        for twin in (False, True):
            messages, _, end = runner.run('put blue on blue', SEED, GRID, START_NS, twin=twin)
            assert end['success'], end['reason']
            frames, joints = resample_demo(messages, runner.T)
            demos.append({'frames_model': frames, 'joints': joints,
                          'masks_model': resample_masks(messages, runner.T),
                          'end': {c['id']: c['position'] for c in runner.sim.scene()['cubes']}})
    finally:
        runner.close()
    one, two = demos
    assert one['end']['blue'][2] > one['end']['blue2'][2] + CUBE_SIZE / 2    # blue on blue2
    assert two['end']['blue2'][2] > two['end']['blue'][2] + CUBE_SIZE / 2    # blue2 on blue
    np.testing.assert_array_equal(one['frames_model'][0], two['frames_model'][0])
    like_two = SimpleNamespace(frames=two['frames_model'], joints=two['joints'])
    errors = reference_errors(like_two, demos, JOINT_LIMITS)
    assert errors['reference'] == 1 and errors['vp_error'] == 0.0
    assert errors['visual_error_arm'] == 0.0
    alone = reference_errors(like_two, demos[:1], JOINT_LIMITS)
    assert alone['reference'] == 0 and alone['vp_error'] > 0.01
    like_one = SimpleNamespace(frames=one['frames_model'], joints=one['joints'])
    assert reference_errors(like_one, demos, JOINT_LIMITS)['reference'] == 0
