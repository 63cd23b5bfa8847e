"""Train a tiny model on synthetic data; run under torchrun (DDP) or alone (the reference).

Usage: ``python test/model_ddp_worker.py OUT`` or ``torchrun --nproc_per_node 2 ... OUT``.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from model_synth import NO_POINTERS, make_data  # noqa: E402

from fep_language_robot.model.config import load_config  # noqa: E402
from fep_language_robot.train import train  # noqa: E402

TINY = {'T': 5, 'vision_channels': [2, 4, 4], 'proprio_units': [16, 8, 8], 'd_dim': 8,
        'z_dim': 3, 'readout_hidden': 8, 'lang_units': 8, 'pb_dim': 4, 'batch_size': 4,
        'pb_noun_dims': 2,
        'checkpoint_every': 100, 'num_threads': 1, **NO_POINTERS}

if __name__ == '__main__':
    cfg = load_config('cpu', TINY)
    train(make_data(8, cfg.T, seed=3, size=cfg.image_size), cfg, sys.argv[1], seed=5, epochs=3,
          progress=False)
