"""``fep analyse pointers``: which cube each pointer of a checkpoint finds (``cfg.pointers``).

For each learned and held-out cell of the checkpoint's split (``analyse.cells_of``: its
validation cells when it set some aside) and each of ``scenes`` simulator scenes laid out as
``fep evaluate`` lays them out (seeds ``seed``, ``seed + 1``, ... on ``grid``), the first
observation and the PB the planner starts the sentence from (``Planner._goal_start`` with the
planner's default start: a learned sentence's trained PB, a held-out one's composed PB) give
the pointers' positions (``model.pointers``).  A pointer is on the cube nearest to it in the
camera image (the simulator's cubes through ``sim.camera_pixel``).  Pointer 0 is the one
trained towards the sentence's object (``pointer_weight``), pointer 1 towards a put's base:
per cell and per group (learned, held-out) the report gives the share of scenes where pointer
0 is on the object and, for puts, pointer 1 on the base, with the mean distance in camera
pixels (a cube is about 6 pixels across).  The PNG shows each cell's first scene with its
pointers marked (white: pointer 0, black: pointer 1).
"""

import os
import time

import numpy as np
import torch

from fep_language_robot.analyse import (DEFAULT_GRID, DEFAULT_SCENES, AnalyseError, cells_of,
                                        first_observations, load_for_scenes)
from fep_language_robot.core.language import encode
from fep_language_robot.data import model_to_camera
from fep_language_robot.montage import write_png
from fep_sim_bridge.sim import colour_of, named_cubes

DEFAULT_OUT = 'pointers.png'
UPSCALE = 3
COLUMNS = 8


def score(tasks, scenes, pixels, cubes):
    """Return one row per task: where its pointers landed over its ``scenes`` scenes.

    ``pixels`` (n * scenes, P, 2): the pointers in camera pixels; ``cubes``: one dict per scene,
    {cube id: (column, row)}.  A pointer is on a named cube when the nearest cube has its colour
    (so a put of one colour on itself counts either cube).
    """
    rows = []
    for i, task in enumerate(tasks):
        names = named_cubes(task)
        on, dist, nearest = np.zeros(len(names)), np.zeros(len(names)), []
        for s in range(scenes):
            k = i * scenes + s
            ids = list(cubes[k])
            at = np.array([cubes[k][c] for c in ids])                  # (cubes, 2)
            for p in range(min(len(names), pixels.shape[1])):
                d = np.linalg.norm(at - pixels[k, p], axis=1)
                near = colour_of(ids[int(d.argmin())])
                on[p] += near == colour_of(names[p])
                dist[p] += d[ids.index(names[p])]
                if p == 0:
                    nearest.append(near)
        n = min(len(names), pixels.shape[1])
        rows.append({'sentence': task.sentence,
                     'object': on[0] / scenes, 'object_px': dist[0] / scenes,
                     'base': on[1] / scenes if n > 1 else None,
                     'base_px': dist[1] / scenes if n > 1 else None,
                     'pointer0_nearest': max(set(nearest), key=nearest.count)})
    return rows


def summary(rows):
    """Return the mean shares and distances of ``rows`` (None for no rows or no puts)."""
    def mean(key):
        vals = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(vals)) if vals else None
    return {'cells': len(rows), 'object': mean('object'), 'object_px': mean('object_px'),
            'base': mean('base'), 'base_px': mean('base_px')}


