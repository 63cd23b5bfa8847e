"""Planner.plan's cooperative stop (``should_stop``) on a tiny untrained model in memory.

The stop is what planner_node's action cancel and preemption use; the planning itself is under
test in test_inference.py.
"""

import threading

import numpy as np
import pytest
import torch

from fep_language_robot.core.joints import JOINT_LIMITS
from fep_language_robot.inference import PlanCancelled, Planner
from fep_language_robot.model.config import load_config
from fep_language_robot.model.network import Model

TINY = {'T': 10, 'vision_channels': [4, 8, 8], 'proprio_units': [16, 16, 8],
        'readout_hidden': 16, 'd_dim': 16, 'z_dim': 2, 'lang_units': 8, 'pb_dim': 2}
GOAL = 'grasp red .'


@pytest.fixture(scope='module')
def planner():
    torch.manual_seed(0)
    model = Model(load_config('paper', TINY))
    return Planner(model=model, joint_ranges=JOINT_LIMITS, iterations=12, samples=2,
                   device='cpu', patience=0, seed=3)


def start():
    frame0 = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
    return frame0, JOINT_LIMITS.mean(axis=1)[None]


@pytest.mark.timeout(60)
def test_should_stop_ends_planning_after_the_iteration_it_answers_true(planner):
    frame0, q0 = start()
    calls = []
    with pytest.raises(PlanCancelled, match='after 3 iterations') as e:
        planner.plan([GOAL], frame0, q0, lambda i, n, best: calls.append(i),
                     should_stop=lambda: len(calls) >= 3)
    assert e.value.iterations == 3 and calls == [1, 2, 3]
    # Asked before the first iteration too: nothing is planned.
    with pytest.raises(PlanCancelled) as e:
        planner.plan([GOAL], frame0, q0, lambda i, n, best: calls.append(i),
                     should_stop=lambda: True)
    assert e.value.iterations == 0 and calls == [1, 2, 3]


@pytest.mark.timeout(60)
def test_a_stop_set_from_another_thread_and_a_stop_never_asked(planner):
    frame0, q0 = start()
    stop = threading.Event()
    first = threading.Event()

    def progress(i, n, best):
        first.set()
    canceller = threading.Thread(target=lambda: first.wait(30) and stop.set())
    canceller.start()
    with pytest.raises(PlanCancelled) as e:
        planner.plan([GOAL], frame0, q0, progress, should_stop=stop.is_set)
    canceller.join(5)
    assert 1 <= e.value.iterations < planner.iterations
    # A stop that stays false changes nothing: the same plan as without one (same seed).
    plain = planner.plan([GOAL], frame0, q0)[0]
    asked = planner.plan([GOAL], frame0, q0, should_stop=lambda: False)[0]
    assert asked.iterations == plain.iterations == planner.iterations
    assert asked.loss == plain.loss and np.array_equal(asked.joints, plain.joints)
