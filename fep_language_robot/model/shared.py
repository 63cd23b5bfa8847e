"""Weights used at every step of a rollout, with their gradients formed once per rollout.

Autograd forms the gradient of a weight used at each of the S steps of a rollout S times and
adds each into the gradient (reading and writing the whole weight every time); for the large
lateral maps of the paper preset that is about a third of a training step.  Here each step's
product keeps its input and its output gradient, and the weight's gradient is formed once, after
the backward pass has been through every step, as one product of the stacked rows: the same
sum in one pass over the weight.  Measured here (one thread, 49 steps, backward of the
products alone): 0.71 -> 0.20 s for the paper preset's largest map (256 -> 25,600, batch 8),
0.84 -> 0.43 s for its proprioceptive input map; about even for the cpu preset's small maps.
The same for convolutions was measured slower (one large weight-gradient convolution costs more
than 49 small ones with oneDNN here), so they are left to autograd.

With a lower dtype (``cfg.product_dtype`` bfloat16) the weight is cast once per rollout and each
step's forward product and input gradient run in it (half the weight traffic; AMX units do bf16
products several times faster); the weight gradient is still formed in float32 from float32 rows.

A per-rollout token carries this: every step's product depends on it, so autograd runs the
token's backward (which forms the weight and bias gradients) only after all the steps' backward.
Only while gradients are recorded and the weight needs one; otherwise, and under
``torch.compile`` (``defer=False``), a step is a plain ``F.linear``.
"""

import torch
from torch import nn
import torch.nn.functional as F


class _Token(torch.autograd.Function):
    """A scalar that every step's product depends on; its backward forms the weight gradient.

    ``rows`` collects (input, output gradient) of every step's backward.
    """

    @staticmethod
    def forward(ctx, weight, bias, rows):
        ctx.rows, ctx.bias, ctx.dtype = rows, bias is not None, weight.dtype
        return weight.new_zeros(())

    @staticmethod
    def backward(ctx, _):
        if not ctx.rows:
            return None, None, None
        x = torch.cat([r[0] for r in ctx.rows])
        g = torch.cat([r[1] for r in ctx.rows])
        ctx.rows.clear()
        grad_w = (g.t() @ x.to(g.dtype)).to(ctx.dtype)
        return grad_w, (g.sum(0).to(ctx.dtype) if ctx.bias else None), None


class _Product(torch.autograd.Function):
    """x W^T + b of one step; the backward gives x its gradient and keeps (x, g) for the token.

    The rows are kept only when this backward pass will run the token's (not for a backward
    that stops short of the weights, e.g. ``autograd.grad`` of the inputs alone).  ``w_low``:
    the weight in a lower dtype for the products (None: the weight itself).
    """

    @staticmethod
    def forward(ctx, token, x, weight, bias, rows, w_low):
        ctx.save_for_backward(x, weight if w_low is None else w_low)
        ctx.rows, ctx.token, ctx.low = rows, token.grad_fn, w_low is not None
        if w_low is None:
            return F.linear(x, weight, bias)
        y = F.linear(x.to(w_low.dtype), w_low).to(x.dtype)
        return y if bias is None else y + bias

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        if _will_run(ctx.token):
            # detached unless the backward itself is recorded (create_graph)
            keep = (x, g) if torch.is_grad_enabled() else (x.detach(), g.detach())
            ctx.rows.append(keep)
        grad_x = None
        if ctx.needs_input_grad[1]:
            low = weight.dtype if ctx.low else g.dtype
            grad_x = (g.to(low) @ weight.to(low)).to(x.dtype)
        return g.new_zeros(()), grad_x, None, None, None, None


def _will_run(node):
    """Whether the running backward pass will execute autograd ``node``."""
    check = getattr(torch._C, '_will_engine_execute_node', None)
    return True if check is None else check(node)


def _recording(weight):
    """Whether a rollout's products of ``weight`` build a graph that needs its gradient."""
    return torch.is_grad_enabled() and weight.requires_grad


class StepProduct:
    """``F.linear(x, weight, bias)`` for every step of one rollout (see the module doc)."""

    def __init__(self, weight, bias=None, defer=True, low=None):
        self.weight, self.bias = weight, bias
        self.defer = defer and _recording(weight)
        if self.defer:
            self.rows = []
            self.token = _Token.apply(weight, bias, self.rows)
            self.w_low = (None if low is None or low == weight.dtype
                          else weight.detach().to(low))

    def __call__(self, x):
        """Return x W^T + b (x: (B, in))."""
        if not self.defer:
            return F.linear(x, self.weight, self.bias)
        return _Product.apply(self.token, x, self.weight, self.bias, self.rows, self.w_low)


class StepLinear(nn.Linear):
    """An ``nn.Linear`` used at every step of a rollout, between ``begin`` and ``end``.

    The rollout's product is state of the module: one rollout at a time per model (two threads
    that train one model at once would mix their rows).
    """

    product = None

    def begin(self, defer=True, low=None):
        """Start a rollout: its steps share one deferred weight gradient (if ``defer``).

        ``low``: the dtype of the steps' products (None: the weight's; see the module doc).
        """
        self.product = StepProduct(self.weight, self.bias, low=low) if defer else None

    def end(self):
        """End the rollout (its graph keeps what its backward needs)."""
        self.product = None

    def forward(self, x):
        """Apply the map (deferred inside a rollout begun with ``begin``)."""
        if self.product is None:
            return super().forward(x)
        return self.product(x)
