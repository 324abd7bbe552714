"""The aggregate engine: runs a field-calculus program for all devices of all environments, round by round.

State lives in two dictionaries keyed by *call site* (a stable string built from the Python call stack between
the engine's round and the primitive, plus an occurrence counter): ``_prev`` holds what every device exported
/ remembered in its latest completed round, and the round being evaluated writes into a fresh ``_cur``. A
value is stored flat, ``[B*N, ...]``, with a ``present`` mask ``[B*N]`` (``None`` = every device) telling
which devices exported at that site: a neighbour that did not is masked out of ``nbr``, and ``rep`` restarts
from ``init`` there.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .topology import Topology

__all__ = ["AggregateEngine", "current", "Entry"]

#: one stored call site: (leaf values, each [B*N, ...]; present mask [B*N] or None for all)
Entry = tuple[tuple[Tensor, ...], Tensor | None]

_ACTIVE: list[_Round] = []


def current() -> _Round:
    """The round being evaluated (raises outside a round)."""
    if not _ACTIVE:
        raise RuntimeError("aggregate primitives can only be called inside a program run by AggregateEngine")
    return _ACTIVE[-1]


class _Round:
    """The context a program's primitives read: topology, sensors, alignment domain, state in and out."""

    __slots__ = (
        "engine",
        "topology",
        "sensors",
        "root",
        "domain",
        "domain_flat",
        "counts",
        "prev",
        "cur",
        "b",
        "n",
    )

    def __init__(self, engine: AggregateEngine) -> None:
        self.engine = engine
        self.b, self.n = engine.num_envs, engine.n
        self.topology: Topology | None = None
        self.sensors: dict[str, Tensor] = {}
        self.root: Any = None
        self.domain: Tensor | None = None  # bool [B, N] devices in the current branch, None = all
        self.domain_flat: Tensor | None = None
        self.counts: dict[tuple, int] = {}
        self.prev: dict[str, Entry] = {}
        self.cur: dict[str, Entry] = {}

    def site(self, tag: str) -> str:
        """The alignment key of the primitive that called this (two frames up), unique within the round."""
        f = sys._getframe(2)
        root = self.root
        path: list[tuple[Any, int]] = []
        while f is not root:
            if f is None:
                raise RuntimeError("aggregate primitive called outside the engine's round")
            path.append((f.f_code, f.f_lasti))
            f = f.f_back
        p = (tag, tuple(path))
        count = self.counts.get(p, 0)
        self.counts[p] = count + 1
        return self.engine._key(p, count)

    def field(self, x: Any) -> Tensor:
        """``x`` as a field ``[B, N, ...]``: shaped tensors pass, others broadcast."""
        dev = self.engine.device
        if isinstance(x, Tensor):
            if x.dim() >= 2 and x.shape[0] == self.b and x.shape[1] == self.n:
                return x if x.device == dev else x.to(dev)
            return x.to(dev).expand(self.b, self.n, *x.shape)
        return torch.full((self.b, self.n), x, device=dev)

    def push(self, domain: Tensor) -> tuple[Tensor | None, Tensor | None]:
        saved = self.domain, self.domain_flat
        self.domain, self.domain_flat = domain, domain.reshape(-1)
        return saved

    def pop(self, saved: tuple[Tensor | None, Tensor | None]) -> None:
        self.domain, self.domain_flat = saved


