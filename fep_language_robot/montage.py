"""Pictures of plans: imagined frames in a row above the frames a camera saw, as PNG.

Used by ``make demo`` (imagined against the camera during execution) and ``fep evaluate
--montage`` (imagined against the demonstrator's frames of the same scene).
"""

import re

import cv2
import numpy as np

from fep_language_robot.core.atomic import write_bytes

# Every FRAME_EVERY-th instant goes into a picture, each frame upscaled UPSCALE times.
FRAME_EVERY = 5
UPSCALE = 3
GAP_PX = 4


def montage(imagined, observed, every=FRAME_EVERY, scale=UPSCALE, gap=GAP_PX):
    """Return one RGB image: imagined frames (T, H, W, 3) in a row above the observed ones.

    Every ``every``-th instant (and the last) is shown, each frame upscaled ``scale`` times;
    ``observed`` None: the imagined row alone.
    """
    imagined = np.asarray(imagined)
    idx = sorted(set(range(0, len(imagined), every)) | {len(imagined) - 1})

    def row(frames):
        tiles = [np.kron(frames[i], np.ones((scale, scale, 1), np.uint8)) for i in idx]
        h = tiles[0].shape[0]
        sep = np.full((h, gap, 3), 255, np.uint8)
        return np.concatenate(sum(([t, sep] for t in tiles), [])[:-1], axis=1)
    top = row(imagined)
    if observed is None:
        return top
    bottom = row(np.asarray(observed))
    sep = np.full((gap, top.shape[1], 3), 255, np.uint8)
    return np.concatenate([top, sep, bottom], axis=0)


def write_png(path, rgb):
    """Write an RGB uint8 image as PNG atomically (temporary file, then rename)."""
    ok, data = cv2.imencode('.png', np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError(f'could not encode {path}')
    write_bytes(path, data.tobytes())


def png_name(i, sentence):
    """Return the PNG file name of goal ``i``: ``01_put_red_on_green.png``."""
    return f'{i + 1:02d}_' + '_'.join(re.findall(r'[a-z]+', sentence.lower())) + '.png'
