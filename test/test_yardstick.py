"""fep bench yardstick end to end on a tiny problem: data, training, resume, new scenes."""

import json

import pytest

from fep_language_robot.bench_yardstick import SENTENCES, format_result, yardstick

TINY = {'T': 5, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'keypoints_only': True,
        'pb_noun_dims': 2}


@pytest.mark.timeout(600)
def test_yardstick_trains_resumes_and_judges_new_scenes(tmp_path):
    r = yardstick(tmp_path, overrides=TINY, epochs=1, scenes=1, heldout=1, progress=False,
                  log=lambda text: None)
    y, n = r['yardstick'], r['new_scenes']
    assert y['epochs'] == 1 and y['scenes'] == 1
    assert r['sequences'] == len(SENTENCES) == n['plans']   # every sentence, one shared scene
    assert 0.0 <= n['success'] <= 1.0 and 0.0 < n['joint_mae'] < 1.0
    assert n['contrast'] is not None and n['demo_contrast'] > 0.0   # they share the new scene
    assert 0.0 < n['baselines']['mean_trajectory'] < 1.0
    assert y['passed'] == (n['success'] >= 0.8 and n['contrast'] >= 0.05)
    assert json.loads((tmp_path / 'yardstick.json').read_text())['yardstick'] == y
    assert 'new scenes: 4 plans executed' in format_result(r)
    # A finished run is only judged again; more epochs resume it.
    again = yardstick(tmp_path, overrides=TINY, epochs=2, scenes=1, heldout=1, progress=False,
                      log=lambda text: None)
    assert again['yardstick']['epochs'] == 2
    lines = (tmp_path / 'run' / 'metrics.jsonl').read_text().splitlines()
    assert [json.loads(x)['epoch'] for x in lines] == [1, 2]
