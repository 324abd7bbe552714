"""Fold-hoods: reduce a neighbour field ``[B, N, K, ...]`` over the valid neighbours to a field ``[B, N, ...]``
(``min_hood``, ``sum_hood``, ``mean_hood``, ..., ``foldhood`` for any operator, ``reify_hood`` to see them all)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .engine import _ACTIVE
from .field import NbrField, NbrIndex, expand_mask

__all__ = [
    "foldhood",
    "min_hood",
    "max_hood",
    "sum_hood",
    "mean_hood",
    "any_hood",
    "all_hood",
    "argmin_hood",
    "reify_hood",
]

INF = math.inf


# ---- folds -------------------------------------------------------------------------------------------------


def _masked(nf: NbrField, fill: Any) -> Tensor:
    v = nf.values
    if _all_valid(nf.mask):
        return v
    return torch.where(expand_mask(nf.mask, v), v, fill)


def _all_valid(mask: Tensor) -> bool:
    """Whether ``mask`` is the current topology's mask and that has no invalid slot (checked once per topology,
    e.g. always true for ``knn`` with ``k < N``): folds then skip masking."""
    if not _ACTIVE:
        return False
    topo = _ACTIVE[-1].topology
    assert topo is not None  # set by AggregateEngine.step
    if mask is not topo.mask:
        return False
    full = topo._cache.get("all_valid")
    if full is None:
        full = topo._cache["all_valid"] = bool(topo.mask.all())
    return full


def _extreme(dtype: torch.dtype, largest: bool) -> Any:
    if dtype == torch.bool:
        return largest
    if dtype.is_floating_point:
        return INF if largest else -INF
    info = torch.iinfo(dtype)
    return info.max if largest else info.min


def foldhood(init: Any, op: Callable[[Tensor, Tensor], Tensor], nf: NbrField, include_self: bool = False) -> Tensor:
    """Fold ``op`` over the valid neighbours' values starting from ``init`` (a loop over the K slots).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> total = lambda: foldhood(0.0, torch.add, nbr(mid() * 1.0), include_self=True)  # own id + neighbours'
        >>> run_program(total, pos, 2, neighbourhood=line)
        tensor([[1., 3., 3.]])
    """
    v = nf.values
    acc = torch.as_tensor(init, dtype=v.dtype, device=v.device).expand(*v.shape[:2], *v.shape[3:])
    if include_self:
        acc = op(acc, nf.self_value)
    for k in range(v.shape[2]):
        m = expand_mask(nf.mask[:, :, k], v[:, :, k])
        acc = torch.where(m, op(acc, v[:, :, k]), acc)
    return acc


def min_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Minimum over valid neighbours (+inf / dtype max if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: min_hood(nbr(mid() * 1.0) + nbr_range()), pos, 2, neighbourhood=line)
        tensor([[2., 1., 3.]])
        >>> run_program(lambda: min_hood(nbr(mid() * 1.0)), pos, 1, neighbourhood=line)  # nobody exported yet
        tensor([[inf, inf, inf]])
    """
    r = _masked(nf, _extreme(nf.values.dtype, True)).amin(2)
    return torch.minimum(r, nf.self_value) if include_self else r


def max_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Maximum over valid neighbours (-inf / dtype min if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: max_hood(nbr(mid() * 1.0)), pos, 2, neighbourhood=line)
        tensor([[1., 2., 1.]])
        >>> run_program(lambda: max_hood(nbr(mid() * 1.0), include_self=True), pos, 1, neighbourhood=line)
        tensor([[0., 1., 2.]])
    """
    r = _masked(nf, _extreme(nf.values.dtype, False)).amax(2)
    return torch.maximum(r, nf.self_value) if include_self else r


def sum_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Sum over valid neighbours (0 if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: sum_hood(nbr(1.0)), pos, 2, neighbourhood=line)  # number of neighbours
        tensor([[1., 2., 1.]])
    """
    r = _masked(nf, 0).sum(2)
    return r + nf.self_value if include_self else r


def mean_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Mean over valid neighbours (0 if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: mean_hood(nbr(mid() * 1.0)), pos, 2, neighbourhood=line)
        tensor([[1., 1., 1.]])
    """
    s = _masked(nf, 0).sum(2)
    count = nf.mask.sum(2)
    if include_self:
        s, count = s + nf.self_value, count + 1
    count = count.view(*count.shape, *([1] * (s.dim() - 2)))
    return s / count.clamp(min=1)


def any_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Whether any valid neighbour's value is true (False if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: any_hood(nbr(mid() == 2)), pos, 2, neighbourhood=line)
        tensor([[False,  True, False]])
    """
    r = (nf.values.bool() & expand_mask(nf.mask, nf.values)).any(2)
    return r | nf.self_value.bool() if include_self else r


def all_hood(nf: NbrField, include_self: bool = False) -> Tensor:
    """Whether all valid neighbours' values are true (True if none).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: all_hood(nbr(mid() > 0)), pos, 2, neighbourhood=line)
        tensor([[ True, False,  True]])
    """
    r = (nf.values.bool() | ~expand_mask(nf.mask, nf.values)).all(2)
    return r & nf.self_value.bool() if include_self else r


def argmin_hood(nf: NbrField, include_self: bool = False) -> NbrIndex:
    """The neighbour with the smallest value (ties: nearest, i.e. first in topology order).

    With ``include_self`` the device itself is chosen when its value is <= every neighbour's.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: nbr_vector()[argmin_hood(nbr(mid() * 1.0))], pos, 2, neighbourhood=line)
        tensor([[[ 1.,  0.],
                 [-1.,  0.],
                 [-2.,  0.]]])
        >>> run_program(lambda: nbr(mid())[argmin_hood(nbr(mid()), include_self=True)], pos, 2, neighbourhood=line)
        tensor([[0, 0, 1]])
    """
    vals, slot = _masked(nf, _extreme(nf.values.dtype, True)).min(2)
    valid = nf.mask.any(2)
    if not include_self:
        return NbrIndex(slot, valid)
    is_self = ~valid | (nf.self_value <= vals)
    return NbrIndex(slot, valid | is_self, is_self)


def reify_hood(nf: NbrField, fill: Any = 0.0) -> Tensor:
    """The neighbours' values ``[B, N, K, ...]`` in topology order (nearest first), ``fill`` where invalid.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: reify_hood(nbr(mid() * 1.0), fill=-1.0), pos, 2, neighbourhood=line)
        tensor([[[ 1., -1.],
                 [ 0.,  2.],
                 [ 1., -1.]]])
    """
    return _masked(nf, fill)
