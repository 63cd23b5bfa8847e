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
import torch.nn.functional as F


def pixel_grid(h, w):
    """Return the (x, y) in [-1, 1] of every pixel of an h x w map, (h * w, 2) row-major."""
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing='ij')
    return torch.stack([xs.flatten(), ys.flatten()], 1)


def soft_argmax(h, log_temp, grid):
    """Return the expected (x, y) of each channel of h (B, C, H, W) as (B, 2C)."""
    logits = h.flatten(2) / log_temp.exp().view(1, -1, 1)   # (B, C, HW)
    return (torch.softmax(logits, -1) @ grid).flatten(1)


# Outside training the pointers read a window around their map's peak, each skipping what the
# pointers before it took where its map has a second peak at least half as high as its first;
# in [-1, 1] units a cube is about 0.2 across, two cubes' centres at least 0.27 apart
# (sim.MIN_SPACING seen by the camera).
PEAK_WINDOW = 0.12
PEAK_SKIP = 0.15
PEAK_SECOND = 0.5


def peak_argmax(h, log_temp, grid):
    """Return the expected (x, y) of each channel of h (B, C, H, W) near its peak, as (B, 2C).

    Channel c's softmax is cut to ``PEAK_WINDOW`` around its largest value (then around that
    window's mean).  Where the map has a second peak (at least ``PEAK_SECOND`` of the first)
    outside ``PEAK_SKIP`` of the positions of channels 0..c-1, it goes there instead: with two
    equal peaks (put Y on Y: two cubes of one colour) the channels land one on each cube, not
    between them; with one peak it is ``soft_argmax`` but for the tails.
    """
    temp = log_temp.exp()
    taken = torch.zeros_like(h[:, 0].flatten(1), dtype=torch.bool)   # (B, HW)
    out = []
    for m, t in zip(h.flatten(2).unbind(1), temp):                   # m: (B, HW)
        rest = m.masked_fill(taken, float('-inf'))
        second = rest.amax(-1, keepdim=True) >= PEAK_SECOND * m.amax(-1, keepdim=True)
        m = torch.where(second, rest, m)
        xy = grid[m.argmax(-1)]                                       # (B, 2)
        for _ in range(2):      # the window, then again around its mean (a flat peak's corner)
            near = (grid - xy[:, None]).norm(dim=-1) <= PEAK_WINDOW
            xy = torch.softmax(m.masked_fill(~near, float('-inf')) / t, -1) @ grid
        taken = taken | ((grid - xy[:, None]).norm(dim=-1) < PEAK_SKIP)
        out.append(xy)
    return torch.cat(out, 1)


class Keypoints(nn.Module):
    """Soft-argmax (x, y) in [-1, 1] of every channel of each visual layer."""

    def __init__(self, cfg, shapes):
        super().__init__()
        # Softmax over h / temperature; h lies in (-1, 1), so start sharp (cfg.keypoint_temp).
        start = math.log(cfg.keypoint_temp)
        self.log_temp = nn.ParameterList(nn.Parameter(torch.full((c,), start))
                                         for c, _, _ in shapes)
        for i, (_, h, w) in enumerate(shapes):
            self.register_buffer(f'grid{i}', pixel_grid(h, w), persistent=False)

    def dims(self):
        """Return the number of keypoint values of each layer (2 per channel)."""
        return [2 * t.shape[0] for t in self.log_temp]

    def forward(self, i, h):
        """Return the keypoints (B, 2C) of layer ``i``'s maps h (B, C, H, W)."""
        return soft_argmax(h, self.log_temp[i], getattr(self, f'grid{i}'))


# The scene keypoints' starting temperature, in standard deviations of a map: at 0.25 the
# softmax of a map is on its few most outstanding pixels.
SCENE_TEMP = 0.25


