"""The task drive: the parametric bias PB as a bias of every visual and proprioceptive layer.

Beyond the paper (``cfg.pb_drive``; the paper binds PB to the associative state only, eq. 30).
Measured on the yardstick (four grasp sentences sharing each scene): with PB reaching the arm
only through the binding, or as one more input of the layers' fused input maps (where its
weights get the fan-in scale of the whole input and PB ~ 0.1 moves the gates by ~0.01), the
generated joints did not depend on PB at all.  Here each layer gets its own small map from PB
to its gate biases (fan-in ``pb_dim``), added after the vision gates' normalisation so that the
norm does not cancel it: a sentence can select what a layer attends to from the first step.
PB is constant over a sequence, so the biases are computed once per rollout.  With
``cfg.drive_blocks`` 'verb' the drive reads the verb's block of PB alone (``pb_noun_dims``).
"""

from torch import nn

from fep_language_robot.model.vision import N_GATES


class TaskDrive(nn.Module):
    """Maps PB (B, pb_dim) to gate biases of each vision and proprio layer."""

    def __init__(self, cfg):
        super().__init__()
        self.width = cfg.pb_dim - (cfg.pb_noun_dims if cfg.drive_blocks == 'verb' else 0)
        self.vision = nn.ModuleList(nn.Linear(self.width, N_GATES * c)
                                    for c in cfg.vision_channels)
        self.proprio = nn.ModuleList(nn.Linear(self.width, N_GATES * u)
                                     for u in cfg.proprio_units)

    def forward(self, pb):
        """Return (vision biases [(B, 4C, 1, 1)], proprio biases [(B, 4U)])."""
        pb = pb[:, :self.width]
        return ([m(pb)[:, :, None, None] for m in self.vision], [m(pb) for m in self.proprio])
