"""Damaged bags: every intact chunk is read, repaired into a new bag, and the damage reported."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fep_language_robot.data import BagDamageWarning, DatasetError, load_bags
from fep_sim_bridge import bags

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'sample'


def damaged_copy(tmp_path, name, edit):
    """A copy of the sample bag whose .mcap is ``edit(bytes)``; metadata.yaml kept."""
    path = tmp_path / name
    shutil.copytree(SAMPLE, path)
    mcap = path / 'sample.mcap'
    mcap.write_bytes(edit(mcap.read_bytes()))
    return path


def garbage_at(fraction, n=16):
    def edit(data):
        k = int(len(data) * fraction)
        return data[:k] + b'\xab' * n + data[k + n:]
    return edit


def garbage_in_chunk(fraction, n=16):
    """Garbage in the middle of the chunk nearest to ``fraction`` of the file (not between)."""
    from mcap.reader import make_reader
    with open(SAMPLE / 'sample.mcap', 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    size = (SAMPLE / 'sample.mcap').stat().st_size
    c = min(chunks, key=lambda c: abs(c.chunk_start_offset - fraction * size))
    k = c.chunk_start_offset + c.chunk_length // 2

    def edit(data):
        return data[:k] + b'\xab' * n + data[k + n:]
    return edit


def fep(*args):
    return subprocess.run([sys.executable, '-m', 'fep_language_robot.cli', *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


@pytest.mark.timeout(300)
def test_garbage_in_the_middle_loses_one_chunk_only(tmp_path):
    total = sum(1 for _ in bags.read_raw(SAMPLE))
    path = damaged_copy(tmp_path, 'mid', garbage_in_chunk(0.3))
    original = (path / 'sample.mcap').read_bytes()
    report = {}
    n = sum(1 for _ in bags.read_raw(path, report=report))
    assert report['damaged'] and not report['complete']
    assert report['chunks_bad'] == 1 and report['chunks_read'] >= 50
    assert n + report['messages_lost'] == total and report['messages_lost'] > 0
    # fep inspect: the damage on stderr with counts, the table still there, exit 0.
    out = fep('inspect', path)
    assert out.returncode == 0 and 'episodes: ' in out.stdout
    assert 'warning' in out.stderr and f'{report["messages_lost"]} messages lost' in out.stderr
    # The loader warns and skips only the episodes that touch the lost chunk.
    with pytest.warns(BagDamageWarning, match='damaged'):
        data = load_bags(path, T=50)
    assert 36 <= len(data) < 40
    # fep repair writes a new bag with every intact message; the original stays as it was.
    out = fep('repair', path)
    assert out.returncode == 0, out.stderr
    assert f'{n} messages recovered' in out.stdout and 'not recovered' in out.stdout
    assert (path / 'sample.mcap').read_bytes() == original
    fixed = tmp_path / 'mid_repaired'
    assert bags.bag_summary(fixed)['complete']
    from rosbags.rosbag2 import Reader
    with Reader(fixed) as r:
        assert r.message_count == n
    with pytest.raises(bags.BagError, match='exists already'):
        bags.repair(path)                      # the output exists: never overwritten


@pytest.mark.timeout(300)
def test_damaged_magic_and_end_lose_nothing(tmp_path):
    total = sum(1 for _ in bags.read_raw(SAMPLE))
    for name, edit in (('magic', lambda d: b'\0' * 8 + d[8:]),
                       ('end', lambda d: d[:-20] + b'\x11' * 20)):
        path = damaged_copy(tmp_path, name, edit)
        report = {}
        assert sum(1 for _ in bags.read_raw(path, report=report)) == total, name
        assert report['damaged'] and report['messages_lost'] == 0, name
        r = bags.repair(path)
        assert r['messages'] == total and Path(r['out']).name == f'{name}_repaired'
        assert bags.bag_summary(r['out'])['complete']
        assert len(load_bags(r['out'], T=50)) == 40


@pytest.mark.timeout(300)
def test_nothing_usable_and_not_mcap(tmp_path):
    # Valid magic, everything after it garbage: inspect exits 1, the loader raises.
    path = damaged_copy(tmp_path, 'gone', lambda d: d[:8] + b'\xab' * (len(d) - 8))
    out = fep('inspect', path)
    assert out.returncode == 1 and 'nothing readable' in out.stderr
    with pytest.raises(DatasetError, match='nothing readable'):
        load_bags(path)
    assert fep('repair', path).returncode == 2 and not (tmp_path / 'gone_repaired').exists()
    # A file that is not MCAP at all is said to be so.
    junk = tmp_path / 'junk'
    junk.mkdir()
    (junk / 'junk.mcap').write_bytes(b'not a bag at all\n' * 50)
    out = fep('inspect', junk)
    assert out.returncode == 2 and 'is not an MCAP file' in out.stderr
    with pytest.raises(DatasetError, match='not an MCAP file'):
        load_bags(junk)
    # Unless asked to skip unreadable bags, with a warning.
    with pytest.warns(BagDamageWarning, match='not an MCAP file'):
        assert len(load_bags([junk, SAMPLE], skip_unreadable=True)) == 40


@pytest.mark.timeout(300)
def test_inspect_complete_mcap_without_metadata_and_broken_pipe(tmp_path):
    path = tmp_path / 'nometa'
    path.mkdir()
    shutil.copy(SAMPLE / 'sample.mcap', path / 'nometa.mcap')
    out = fep('inspect', '--json', path)
    info = json.loads(out.stdout)
    assert out.returncode == 0 and not info['complete'] and not info['damaged']
    assert 'metadata.yaml' in info['error'] and 'None' not in fep('inspect', path).stdout
    cmd = f'{sys.executable} -m fep_language_robot.cli inspect {SAMPLE} | head -2'
    piped = subprocess.run(cmd, shell=True, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert len(piped.stdout.splitlines()) == 2 and 'Traceback' not in piped.stderr