class SceneKeypoints(nn.Module):
    """Keypoints of the first observed frame, through two convolutions of their own.

    Beyond the paper (``cfg.scene_keypoints``).  The visual layers' maps are trained by the
    frame prediction, in which VWM-1 carries the still cubes, so their keypoints follow the arm
    and only the weak joint gradient can turn them to the cubes (docs/experiments.md, "What the
    plateau waits for").  These maps serve the joints alone: the frame a plan starts
    from says where every cube is, and the proprioceptive layers read it at every step.
    """

    def __init__(self, cfg):
        super().__init__()
        c = cfg.scene_keypoints
        self.conv1 = nn.Conv2d(3, 2 * c, 5, padding=2)
        self.conv2 = nn.Conv2d(2 * c, c, 3, padding=1)
        self.log_temp = nn.Parameter(torch.full((c,), math.log(SCENE_TEMP)))
        self.register_buffer('grid', pixel_grid(cfg.image_size, cfg.image_size),
                             persistent=False)

    def dims(self):
        """Return the number of keypoint values (2 per channel)."""
        return 2 * self.log_temp.shape[0]

    def forward(self, frame):
        """Return the keypoints (B, 2C) of model frames (B, 3, N, N) in [-1, 1]."""
        h = self.conv2(F.relu(self.conv1(frame)))                   # (B, C, N, N)
        return soft_argmax(standardise(h), self.log_temp, self.grid)


def standardise(h):
    """Return maps h (B, C, H, W) in standard deviations of each map.

    So that a map peaks where the frame stands out (a cube on the table) however small its
    weights: at the start most channels follow something of the scene (on tanh maps at the
    visual keypoints' temperature they sat near the image's centre).
    """
    return (h - h.mean((2, 3), keepdim=True)) / (h.std((2, 3), keepdim=True) + 1e-5)


# The pointers' colour features of the first frame, from which PB picks each pointer's map.
POINTER_FEATURES = 8


class Pointers(nn.Module):
    """Where the cubes a sentence names are: soft-argmax positions of PB-selected frame maps.

    Beyond the paper (``cfg.pointers``).  Each of P pointers is a map of the first frame, a
    PB-weighted sum of a few colour features, and its soft-argmax (x, y).  With additive PBs
    the map is linear in the verb's and the noun's part, so a noun's part can pick its cube's
    colour whatever the verb; the proprioceptive layers then get the named cube's position as
    two numbers, the same for a composition never learned as for a learned one, where the
    visual layers' keypoints find it only through gates the whole sentence biases.  With two,
    one can follow the object and one a put's base (``cfg.pointer_blocks``: the base's from the
    verb's block of PB only, and the object's from the noun's).  Trained on the whole map (its
    training term pulls each pointer to its cube); outside training each reads its own peak
    (``peak_argmax``), so that put Y on Y points at two cubes, not between them.
    """

    def __init__(self, cfg):
        super().__init__()
        p, f = cfg.pointers, POINTER_FEATURES
        # Replicated borders: a zero border would be an edge in every frame, a peak to point to.
        self.conv1 = nn.Conv2d(3, 2 * f, 5, padding=2, padding_mode='replicate')
        self.conv2 = nn.Conv2d(2 * f, f, 3, padding=1, padding_mode='replicate')
        self.query = nn.Linear(cfg.pb_dim, p * f)
        # Which PB dims each pointer's query reads (cfg.pointer_blocks): (P * F, pb_dim).
        reads = torch.ones(p, cfg.pb_dim)
        k = cfg.pb_noun_dims
        if cfg.pointer_blocks == 'both':
            reads[0, :-k] = 0.0                         # the object: the noun's block
        if cfg.pointer_blocks in ('both', 'base'):
            reads[1, -k:] = 0.0                         # a put's base: the verb's block
        self.register_buffer('reads', reads.repeat_interleave(f, 0), persistent=False)
        self.log_temp = nn.Parameter(torch.full((p,), math.log(SCENE_TEMP)))
        self.register_buffer('grid', pixel_grid(cfg.image_size, cfg.image_size),
                             persistent=False)

    def dims(self):
        """Return the number of pointer values (2 per pointer)."""
        return 2 * self.log_temp.shape[0]

    def maps(self, frame, pb):
        """Return the maps that PB selects in a frame: (B, P, N, N), in standard deviations."""
        b, n = frame.shape[0], frame.shape[-1]
        h = self.conv2(F.relu(self.conv1(frame)))                   # (B, F, N, N)
        q = F.linear(pb, self.query.weight * self.reads, self.query.bias)
        q = q.view(b, -1, h.shape[1])                               # (B, P, F)
        return standardise((q @ h.flatten(2)).view(b, -1, n, n))    # (B, P, N, N)

    def forward(self, frame, pb):
        """Return the positions (B, 2P) in [-1, 1] the PBs (B, pb_dim) point to in frame."""
        place = soft_argmax if self.training else peak_argmax
        return place(self.maps(frame, pb), self.log_temp, self.grid)