def plot_pointers(tasks, scenes, frames, pixels, path):
    """Draw the first scene of each task with its pointers marked, as one PNG, atomically."""
    import cv2
    tiles = []
    for i, task in enumerate(tasks):
        k = i * scenes
        tile = np.kron(frames[k], np.ones((UPSCALE, UPSCALE, 1), np.uint8)).copy()
        for p, colour in zip(range(pixels.shape[1]), ((255, 255, 255), (0, 0, 0))):
            x, y = (pixels[k, p] * UPSCALE).round().astype(int)
            cv2.drawMarker(tile, (int(x), int(y)), colour, cv2.MARKER_CROSS, 14, 2)
        label = np.full((16, tile.shape[1], 3), 255, np.uint8)
        cv2.putText(label, task.sentence[:-2], (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.36,
                    (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([tile, label], 0))
    blank = np.full_like(tiles[0], 255)
    tiles += [blank] * (-len(tiles) % COLUMNS)
    rows = [np.concatenate(tiles[r:r + COLUMNS], 1) for r in range(0, len(tiles), COLUMNS)]
    write_png(path, np.concatenate(rows, 0))


def analyse_pointers(checkpoint=None, out=DEFAULT_OUT, scenes=DEFAULT_SCENES, seed=0,
                     grid=DEFAULT_GRID, device='cpu', log=None):
    """Report where the pointers of ``checkpoint`` land (see the module doc); return a dict.

    ``out``: the PNG's path (None: none).  Raises ``CheckpointError`` for a checkpoint that
    cannot be read, ``AnalyseError`` for one without pointers or without a split.
    """
    log = log or (lambda text: None)
    started = time.perf_counter()
    path, planner = load_for_scenes(checkpoint, scenes, grid, device, log)
    if not planner.cfg.pointers:
        raise AnalyseError(f'{path} has no pointers (trained without --set pointers=P)')
    _, _, learned, heldout = cells_of(planner.split, planner.trained_pb)
    tasks, scenes = learned + heldout, int(scenes)
    frames, joints, cubes = first_observations(tasks, scenes, int(seed), grid, log)
    log(f'pointers of {len(tasks)} sentence(s) x {scenes} scene(s)')
    goals = [t for t in tasks for _ in range(scenes)]
    _, x0 = planner._frames(frames)
    _, j0 = planner._joints(joints)
    words = torch.as_tensor(np.stack([encode(t) for t in goals]), device=planner.device)
    pb = planner._goal_start(goals, x0, j0, words)[2]
    with torch.no_grad():
        where = planner.model.pointers(x0, pb).view(len(goals), -1, 2).cpu().numpy()
    pixels = model_to_camera(where, planner.image_size)
    rows = score(tasks, scenes, pixels, cubes)
    for r, t in zip(rows, tasks):
        r['tag'] = 'learned' if t in learned else 'held-out'
    report = {'checkpoint': path, 'grid': grid, 'scenes': scenes, 'seed': int(seed),
              'start': planner.start, 'pointers': int(planner.cfg.pointers),
              'pointer_weight': float(planner.cfg.pointer_weight), 'cells': rows,
              'learned': summary(rows[:len(learned)]),
              'heldout': summary(rows[len(learned):])}
    if out:
        log(f'drawing {out}')
        plot_pointers(tasks, scenes, np.asarray(frames), pixels, out)
    report['figure'] = os.fspath(out) if out else None
    report['seconds'] = round(time.perf_counter() - started, 2)
    return report


def format_report(r):
    """Return the report as text: a line per group, then a line per cell."""
    def pct(v):
        return '-' if v is None else f'{100 * v:.0f} %'

    def px(v):
        return '-' if v is None else f'{v:.1f} px'
    lines = [f'{r["checkpoint"]}: {r["pointers"]} pointer(s), pointer_weight '
             f'{r["pointer_weight"]:g}; {r["scenes"]} scene(s) a cell, {r["grid"]} grid, start '
             f'{r["start"]}']
    for name in ('learned', 'heldout'):
        g = r[name]
        lines.append(f'{name}: {g["cells"]} cells; pointer 0 on the object {pct(g["object"])} '
                     f'({px(g["object_px"])} away), pointer 1 on a put\'s base '
                     f'{pct(g["base"])} ({px(g["base_px"])})')
    lines.append('')
    for c in r['cells']:
        lines.append(f'  {c["tag"]:8s} {c["sentence"]:24s} object {pct(c["object"]):>5s} '
                     f'({px(c["object_px"])}; mostly on {c["pointer0_nearest"]}), '
                     f'base {pct(c["base"]):>5s}')
    if r['figure']:
        lines.append(f'figure: {r["figure"]}')
    return '\n'.join(lines)
