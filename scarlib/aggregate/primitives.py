"""Field-calculus primitives. Each reads the current round's context; fields are ``[B, N, ...]`` tensors."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .engine import StateMismatchError, current
from .field import NbrField

__all__ = [
    "mid",
    "sense",
    "nbr",
    "rep",
    "share",
    "nbr_range",
    "nbr_vector",
    "mux",
    "branch",
    "StateMismatchError",  # re-exported (so ``from scarlib.aggregate import StateMismatchError`` works)
]

INF = math.inf


# ---- small tree helpers (tuples / lists / dicts of fields) -------------------------------------------------


def _flatten(x: Any) -> tuple[list[Any], Any]:
    if isinstance(x, (tuple, list)):
        leaves, specs = [], []
        for item in x:
            sub, spec = _flatten(item)
            leaves += sub
            specs.append((len(sub), spec))
        return leaves, (type(x), specs)
    if isinstance(x, dict):
        keys = list(x)
        leaves, spec = _flatten([x[k] for k in keys])
        return leaves, (dict, keys, spec)
    return [x], None


def _unflatten(leaves: list[Any], spec: Any) -> Any:
    if spec is None:
        return leaves[0]
    if spec[0] is dict:
        _, keys, sub = spec
        return dict(zip(keys, _unflatten(leaves, sub), strict=True))
    kind, specs = spec
    out, i = [], 0
    for n, s in specs:
        out.append(_unflatten(leaves[i : i + n], s))
        i += n
    return kind(out) if kind in (tuple, list) else kind(*out)


# ---- device-local values -----------------------------------------------------------------------------------


def mid() -> Tensor:
    """Each device's index in its environment, long ``[B, N]``.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: mid() * 10, pos, 1, neighbourhood=line)
        tensor([[ 0, 10, 20]])
    """
    return current().engine._mid


def sense(name: str) -> Tensor:
    """The sensor field ``name`` given to :meth:`AggregateEngine.step` (``[B, N, ...]``).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: sense("x") + 1, pos, 1, {"x": torch.tensor([[1.0, 2, 3]])}, line)
        tensor([[2., 3., 4.]])
    """
    ctx = current()
    try:
        return ctx.sensors[name]
    except KeyError:
        raise KeyError(f"sensor {name!r} not given; available: {sorted(ctx.sensors)}") from None


def mux(c: Any, a: Any, b: Any) -> Any:
    """Pointwise choice ``a`` where ``c`` else ``b`` (both sides evaluated); trees and NbrFields supported.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: mux(mid() > 0, 1.0, -1.0), pos, 1, neighbourhood=line)
        tensor([[-1.,  1.,  1.]])
        >>> run_program(lambda: mux(mid() > 0, (mid(), 1.0), (-mid(), -1.0)), pos, 1, neighbourhood=line)  # leaves
        (tensor([[0, 1, 2]]), tensor([[-1.,  1.,  1.]]))
    """
    if isinstance(a, (tuple, list, dict)) or isinstance(b, (tuple, list, dict)):
        la, spec = _flatten(a)
        lb, _ = _flatten(b)
        return _unflatten([mux(c, x, y) for x, y in zip(la, lb, strict=True)], spec)
    if isinstance(c, NbrField) or isinstance(a, NbrField) or isinstance(b, NbrField):
        return _mux_nbr(c, a, b)
    return torch.where(_cond(c, a, b), a, b)


def _cond(c: Tensor, a: Any, b: Any) -> Tensor:
    nd = max(x.dim() if isinstance(x, Tensor) else 0 for x in (a, b))
    return c.view(*c.shape, *([1] * (nd - c.dim()))) if nd > c.dim() else c


def _mux_nbr(c: Any, a: Any, b: Any) -> NbrField:
    def parts(x: Any) -> tuple[Any, Any, Tensor | None]:
        if isinstance(x, NbrField):
            return x.values, (lambda: x.self_value), x.mask
        if isinstance(x, Tensor) and x.dim() >= 2:
            return x.unsqueeze(2), (lambda: x), None
        return x, (lambda: x), None

    (cv, cs, cm), (av, as_, am), (bv, bs, bm) = parts(c), parts(a), parts(b)
    masks = [m for m in (cm, am, bm) if m is not None]
    mask = masks[0]
    for m in masks[1:]:
        mask = mask if m is mask else mask & m
    return NbrField(
        torch.where(_cond(cv, av, bv), av, bv),
        mask,
        lambda: torch.where(_cond(cs(), as_(), bs()), as_(), bs()),
    )


# ---- state and communication -------------------------------------------------------------------------------


def rep(init: Any, f: Callable[[Any], Any]) -> Any:
    """State across rounds: ``f(previous)`` where ``previous`` is last round's result here, or ``init``.

    ``init`` / the result may be a field, a scalar (broadcast) or a tuple/list/dict of them.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: rep(0, lambda r: r + 1), pos, 3, neighbourhood=line)  # rounds so far
        tensor([[3, 3, 3]])
        >>> run_program(lambda: rep((0.0, 1.0), lambda s: (s[0] + s[1], s[1] * 2)), pos, 3, neighbourhood=line)[0]
        tensor([[7., 7., 7.]])
    """
    ctx = current()
    key = ctx.site("rep")
    leaves, spec = _flatten(init)
    prev = ctx.prev.get(key)
    b, n = ctx.b, ctx.n
    if prev is not None and len(prev[0]) != len(leaves):
        ctx.rejected.append(key)
        prev = None
    if prev is None:
        state = [ctx.field(x) for x in leaves]
    else:
        values, present = prev
        state = []
        for x, v in zip(leaves, values, strict=True):
            v = v.view(b, n, *v.shape[1:])
            if present is not None:
                p = present.view(b, n, *([1] * (v.dim() - 2)))
                v = torch.where(p, v, x if not isinstance(x, Tensor) else ctx.field(x))
            state.append(v)
    out = f(_unflatten(state, spec))
    out_leaves, _ = _flatten(out)
    fields = [ctx.field(x) for x in out_leaves]
    stored = tuple(x.reshape(b * n, *x.shape[2:]) for x in fields)
    ctx.cur[key] = (stored, ctx.domain_flat)
    return out


def _gather(ctx: Any, key: str, e: Tensor) -> tuple[Tensor, Tensor]:
    """Neighbours' previous-round exports at ``key`` (values [B,N,K,...], mask [B,N,K]), shaped like ``e`` (with
    a channel: the latest ones received)."""
    topo = ctx.topology
    b, n, k = ctx.b, ctx.n, topo.k
    prev = ctx.prev.get(key)
    rest = e.shape[2:]
    if prev is not None and (prev[0][0].shape[1:] != rest or prev[0][0].dtype != e.dtype):
        ctx.rejected.append(key)
        prev = None
    if ctx.mail is not None:  # an imperfect channel: what each device last received from each neighbour
        return ctx.mail.gather(key, e, topo)
    if prev is None:
        cache = topo._cache
        mask = cache.get("none")
        if mask is None:
            mask = cache["none"] = torch.zeros_like(topo.mask)
        return e.new_zeros((b, n, k, *rest)), mask
    (flat,), present = prev
    values = flat.index_select(0, topo.flat_idx).view(b, n, k, *rest)
    if present is None:
        return values, topo.mask
    return values, topo.mask & present.index_select(0, topo.flat_idx).view(b, n, k)


def nbr(e: Any) -> NbrField:
    """Neighbours' values of ``e`` from their latest completed round (masked where they did not export here).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: sum_hood(nbr(mid() * 1.0)), pos, 1, neighbourhood=line)  # round 1: nobody exported
        tensor([[0., 0., 0.]])
        >>> run_program(lambda: sum_hood(nbr(mid() * 1.0)), pos, 2, neighbourhood=line)  # sum of the neighbours' ids
        tensor([[1., 2., 1.]])
    """
    ctx = current()
    key = ctx.site("nbr")
    e = ctx.field(e)
    b, n = ctx.b, ctx.n
    ctx.cur[key] = ((e.reshape(b * n, *e.shape[2:]),), ctx.domain_flat)
    values, mask = _gather(ctx, key, e)
    return NbrField(values, mask, e)


def share(init: Any, f: Callable[[NbrField], Any]) -> Any:
    """``share``: ``f`` receives the neighbours' (and own) previous results here; the result is exported.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> gradient = lambda: share(math.inf, lambda nd: mux(mid() == 0, 0.0, min_hood(nd + nbr_range())))
        >>> run_program(gradient, pos, 3, neighbourhood=line)  # one round per hop
        tensor([[0., 1., 3.]])
    """
    ctx = current()
    key = ctx.site("share")
    b, n = ctx.b, ctx.n
    prev = ctx.prev.get(key)
    own = ctx.field(init)
    if prev is not None and prev[0][0].shape[1:] != own.shape[2:]:
        ctx.rejected.append(key)
        prev = None
    if prev is not None:
        (flat,), present = prev
        last = flat.view(b, n, *own.shape[2:])
        own = last if present is None else torch.where(present.view(b, n, *([1] * (own.dim() - 2))), last, own)
    values, mask = _gather(ctx, key, own)
    out = ctx.field(f(NbrField(values, mask, own)))
    ctx.cur[key] = ((out.reshape(b * n, *out.shape[2:]),), ctx.domain_flat)
    return out


def branch(c: Any, then_fn: Callable[[], Any], else_fn: Callable[[], Any]) -> Any:
    """Aligned branching: devices where ``c`` run ``then_fn``, the others ``else_fn``; the sides never
    interact.

    Both sides are evaluated vectorized over all devices, but each only exports (and keeps ``rep`` state) for
    the devices of its domain, so a device only sees neighbours that took the same side.

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> count = lambda: branch(mid() < 2, lambda: sum_hood(nbr(1.0)), lambda: -1.0)
        >>> run_program(count, pos, 2, neighbourhood=line)  # device 1 does not hear device 2 (other side)
        tensor([[ 1.,  1., -1.]])
    """
    ctx = current()
    c = ctx.field(c).bool()
    outer = ctx.domain
    then_dom = c if outer is None else outer & c
    else_dom = ~c if outer is None else outer & ~c
    saved = ctx.push(then_dom)
    try:
        a = then_fn()
    finally:
        ctx.pop(saved)
    saved = ctx.push(else_dom)
    try:
        b = else_fn()
    finally:
        ctx.pop(saved)
    return mux(c, _as_fields(ctx, a), _as_fields(ctx, b))


def _as_fields(ctx: Any, x: Any) -> Any:
    leaves, spec = _flatten(x)
    return _unflatten([ctx.field(v) for v in leaves], spec)


# ---- neighbourhood sensors ---------------------------------------------------------------------------------


def nbr_range() -> NbrField:
    """Distance to each neighbour, ``[B, N, K]`` (self value 0).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: min_hood(nbr_range()), pos, 1, neighbourhood=line)  # to the nearest neighbour
        tensor([[1., 1., 2.]])
    """
    topo = current().topology
    assert topo is not None  # set by AggregateEngine.step
    return NbrField(topo.dist, topo.mask, lambda: _zeros(topo, topo.dist.shape[:2], topo.dist.dtype))


def nbr_vector() -> NbrField:
    """Vector to each neighbour (its position minus own), ``[B, N, K, 2]`` (self value 0).

    Example:
        >>> from scarlib.aggregate import radius, run_program
        >>> pos, line = torch.tensor([[[0.0, 0], [1, 0], [3, 0]]]), lambda p: radius(p, 2.5)  # 0 - 1 - 2
        >>> run_program(lambda: sum_hood(nbr_vector()), pos, 1, neighbourhood=line)
        tensor([[[ 1.,  0.],
                 [ 1.,  0.],
                 [-2.,  0.]]])
    """
    topo = current().topology
    assert topo is not None  # set by AggregateEngine.step
    return NbrField(topo.vec, topo.mask, lambda: _zeros(topo, (*topo.vec.shape[:2], 2), topo.vec.dtype))


def _zeros(topo: Any, shape: tuple, dtype: torch.dtype) -> Tensor:
    key = ("zeros", tuple(shape), dtype)
    z = topo._cache.get(key)
    if z is None:
        z = topo._cache[key] = torch.zeros(shape, dtype=dtype, device=topo.idx.device)
    return z
