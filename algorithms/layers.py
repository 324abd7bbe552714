"""The dueling head of a Q-network (:class:`DuelingHead`); every other layer is plain torch / TorchRL."""

from __future__ import annotations

import torch
from torch import nn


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
