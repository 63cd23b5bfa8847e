"""What a plan and a description contain, on a tiny model of the cpu recipe trained here.

Each sentence of the synthetic data (``model_synth``) has its own trajectory: the joints ramp
from one start toward a target that depends on the sentence; every sequence shows the same
frames, so that the first observation cannot tell the sentences apart (a shared scene).  A
planner that ignored the goal (plans built from zeroed A and PB, say) or a describer that
ignored the observation fails here.
"""

from pathlib import Path
import sys

import pytest
import torch

from fep_language_robot.inference import Describer, Planner
from fep_language_robot.core.joints import denormalise
from fep_language_robot.model.config import load_config
from fep_language_robot.train import train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_synth import NO_POINTERS, make_data  # noqa: E402

T = 10
SENTENCES = ('grasp red .', 'move green left .')
TINY = {'T': T, 'vision_channels': [4, 8, 8], 'proprio_units': [16, 16, 8],
        'readout_hidden': 16, 'd_dim': 16, 'z_dim': 2, 'lang_units': 8, 'pb_dim': 2,
        'pb_noun_dims': 1,
        'batch_size': 2, 'checkpoint_every': 1000, 'lr': 1e-2, 'lr_table': 1e-1,
        'num_threads': 1, 'image_size': 32, 'glimpse_size': 32, **NO_POINTERS}


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp('content') / 'run'
    data = make_data(4, T, seed=0, size=32, sentences=SENTENCES)
    # One scene and one start for all: only the sentence tells the trajectories apart.
    data.frames[:] = data.frames[0].clone()
    ramp = torch.linspace(0, 1, T).view(T, 1)
    for i, s in enumerate(data.sentences):
        target = torch.linspace(0.1, 0.9, 6).roll(SENTENCES.index(s))
        data.joints[i] = (1 - ramp) * 0.5 + ramp * target
    train(data, load_config('cpu', TINY), out, seed=0, epochs=100, progress=False)
    return str(out / 'last.pt'), data


def radians(data, x):
    return denormalise(x.double().numpy(), data.joint_ranges.double().numpy())


@pytest.mark.timeout(300)
def test_plans_of_two_sentences_differ_and_follow_their_trajectories(trained):
    path, data = trained
    planner = Planner(path, iterations=20, samples=2, device='cpu')
    frames0 = data.frames[[0, 0], 0].permute(0, 2, 3, 1).numpy()
    q0 = radians(data, data.joints[[0, 0], 0])
    plan_a, plan_b = planner.plan(list(SENTENCES), frames0, q0)
    a = planner._joints(plan_a.joints)[1].cpu()[1:]
    b = planner._joints(plan_b.joints)[1].cpu()[1:]
    demo_a = data.joints[0, 1:]                       # sentence A's demo from this start
    # Sentence B's target is that of its demos (the same for every start).
    target_b = data.joints[1, -1]
    assert (a - b).abs().mean() > 0.05, 'plans of two sentences from one start are alike'
    # Tolerance: a tenth of the normalised range, against 0.2+ between the two trajectories.
    assert (a - demo_a).abs().mean() < 0.1
    assert (b[-1] - target_b).abs().mean() < (b[-1] - demo_a[-1]).abs().mean()


@pytest.mark.timeout(300)
def test_describer_names_the_training_sequences_from_its_best_pb(trained):
    path, data = trained
    describer = Describer(path, iterations=20, samples=2, device='cpu', method='pb')
    frames = data.frames.permute(0, 1, 3, 4, 2).numpy()
    descs = describer.describe(frames, radians(data, data.joints))
    assert [d.sentence for d in descs] == list(data.sentences)
    for d in descs:   # the sentence is read from the PB of the best iteration
        assert d.loss == pytest.approx(min(d.history))
        assert d.history[d.best_iteration] == pytest.approx(d.loss, rel=1e-4)


@pytest.mark.timeout(300)
def test_describer_compare_names_the_training_sequences_by_their_plans(trained):
    """Every sequence starts from the same frame and joints: only what follows can tell."""
    path, data = trained
    describer = Describer(path, device='cpu', candidates=SENTENCES)
    frames = data.frames.permute(0, 1, 3, 4, 2).numpy()
    descs = describer.describe(frames, radians(data, data.joints))
    assert [d.sentence for d in descs] == list(data.sentences)
    for d in descs:
        assert [r[0] for r in d.ranking][0] == d.sentence and len(d.ranking) == 2
        assert d.ranking[0][1] < d.ranking[1][1] and d.confidence == d.ranking[0][2] > 0.5
