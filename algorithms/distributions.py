"""Action distributions for the policies: a ``torch.distributions.Categorical`` with a cheaper autograd graph.

Why: in a PPO step the loss builds the policy's distribution over every agent sample (20,000 x 9 logits at
BenchMARL's MAPPO settings), takes the log-probability of the taken actions and the entropy, and back-propagates
through them. torch's ``Categorical`` normalizes the logits with ``logsumexp`` (five ops), gathers through
``broadcast_tensors`` and computes the entropy from a separate softmax; with their backward that was ~3-4 ms of a
~65 ms step on the 2-core CPU we target, against ~1.5 ms for the same values from one ``log_softmax``.
Under ``model.linear=fused`` (``compiled=True``) the log-probabilities and the entropy come from one compiled
pass forward and one backward, and ``log_prob`` from a compiled gather (``fused_categorical.cpp``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd.function import once_differentiable


class _Entropy(torch.autograd.Function):
    """``-sum_j p_j log p_j`` from log-probabilities ``log_p`` (last dim): ``d/d log_p_j = -p_j (log_p_j + 1)``.
    Under ``create_graph`` the backward recomputes ``p`` from the input with differentiable ops, so a second
    derivative is right; otherwise it reuses the forward's values."""

    @staticmethod
    def forward(ctx, log_p: torch.Tensor) -> torch.Tensor:
        finite = _finite(log_p)
        p = finite.exp()
        ctx.save_for_backward(log_p, finite, p)
        return (p * finite).sum(-1).neg_()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        log_p, finite, p = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: a graph through log_p
            finite = _finite(log_p)
            return -(finite + 1) * finite.exp() * grad.unsqueeze(-1)
        return (finite + 1).mul_(p).mul_(grad.neg().unsqueeze(-1))


class _CompiledLogSoftmax(torch.autograd.Function):
    """``(log_softmax(logits, -1), entropy)`` by the compiled pass, over 2-D float32 ``logits`` on the CPU."""

    @staticmethod
    def forward(ctx, logits: torch.Tensor, kernel: Any) -> tuple[torch.Tensor, torch.Tensor]:
        log_p, entropy = kernel.categorical_forward(logits)
        ctx.kernel = kernel
        ctx.save_for_backward(log_p, entropy)
        return log_p, entropy

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_log_p: torch.Tensor | None, grad_entropy: torch.Tensor | None):
        log_p, entropy = ctx.saved_tensors
        return ctx.kernel.categorical_backward(grad_log_p, grad_entropy, log_p, entropy), None


class _CompiledLogProb(torch.autograd.Function):
    """``log_p.gather(-1, action)`` by the compiled pass, over 2-D float32 ``log_p`` and 1-D ``action``."""

    @staticmethod
    def forward(ctx, log_p: torch.Tensor, action: torch.Tensor, kernel: Any) -> torch.Tensor:
        ctx.kernel, ctx.width = kernel, log_p.shape[-1]
        ctx.save_for_backward(action)
        return kernel.categorical_log_prob(log_p, action)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        (action,) = ctx.saved_tensors
        return ctx.kernel.categorical_log_prob_backward(grad, action, ctx.width), None, None


def _finite(log_p: torch.Tensor) -> torch.Tensor:
    # log 0 = -inf (a masked action) contributes 0, as in torch's Categorical: clamp before multiplying.
    return log_p.clamp(min=torch.finfo(log_p.dtype).min)


class Categorical(torch.distributions.Categorical):
    """``torch.distributions.Categorical`` over ``logits`` (same values, same sampling, same ``mode``), whose
    normalization, ``log_prob`` of a batch-shaped action and ``entropy`` each run as one op forward and backward.

    ``compiled=True`` (what PPO's actor passes under ``model.linear=fused``) computes the normalized logits and
    the entropy together by the compiled pass of :func:`~scarlib.algorithms.layers.fused_kernel`, for float32 CPU
    logits; the same values up to float rounding. Elsewhere (another dtype or device, no compiler) the ops above.

    Example::

        dist = Categorical(logits=torch.randn(400, 50, 9, requires_grad=True))
        loss = dist.log_prob(torch.randint(9, (400, 50))).mean() + dist.entropy().mean()
        loss.backward()   # the gradient torch's Categorical gives, up to float rounding
    """

    def __init__(
        self,
        probs: torch.Tensor | None = None,
        logits: torch.Tensor | None = None,
        validate_args: bool | None = None,
        compiled: bool = False,
    ) -> None:
        self._entropy: torch.Tensor | None = None
        self._kernel: Any | None = None
        if probs is not None or logits is None or logits.dim() < 1:  # torch's own checks and messages
            super().__init__(probs=probs, logits=logits, validate_args=validate_args)
            return
        kernel = _compiled_pass(logits) if compiled else None
        if kernel is not None:
            flat = logits.reshape(-1, logits.shape[-1]).contiguous()
            log_p, entropy = _CompiledLogSoftmax.apply(flat, kernel)
            self.logits, self._entropy = log_p.view(logits.shape), entropy.view(logits.shape[:-1])
            self._kernel, self._flat_logits = kernel, log_p
        else:  # torch's __init__ with the normalization in one op (it computes ``logits - logits.logsumexp(-1)``)
            self.logits = torch.log_softmax(logits, dim=-1)
        self._param = self.logits
        self._num_events = logits.shape[-1]
        torch.distributions.Distribution.__init__(self, logits.shape[:-1], validate_args=validate_args)

    def expand(
        self, batch_shape: torch.Size | list[int] | tuple[int, ...], _instance: Categorical | None = None
    ) -> Categorical:
        # torch refuses to expand a subclass with its own __init__ unless it is handed the new instance
        return super().expand(batch_shape, _instance or type(self).__new__(type(self)))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        if value.shape != self.batch_shape:  # a sample shape of its own: torch's broadcasting gather
            return super().log_prob(value)
        if self._validate_args:
            self._validate_sample(value)
        if getattr(self, "_kernel", None) is not None:  # getattr: an instance made by ``expand`` skips __init__
            return _CompiledLogProb.apply(self._flat_logits, value.reshape(-1), self._kernel).view(value.shape)
        return self.logits.gather(-1, value.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> torch.Tensor:
        # getattr: an instance made by ``expand`` skips __init__
        entropy = getattr(self, "_entropy", None)
        return entropy if entropy is not None else _Entropy.apply(self.logits)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The greedy action (``mode``): what TorchRL's actors take under ``ExplorationType.DETERMINISTIC``."""
        return self.mode


def _compiled_pass(logits: torch.Tensor) -> Any | None:
    """The compiled module where it applies to ``logits``: where FusedMLP's pass would run (the CPU, not under vmap,
    compile or export), for non-empty float32 logits and outside any Python dispatch mode."""
    from scarlib.algorithms.layers import fused_kernel, runs_blocked  # the layers module imports torchrl: when asked

    if (
        logits.dtype != torch.float32
        or logits.numel() == 0
        or not runs_blocked(logits)
        or torch.utils._python_dispatch._get_current_dispatch_mode() is not None
    ):
        return None
    return fused_kernel()
