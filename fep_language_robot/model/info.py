"""``fep model-info``: every layer's size and parameter count."""

from fep_language_robot.model.network import Model


def layer_table(cfg):
    """Return (rows, total): one row per module with its own parameters, and the total count.

    A row is {name, type, shape, params} with ``shape`` the module's size description.
    """
    model = Model(cfg)
    rows = []
    for name, mod in model.named_modules():
        own = list(mod.parameters(recurse=False))
        if not own:
            continue
        rows.append({'name': name, 'type': type(mod).__name__, 'shape': mod.extra_repr(),
                     'params': sum(p.numel() for p in own)})
    return rows, sum(p.numel() for p in model.parameters())


def format_table(cfg, rows, total):
    """Return the text table of ``fep model-info``."""
    width = max(len(r['name']) for r in rows)
    lines = [f'{"layer".ljust(width)}  {"params":>10}  type: size']
    for r in rows:
        lines.append(f'{r["name"].ljust(width)}  {r["params"]:>10,}  {r["type"]}: {r["shape"]}')
    lines.append(f'{"total".ljust(width)}  {total:>10,}')
    ablated = [k for k in ('use_attention', 'use_vwm1', 'use_vwm2') if not getattr(cfg, k)]
    if ablated:
        lines.append('ablation: ' + ', '.join(f'{k} = False' for k in ablated))
    return '\n'.join(lines)
