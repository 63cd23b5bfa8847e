"""The one device picker of training, inference and the benchmarks."""

import torch


def pick_device(device='auto', local_rank=None):
    """Return a torch.device for ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.

    ``auto``: CUDA when present, else the CPU; with ``local_rank`` (a distributed process),
    that rank's GPU.  A device that does not exist here raises ValueError.
    """
    if device in (None, 'auto'):
        if not torch.cuda.is_available():
            return torch.device('cpu')
        if local_rank is None:
            return torch.device('cuda')
        return torch.device('cuda', local_rank % torch.cuda.device_count())
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f'unknown device "{device}": {e}') from None
    if dev.type == 'cuda' and not torch.cuda.is_available():
        raise ValueError(f'device "{device}" asked for, but CUDA is not available here')
    return dev
