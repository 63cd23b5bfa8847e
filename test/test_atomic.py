"""Atomic files: a failed write leaves the old file whole and no temporary file behind."""

import os

import pytest

from fep_language_robot.core.atomic import atomic_path, write_text


def test_write_replaces_whole_file(tmp_path):
    target = tmp_path / 'a.txt'
    write_text(target, 'old')
    write_text(target, 'new')
    assert target.read_text() == 'new'
    assert os.listdir(tmp_path) == ['a.txt']


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / 'a.png'
    write_text(target, 'old')
    with pytest.raises(RuntimeError):
        with atomic_path(target, '.png') as tmp:
            assert tmp.endswith('.png')
            with open(tmp, 'w') as f:
                f.write('half')
            raise RuntimeError('killed mid-write')
    assert target.read_text() == 'old'
    assert os.listdir(tmp_path) == ['a.png']
