"""Neighbouring fields: per device, one value per neighbour slot plus the device's own value.

A field is a ``[B, N, ...]`` tensor. A :class:`NbrField` is ``values [B, N, K, ...]`` with a validity ``mask
[B, N, K]`` and the device's own ``self_value [B, N, ...]`` (computed lazily, only when a fold includes self).
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

__all__ = ["NbrField", "NbrIndex", "expand_mask"]


def expand_mask(mask: Tensor, values: Tensor) -> Tensor:
    """View ``mask [B, N, K]`` so that it broadcasts against ``values [B, N, K, ...]``."""
    extra = values.dim() - mask.dim()
    return mask if extra <= 0 else mask.view(*mask.shape, *([1] * extra))


class NbrIndex:
    """The choice of one neighbour slot per device, as returned by :func:`argmin_hood`.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import argmin_hood, mid, nbr, radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [3, 0], [9, 0]]])   # 0 - 1 - 2   3
        >>> ix = run_program(lambda: argmin_hood(nbr(mid())), pos, 2, neighbourhood=lambda p: radius(p, 2.5))
        >>> ix.slot.tolist(), ix.valid.tolist()   # per device, the slot of the neighbour with the smallest id
        ([[0, 0, 0, 0]], [[True, True, True, False]])
    """

    __slots__ = ("slot", "valid", "is_self")

    def __init__(self, slot: Tensor, valid: Tensor, is_self: Tensor | None = None) -> None:
        self.slot = slot  #: long [B, N] chosen slot (0 where invalid)
        self.valid = valid  #: bool [B, N] a neighbour (or self) was chosen
        self.is_self = is_self  #: bool [B, N] self was chosen (only with include_self=True)


SelfValue = Tensor | Callable[[], Tensor]


class NbrField:
    """A neighbouring field, with elementwise arithmetic against NbrFields, fields (broadcast over K),
    scalars.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import mid, min_hood, nbr, nbr_range, radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]])              # 0 - 1 - 2
        >>> nf = run_program(lambda: nbr(mid() * 1.0) + nbr_range(), pos, 2, neighbourhood=lambda p: radius(p, 2.5))
        >>> nf.values.shape, nf.mask.tolist(), nf.self_value.tolist()       # values [B, N, K], mask [B, N, K]
        (torch.Size([1, 3, 2]), [[[True, False], [True, True], [True, False]]], [[0.0, 1.0, 2.0]])
        >>> nf.values[nf.mask].tolist()                                     # neighbour id + range
        [2.0, 1.0, 4.0, 3.0]
    """

    __slots__ = ("values", "mask", "_self")
    __hash__ = None  # type: ignore[assignment]  # == is elementwise

    def __init__(self, values: Tensor, mask: Tensor, self_value: SelfValue) -> None:
        self.values = values  #: [B, N, K, ...]
        self.mask = mask  #: bool [B, N, K]
        self._self = self_value

    @property
    def self_value(self) -> Tensor:
        """The device's own value ``[B, N, ...]``."""
        if callable(self._self):
            self._self = self._self()
        return self._self

    @property
    def shape(self) -> torch.Size:
        """Shape of ``values``."""
        return self.values.shape

    def map(self, fn: Callable[[Tensor], Tensor]) -> NbrField:
        """Apply an elementwise ``fn`` to every value (neighbours and self)."""
        return NbrField(fn(self.values), self.mask, lambda: fn(self.self_value))

    def __getitem__(self, ix: NbrIndex) -> Tensor:
        if not isinstance(ix, NbrIndex):
            raise TypeError("NbrField can only be indexed by an NbrIndex (see argmin_hood)")
        v = self.values
        slot = ix.slot.view(*ix.slot.shape, 1, *([1] * (v.dim() - 3))).expand(*v.shape[:2], 1, *v.shape[3:])
        out = v.gather(2, slot).squeeze(2)
        valid = ix.valid.view(*ix.valid.shape, *([1] * (out.dim() - 2)))
        out = torch.where(valid, out, torch.zeros((), dtype=out.dtype, device=out.device))
        if ix.is_self is not None:
            is_self = ix.is_self.view(*ix.is_self.shape, *([1] * (out.dim() - 2)))
            out = torch.where(is_self, self.self_value, out)
        return out

    # ---- elementwise operators -----------------------------------------------------------------------------

    def _binary(self, other: Any, op: Callable[[Any, Any], Any], reverse: bool = False) -> NbrField:
        if isinstance(other, NbrField):
            mask = self.mask if other.mask is self.mask else self.mask & other.mask
            if reverse:
                return NbrField(op(other.values, self.values), mask, lambda: op(other.self_value, self.self_value))
            return NbrField(op(self.values, other.values), mask, lambda: op(self.self_value, other.self_value))
        ov = other.unsqueeze(2) if isinstance(other, Tensor) and other.dim() >= 2 else other
        if reverse:
            return NbrField(op(ov, self.values), self.mask, lambda: op(other, self.self_value))
        return NbrField(op(self.values, ov), self.mask, lambda: op(self.self_value, other))

    def __add__(self, o: Any) -> NbrField:
        return self._binary(o, operator.add)

    def __radd__(self, o: Any) -> NbrField:
        return self._binary(o, operator.add, True)

    def __sub__(self, o: Any) -> NbrField:
        return self._binary(o, operator.sub)

    def __rsub__(self, o: Any) -> NbrField:
        return self._binary(o, operator.sub, True)

    def __mul__(self, o: Any) -> NbrField:
        return self._binary(o, operator.mul)

    def __rmul__(self, o: Any) -> NbrField:
        return self._binary(o, operator.mul, True)

    def __truediv__(self, o: Any) -> NbrField:
        return self._binary(o, operator.truediv)

    def __rtruediv__(self, o: Any) -> NbrField:
        return self._binary(o, operator.truediv, True)

    def __pow__(self, o: Any) -> NbrField:
        return self._binary(o, operator.pow)

    def __and__(self, o: Any) -> NbrField:
        return self._binary(o, operator.and_)

    def __rand__(self, o: Any) -> NbrField:
        return self._binary(o, operator.and_, True)

    def __or__(self, o: Any) -> NbrField:
        return self._binary(o, operator.or_)

    def __ror__(self, o: Any) -> NbrField:
        return self._binary(o, operator.or_, True)

    def __lt__(self, o: Any) -> NbrField:
        return self._binary(o, operator.lt)

    def __le__(self, o: Any) -> NbrField:
        return self._binary(o, operator.le)

    def __gt__(self, o: Any) -> NbrField:
        return self._binary(o, operator.gt)

    def __ge__(self, o: Any) -> NbrField:
        return self._binary(o, operator.ge)

    def __eq__(self, o: Any) -> NbrField:  # type: ignore[override]
        return self._binary(o, operator.eq)

    def __ne__(self, o: Any) -> NbrField:  # type: ignore[override]
        return self._binary(o, operator.ne)

    def __neg__(self) -> NbrField:
        return self.map(operator.neg)

    def __invert__(self) -> NbrField:
        return self.map(operator.invert)

    def __abs__(self) -> NbrField:
        return self.map(torch.abs)

    def __repr__(self) -> str:
        return f"NbrField(values={tuple(self.values.shape)}, valid={int(self.mask.sum())}/{self.mask.numel()})"
