"""One training step: the state it works on and the update of the weights and of the table."""

from dataclasses import dataclass

import torch

from fep_language_robot.model.loss import TERMS, free_energy
from fep_language_robot.model.network import to_model_frames
from fep_language_robot.training.distributed import mean_over_ranks
from fep_language_robot.training.seeds import step_noise
from fep_language_robot.training.table import RowAdam, clip_, project_pb, tie_pb_grads


@dataclass
class TrainState:
    """What every training step works on: model, optimisers, table and the data on the device.

    ``ddp_model`` is ``model`` itself, or its DDP wrapper in a distributed run; ``groups`` the
    sentence index of every sequence (tied PBs); ``pb_basis`` the verb-noun structure the PBs
    are kept on (``cfg.pb_additive``, ``table.additive_basis``); ``cubes`` the (targets, mask)
    of ``data.named_cube_points`` for the pointers' term (``cfg.pointer_weight``), or None;
    ``rank`` and ``world`` the process's place.
    """

    cfg: object
    model: object
    ddp_model: object
    optimizer: object
    table_opt: RowAdam
    table: dict
    frames: torch.Tensor
    joints: torch.Tensor
    codes: torch.Tensor
    words: torch.Tensor
    seed: int = 0
    groups: torch.Tensor = None
    pb_basis: list = None
    cubes: tuple = None
    rank: int = 0
    world: int = 1


def make_optimizers(cfg, model, table):
    """Return (Adam of the weights, RowAdam of the table) with the configuration's settings."""
    betas = (0.9, cfg.adam_beta2)
    return (torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=betas,
                             weight_decay=cfg.weight_decay),
            RowAdam(table, cfg.lr_table, betas=betas))


def train_step(s, batch, epoch, step, focal):
    """Run one optimisation step of ``TrainState`` ``s`` on a global batch; return its terms."""
    cfg, rank, world = s.cfg, s.rank, s.world
    device = s.frames.device
    local = batch[rank::world]
    n = cfg.T_at(epoch)                 # frames of each sequence this epoch (curriculum)
    eps = step_noise(cfg, len(batch), s.seed, epoch, step)[rank::world, :n - 1].to(device)
    rows = {k: s.table[k][local].clone().requires_grad_(True) for k in s.table}
    x = to_model_frames(s.frames[local, :n])
    j = s.joints[local, :n]
    out = s.ddp_model(rows['a_mu'][:, :n - 1], rows['a_sigma'][:, :n - 1], rows['pb'], x, j,
                      eps=eps, obs_ratio=cfg.obs_ratio_at(epoch))
    cubes = None if s.cubes is None else tuple(c[local] for c in s.cubes)
    terms = free_energy(cfg, out, x[:, 1:], s.codes[local][:, 1:n], s.words[local], rows['pb'],
                        focal=focal, batch_total=len(batch) / world, cubes=cubes)
    s.optimizer.zero_grad(set_to_none=True)
    terms['total'].backward()
    # Table gradients of the whole global batch, identical on every rank.
    grads = {}
    for k, r in rows.items():
        g = torch.zeros((len(batch),) + r.shape[1:], device=device)
        g[rank::world] = r.grad
        grads[k] = g
    if world > 1:
        flat = mean_over_ranks(torch.cat([g.flatten() for g in grads.values()]), world)
        off = 0
        for k, g in grads.items():
            grads[k] = flat[off:off + g.numel()].view_as(g)
            off += g.numel()
    clip_(list(grads.values()), cfg.grad_clip)
    rows = batch.to(device)
    if cfg.pb_per_sentence and s.groups is not None:
        pb_rows, grads['pb'] = tie_pb_grads(s.groups, rows, grads['pb'])
        rows = {'a_mu': rows, 'a_sigma': rows, 'pb': pb_rows}
    s.table_opt.step(rows, grads)
    if s.pb_basis is not None:
        project_pb(s.table, s.pb_basis)
    torch.nn.utils.clip_grad_norm_(s.model.parameters(), cfg.grad_clip)
    s.optimizer.step()
    vals = mean_over_ranks(torch.stack([terms[k].detach() for k in TERMS + ('total',)]), world)
    return dict(zip(TERMS + ('total',), vals.tolist()))
