"""Atomic files: write to a temporary file in the same folder, then rename over the target.

A reader (or a run killed at any moment) sees either the old file or the whole new one, never a
half-written file.  Every file the project writes outside bags goes through here.
"""

import contextlib
import os


@contextlib.contextmanager
def atomic_path(path, suffix=''):
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    ``suffix`` keeps an extension for writers that choose the format by it (e.g. ``.png``).
    On an error the temporary file is removed and ``path`` is left as it was.
    """
    path = os.fspath(path)
    tmp = f'{path}.tmp{os.getpid()}{suffix}'
    try:
        yield tmp
        with open(tmp, 'rb') as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_bytes(path, data):
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, 'wb') as f:
        f.write(data)


def write_text(path, text):
    """Write ``text`` to ``path`` atomically."""
    write_bytes(path, text.encode())
