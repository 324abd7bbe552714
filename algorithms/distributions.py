"""Action distributions for the policies: a ``torch.distributions.Categorical`` with a cheaper autograd graph.

Why: in a PPO step the loss builds the policy's distribution over every agent sample (20,000 x 9 logits at
BenchMARL's MAPPO settings), takes the log-probability of the taken actions and the entropy, and back-propagates
through them. torch's ``Categorical`` normalizes the logits with ``logsumexp`` (five ops), gathers through
``broadcast_tensors`` and computes the entropy from a separate softmax; with their backward that was ~3-4 ms of a
~65 ms step on the 2-core CPU we target, against ~1.5 ms for the same values from one ``log_softmax``.
"""

from __future__ import annotations

import torch


class _Entropy(torch.autograd.Function):
    """``-sum_j p_j log p_j`` from log-probabilities ``log_p`` (last dim): ``d/d log_p_j = -p_j (log_p_j + 1)``."""

    @staticmethod
    def forward(ctx, log_p: torch.Tensor) -> torch.Tensor:
        # log 0 = -inf (a masked action) contributes 0, as in torch's Categorical: clamp before multiplying.
        log_p = log_p.clamp(min=torch.finfo(log_p.dtype).min)
        p = log_p.exp()
        ctx.save_for_backward(log_p, p)
        return (p * log_p).sum(-1).neg_()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        log_p, p = ctx.saved_tensors
        return (log_p + 1).mul_(p).mul_(grad.neg().unsqueeze(-1))


class Categorical(torch.distributions.Categorical):
    """``torch.distributions.Categorical`` over ``logits`` (same values, same sampling, same ``mode``), whose
    normalization, ``log_prob`` of a batch-shaped action and ``entropy`` each run as one op forward and backward.

    Example::

        dist = Categorical(logits=torch.randn(400, 50, 9, requires_grad=True))
        loss = dist.log_prob(torch.randint(9, (400, 50))).mean() + dist.entropy().mean()
        loss.backward()   # the gradient torch's Categorical gives, up to float rounding
    """

    def __init__(self, logits: torch.Tensor, validate_args: bool | None = None) -> None:
        if logits.dim() < 1:
            raise ValueError("`logits` parameter must be at least one-dimensional.")
        # torch's __init__ with the normalization in one op (it computes ``logits - logits.logsumexp(-1)``)
        self.logits = torch.log_softmax(logits, dim=-1)
        self._param = self.logits
        self._num_events = logits.shape[-1]
        torch.distributions.Distribution.__init__(self, logits.shape[:-1], validate_args=validate_args)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        if value.shape != self.batch_shape:  # a sample shape of its own: torch's broadcasting gather
            return super().log_prob(value)
        if self._validate_args:
            self._validate_sample(value)
        return self.logits.gather(-1, value.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> torch.Tensor:
        return _Entropy.apply(self.logits)
