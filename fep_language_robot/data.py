"""The dataset loader: rosbag2 bags of demonstrations in, model-ready tensors out.

This is the one loader used by training, evaluation and the tests.
"""

from dataclasses import dataclass, field

import torch


@dataclass
class SequenceData:
    """Demonstrations as tensors, in the model's conventions.

    frames: uint8 (N, T, 3, H, W), RGB.  joints: float32 (N, T, J) normalised to [0, 1] per joint
    in ``JOINT_NAMES`` order with ``joint_ranges`` (J, 2) of (low, high) in radians / metres.
    words: int64 (N, 5) word indices of each sentence.  meta: one dict per sequence (bag, seed,
    grid, scene cells, ...) so that a demo can be regenerated.
    """

    frames: torch.Tensor
    joints: torch.Tensor
    joint_ranges: torch.Tensor
    words: torch.Tensor
    sentences: list
    meta: list = field(default_factory=list)

    def __len__(self):
        return self.frames.shape[0]

    def subset(self, index):
        """Return the sequences at ``index`` (a list of ints) as a new SequenceData."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return SequenceData(self.frames[idx], self.joints[idx], self.joint_ranges,
                            self.words[idx], [self.sentences[i] for i in index],
                            [self.meta[i] for i in index] if self.meta else [])
