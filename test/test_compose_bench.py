"""fep bench compose end to end on a tiny problem: data of the learned cells only, report."""

import json

import pytest

from fep_language_robot.bench_compose import compose_bench, format_result
from fep_language_robot.data import load_bags

TINY = {'T': 10, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'pb_noun_dims': 2}


@pytest.mark.timeout(600)
def test_compose_bench_holds_the_compositions_out_and_judges_them(tmp_path):
    r = compose_bench(tmp_path, overrides=TINY, epochs=1, per_cell=1, scenes=1,
                      starts=('model', 'compose'), describe=False, progress=False,
                      log=lambda text: None)
    assert r['heldout'] == ['grasp red .', 'move red left .', 'move purple left .']
    assert len(r['learned']) == 12 and not set(r['learned']) & set(r['heldout'])
    # A held-out composition reaches training in no form: no demo of it in the data.
    data = load_bags(tmp_path / 'data', T=TINY['T'])
    assert set(data.sentences) == set(r['learned']) and r['sequences'] == 12
    res = r['results']
    assert set(res) == {'learned train', 'learned test', 'held out train model',
                        'held out train compose', 'held out test model',
                        'held out test compose'}
    for name, f in res.items():
        assert f['n'] == (12 if name.startswith('learned') else 3), (name, f)
        assert 0.0 <= f['success'] <= 1.0 and f['vp_error'] > 0
    assert set(res['held out test compose']['cells']) == set(r['heldout'])
    assert json.loads((tmp_path / 'compose.json').read_text())['epochs'] == 1
    assert (tmp_path / 'pb_space.png').stat().st_size > 1000
    assert '| held out test compose | 3 |' in format_result(r)