class AggregateEngine:
    """Runs ``program`` (a zero-argument function over fields) in synchronous rounds for B environments × N
    devices.

    Example:
        >>> eng = AggregateEngine(lambda: distance_to(sense("source")), num_envs=4, n=100)
        >>> topo = knn(torch.rand(4, 100, 2))
        >>> d = eng.step(topo, {"source": torch.arange(100).expand(4, 100) == 0}, rounds=20)  # [4, 100]
    """

    def __init__(self, program: Callable[[], Any], num_envs: int, n: int, device: str | torch.device = "cpu"):
        self.program = program
        self.num_envs = int(num_envs)
        self.n = int(n)
        self.device = torch.device(device)
        self.round_count = 0
        self._ctx = _Round(self)
        self._keys: dict[tuple, str] = {}
        self._key_owner: dict[str, tuple] = {}
        self._mid = torch.arange(self.n, device=self.device).expand(self.num_envs, self.n)

    # ---- alignment keys ------------------------------------------------------------------------------------

    def _key(self, path: tuple, count: int) -> str:
        key = self._keys.get((path, count))
        if key is None:
            tag, frames = path
            text = "/".join(
                f"{os.path.basename(c.co_filename)}:{c.co_qualname}:{c.co_firstlineno}@{lasti}"
                for c, lasti in reversed(frames)
            )
            key = f"{tag}|{text}#{count}"
            while key in self._key_owner and self._key_owner[key] != (
                path,
                count,
            ):  # distinct sites, same text
                key += "'"
            self._key_owner[key] = (path, count)
            self._keys[(path, count)] = key
        return key

    # ---- running -------------------------------------------------------------------------------------------

    def step(self, topology: Topology, sensors: dict[str, Tensor] | None = None, rounds: int = 1) -> Any:
        """Run ``rounds`` synchronous rounds on ``topology``; return the last round's value."""
        if topology.idx.shape[:2] != (self.num_envs, self.n):
            raise ValueError(
                f"topology is [B={topology.num_envs}, N={topology.n}], engine [{self.num_envs}, {self.n}]"
            )
        ctx = self._ctx
        ctx.topology = topology
        ctx.sensors = {} if sensors is None else sensors
        out = None
        for _ in range(rounds):
            out = self._round(ctx)
        return out

    def _round(self, ctx: _Round) -> Any:
        ctx.domain = ctx.domain_flat = None
        ctx.counts.clear()
        ctx.cur = {}
        ctx.root = sys._getframe()
        _ACTIVE.append(ctx)
        try:
            out = self.program()
        finally:
            _ACTIVE.pop()
            ctx.root = None
        ctx.prev = ctx.cur
        self.round_count += 1
        return out

    # ---- state ---------------------------------------------------------------------------------------------

    def reset(self, env_mask: Tensor | None = None) -> None:
        """Forget all ``rep``/``nbr`` state of the devices of the selected environments (``None`` = all).

        Example:
            >>> eng.reset()                                    # every env starts afresh
            >>> eng.reset(torch.tensor([True, False, False, False]))  # only env 0
            >>> eng.step(topo, sensors)                        # env 0 behaves as in its first round
        """
        if env_mask is None:
            self._ctx.prev = {}
            return
        keep = (~env_mask.to(self.device).bool()).repeat_interleave(self.n)
        self._ctx.prev = {k: (v, keep if p is None else p & keep) for k, (v, p) in self._ctx.prev.items()}

    def state_dict(self) -> dict[str, Any]:
        """All state as plain tensors (and ints/strings), for checkpoints; restores bit-identically.

        Example:
            >>> sd = eng.state_dict()
            >>> eng2 = AggregateEngine(program, 4, 100); eng2.load_state_dict(sd)
            >>> torch.equal(eng.step(topo, s), eng2.step(topo, s))
        """
        state = {}
        for key, (values, present) in self._ctx.prev.items():
            entry: dict[str, Any] = {"values": [v.clone() for v in values]}
            if present is not None:
                entry["present"] = present.clone()
            state[key] = entry
        return {"round_count": self.round_count, "num_envs": self.num_envs, "n": self.n, "state": state}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        if (d["num_envs"], d["n"]) != (self.num_envs, self.n):
            raise ValueError("state_dict is for a different number of environments or devices")
        self.round_count = int(d["round_count"])
        prev: dict[str, Entry] = {}
        for key, entry in d["state"].items():
            present = entry.get("present")
            prev[key] = (
                tuple(v.to(self.device).clone() for v in entry["values"]),
                None if present is None else present.to(self.device).clone(),
            )
        self._ctx.prev = prev
