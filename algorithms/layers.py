"""Layers for the MLPs: an ``nn.Linear`` whose weight gradient is computed in the faster GEMM layout, and the
dueling head of a Q-network (:class:`DuelingHead`).

Why: for ``out = x @ W.T`` autograd computes ``dW = grad.T @ x`` so that ``dW`` has ``W``'s memory layout. When
the layer widens (``in_features < out_features``, e.g. a 10-dim observation into 256 units) and the batch is
long (20,000 agent samples), MKL runs that product 3-5x slower than the equal ``(x.T @ grad).T`` on the 2-core
AVX2 machines we target; at BenchMARL's batch settings this one product cost ~8% of a DQN update. The result
is the same up to float rounding order.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _WideningAffine(torch.autograd.Function):
    """``x @ W.T + b`` for 2-D ``x`` with ``dW = (x.T @ grad).T`` (vmap-able, so DTDE's per-agent nets can use it)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        return F.linear(x, weight, bias)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = grad.mm(weight)
        if ctx.needs_input_grad[1]:
            grad_w = x.t().mm(grad).t().contiguous()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum(0)
        return grad_x, grad_w, grad_b


class Linear(nn.Linear):
    """Drop-in ``nn.Linear`` (same parameters, same state dict) with a faster backward for widening layers.

    Example::

        layer = Linear(10, 256)
        layer(torch.randn(20_000, 10)).sum().backward()   # layer.weight.grad as nn.Linear would give
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.in_features < self.out_features and torch.is_grad_enabled():
            # The Function works on 2-D tensors; flattening outside it keeps its own output a non-view.
            out = _WideningAffine.apply(x.reshape(-1, self.in_features), self.weight, self.bias)
            return out.view(*x.shape[:-1], self.out_features)
        return F.linear(x, self.weight, self.bias)


def dueling_q_values(out: torch.Tensor) -> torch.Tensor:
    """Q-values from ``out = [advantages..., value]`` (last dim ``n_actions + 1``): ``V + A - mean(A)``."""
    advantages, value = out[..., :-1], out[..., -1:]
    return value + (advantages - advantages.mean(dim=-1, keepdim=True))


class DuelingHead(nn.Module):
    """The dueling architecture's aggregation (Wang et al., 2016): the network's last layer gives a state value and
    one advantage per action, and ``Q = V + A - mean(A)``. Where the value of a state varies far more than the
    actions' differences (a distance reward summed over the horizon against a one-step move), the advantages get
    a stream of their own instead of every output fitting the large value to the same relative precision.

    Example::

        q = DuelingHead()(torch.randn(4, 50, 9 + 1))   # [4, 50, 9] Q-values
    """

    def forward(self, out: torch.Tensor) -> torch.Tensor:
        return dueling_q_values(out)
