"""Spatial soft-argmax keypoints: each visual feature map as the expected (x, y) of its activity.

Beyond the paper (``cfg.keypoints``), in the manner of deep spatial autoencoders for
visuomotor learning (Levine et al. 2016, Finn et al. 2016): the proprioceptive layer l reads,
besides the flattened visual layer l, the soft-argmax position of each of its channels.  A
flattened map gives an object's position only as a lookup table over pixels, learned from the
few positions seen in training; a keypoint gives it as two numbers that vary smoothly with the
position, which is what the joint angles of a reach are a function of.  With the task drive
(model/task.py) a sentence can make a channel respond to the named cube, so that its keypoint
is where the gripper must go.
"""

import math

import torch
from torch import nn


class Keypoints(nn.Module):
    """Soft-argmax (x, y) in [-1, 1] of every channel of each visual layer."""

    def __init__(self, cfg, shapes):
        super().__init__()
        # Softmax over h / temperature; h lies in (-1, 1), so start sharp (cfg.keypoint_temp).
        start = math.log(cfg.keypoint_temp)
        self.log_temp = nn.ParameterList(nn.Parameter(torch.full((c,), start))
                                         for c, _, _ in shapes)
        for i, (_, h, w) in enumerate(shapes):
            ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w),
                                    indexing='ij')
            self.register_buffer(f'grid{i}', torch.stack([xs.flatten(), ys.flatten()], 1),
                                 persistent=False)

    def dims(self):
        """Return the number of keypoint values of each layer (2 per channel)."""
        return [2 * t.shape[0] for t in self.log_temp]

    def forward(self, i, h):
        """Return the keypoints (B, 2C) of layer ``i``'s maps h (B, C, H, W)."""
        logits = h.flatten(2) / self.log_temp[i].exp().view(1, -1, 1)   # (B, C, HW)
        return (torch.softmax(logits, -1) @ getattr(self, f'grid{i}')).flatten(1)
