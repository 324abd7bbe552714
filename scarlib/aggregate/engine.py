"""The aggregate engine: runs a field-calculus program for all devices of all environments, round by round.

State lives in two dictionaries keyed by *alignment key*: ``_prev`` holds what every device exported /
remembered in its latest completed round, and the round being evaluated writes into a fresh ``_cur``. A value
is stored flat, ``[B*N, ...]``, with a ``present`` mask ``[B*N]`` (``None`` = every device) telling which
devices exported at that site: a neighbour that did not is masked out of ``nbr``, and ``rep`` restarts from
``init`` there.

Alignment keys are call paths in the style of ScaFi's slot/index paths: from the program down to the
primitive, one ``name:ordinal`` step per Python call, where ``name`` is the called function's qualified name
and ``ordinal`` counts, within the calling frame and the current round, the calls that reached a primitive
before this one (e.g. ``prog:0/distance_to:1/rep:0``). Keys depend only on the order of the aggregate calls,
not on line numbers, bytecode offsets or file names: comments, blank lines and edits elsewhere leave them
alone, reordering calls changes them. Comprehension and generator-expression frames count as part of the
function they appear in (Python 3.12 inlines comprehensions). Every call is a new step, so the same code
reached twice (a loop, a helper called twice) gets distinct keys, and the two sides of a ``branch`` differ.

Open populations and asynchrony (issue 37) are options of :meth:`AggregateEngine.step` and of the engine, not of
programs: ``alive`` (bool ``[B, N]``) takes the dead devices out of the topology (:meth:`Topology.masked`, as
source and as destination), drops their state (a device that rejoins starts from ``rep``'s ``init``) and keeps
them from firing; ``fires`` (a bool ``[B, N]`` tensor or a :class:`~scarlib.aggregate.asynchrony.Clocks`) says
who runs each round, the others keeping state and output; a
:class:`~scarlib.aggregate.asynchrony.Channel` given to the engine routes ``nbr`` through lossy, delayed,
expiring per-link mailboxes. Why there: the same program then runs lock-step or as a real swarm, and with none of
them given a round takes exactly the lock-step path (the same tensors, no extra work). A dead device outputs
what a lone device with fresh state computes (e.g. ``inf`` for ``distance_to`` off a source); a device fires in
its first round alive whatever its clock says (it has no earlier output).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .asynchrony import Channel, Clocks, Mailboxes, clone_output, merge_output, merge_state
from .topology import Topology

__all__ = ["AggregateEngine", "StateMismatchError", "current", "Entry", "STATE_FORMAT", "KEY_SCHEME"]

#: one stored call site: (leaf values, each [B*N, ...]; present mask [B*N] or None for all)
Entry = tuple[tuple[Tensor, ...], Tensor | None]

#: version of the layout :meth:`AggregateEngine.state_dict` writes (1: unversioned, keys from line numbers)
STATE_FORMAT = 2
#: how alignment keys are built (see the module docstring)
KEY_SCHEME = "call-path/1"

#: frames that count as part of the function they appear in
_INLINED = frozenset({"<listcomp>", "<dictcomp>", "<setcomp>", "<genexpr>"})

_ACTIVE: list[_Round] = []


class StateMismatchError(ValueError):
    """A loaded state does not fit the program: its structure (the aggregate calls) changed."""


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
        "domain",
        "domain_flat",
        "nodes",
        "frames",
        "prev",
        "cur",
        "rejected",
        "mail",
        "b",
        "n",
    )

    def __init__(self, engine: AggregateEngine) -> None:
        self.engine = engine
        self.b, self.n = engine.num_envs, engine.n
        self.topology: Topology | None = None
        self.sensors: dict[str, Tensor] = {}
        self.domain: Tensor | None = None  # bool [B, N] devices in the current branch, None = all
        self.domain_flat: Tensor | None = None
        # id(frame) -> [key of that call, number of its child calls so far]; ``frames`` keeps those frames
        # alive for the round, so no id is reused by another frame
        self.nodes: dict[int, list] = {}
        self.frames: list[Any] = []
        self.prev: dict[str, Entry] = {}
        self.cur: dict[str, Entry] = {}
        self.rejected: list[str] = []  # keys whose stored value did not fit the program (shape, arity)
        self.mail: Mailboxes | None = None  # set for the rounds of an engine with a Channel

    def site(self, tag: str) -> str:
        """The alignment key of the primitive ``tag`` that called this, unique within the round."""
        prim = sys._getframe(1)
        caller = prim.f_back
        node = self.nodes.get(id(caller))
        if node is None:
            node = self._enter(caller)
        key = self.engine._child_key(node, tag)
        self.nodes[id(prim)] = [key, 0]
        self.frames.append(prim)
        return key

    def _enter(self, f: Any) -> list:
        """Register ``f`` and its not yet registered callers (up to the round's root); ``f``'s node."""
        nodes = self.nodes
        chain = []
        node = None
        while node is None:
            if f is None:
                raise RuntimeError("aggregate primitive called outside the engine's round")
            chain.append(f)
            f = f.f_back
            node = nodes.get(id(f))
        child_key = self.engine._child_key
        for g in reversed(chain):
            code = g.f_code
            if code.co_name not in _INLINED:
                node = [child_key(node, getattr(code, "co_qualname", code.co_name)), 0]
            nodes[id(g)] = node
            self.frames.append(g)
        return node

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
    devices; with ``channel`` (a :class:`~scarlib.aggregate.asynchrony.Channel`) neighbours' values travel
    through lossy, delayed mailboxes.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import AggregateEngine, knn, sense
        >>> from scarlib.aggregate.lib import distance_to
        >>> eng = AggregateEngine(lambda: distance_to(sense("source")), num_envs=4, n=100)
        >>> topo = knn(torch.rand(4, 100, 2), k=5, symmetric=True)
        >>> sensors = {"source": torch.arange(100).expand(4, 100) == 0}
        >>> d = eng.step(topo, sensors, rounds=20)
        >>> d.shape, bool((d[:, 0] == 0).all())
        (torch.Size([4, 100]), True)
    """

    def __init__(
        self,
        program: Callable[[], Any],
        num_envs: int,
        n: int,
        device: str | torch.device = "cpu",
        channel: Channel | None = None,
    ):
        self.program = program
        self.num_envs = int(num_envs)
        self.n = int(n)
        self.device = torch.device(device)
        self.round_count = 0
        self.channel = channel
        self._mail = None if channel is None else Mailboxes(channel, self.device)
        # devices that have not fired since they started, were reset or rejoined (True: all, False: none)
        self._fresh: Tensor | bool = True
        self._last_out: Any = None  # the latest round's output, what a device that does not fire repeats
        self._ctx = _Round(self)
        self._names: dict[tuple[str, str, int], str] = {}  # (parent key, name, ordinal) -> key, reused
        self._expect: frozenset[str] | None = None  # keys of a loaded state, checked in the next round
        self._mid = torch.arange(self.n, device=self.device).expand(self.num_envs, self.n)

    # ---- alignment keys ------------------------------------------------------------------------------------

    def _child_key(self, node: list, name: str) -> str:
        """The key of the next call (of ``name``) made by the call ``node``; advances its counter."""
        parent, ordinal = node[0], node[1]
        node[1] = ordinal + 1
        cache = (parent, name, ordinal)
        key = self._names.get(cache)
        if key is None:
            step = f"{name}:{ordinal}"
            key = self._names[cache] = f"{parent}/{step}" if parent else step
        return key

    # ---- running -------------------------------------------------------------------------------------------

    def step(
        self,
        topology: Topology,
        sensors: dict[str, Tensor] | None = None,
        rounds: int = 1,
        alive: Tensor | None = None,
        fires: Tensor | Clocks | None = None,
    ) -> Any:
        """Run ``rounds`` rounds on ``topology``; return the last round's value.

        ``alive`` (bool ``[B, N]``, ``None``: all) holds for these rounds: dead devices are nobody's neighbours,
        do not fire, export nothing and lose their state. ``fires`` says who fires in each round: ``None``
        (everyone), a bool ``[B, N]`` (the same every round) or ``[rounds, B, N]`` tensor, or a
        :class:`~scarlib.aggregate.asynchrony.Clocks` (ticked once per round). With all three at their defaults
        and no channel, the rounds are the lock-step ones, bit for bit.

        Example:
            >>> import torch
            >>> from scarlib.aggregate import AggregateEngine, knn, rep
            >>> eng = AggregateEngine(lambda: rep(0, lambda r: r + 1), num_envs=1, n=4)   # counts its firings
            >>> topo = knn(torch.rand(1, 4, 2), k=2)
            >>> eng.step(topo, rounds=3, fires=torch.tensor([[True, True, False, False]]))  # 2, 3 fire once (join)
            tensor([[3, 3, 1, 1]])
            >>> eng.step(topo, rounds=2, alive=torch.tensor([[True, False, True, True]]))   # 1 dies: alone, afresh
            tensor([[5, 1, 3, 3]])
            >>> eng.step(topo)                                                             # 1 rejoins from init
            tensor([[6, 1, 4, 4]])
        """
        if topology.idx.shape[:2] != (self.num_envs, self.n):
            raise ValueError(f"topology is [B={topology.num_envs}, N={topology.n}], engine [{self.num_envs}, {self.n}]")
        ctx = self._ctx
        ctx.sensors = {} if sensors is None else sensors
        out = None
        if alive is None and fires is None and self._mail is None:  # lock-step: the plain path
            ctx.topology = topology
            for _ in range(rounds):
                out = self._round(ctx)
            if rounds > 0:
                self._fresh, self._last_out = False, out
            return out
        shape = (self.num_envs, self.n)
        if alive is not None:
            if alive.shape != shape:
                raise ValueError(f"alive must be [B={self.num_envs}, N={self.n}], got {tuple(alive.shape)}")
            alive = alive.to(self.device).bool()
            topology = topology.masked(alive)
            self._forget(~alive)
        if isinstance(fires, Tensor):
            fires = fires.to(self.device).bool()
            if fires.shape not in (shape, (rounds, *shape)):
                raise ValueError(f"fires must be [B, N] or [rounds, B, N] {(rounds, *shape)}, got {tuple(fires.shape)}")
        ctx.topology = topology
        for r in range(rounds):
            if fires is None or isinstance(fires, Tensor):
                f = fires if fires is None or fires.dim() == 2 else fires[r]
            else:
                f = fires.tick().to(self.device)
            out = self._async_round(ctx, f, alive)
        return out

    def _async_round(self, ctx: _Round, fires: Tensor | None, alive: Tensor | None) -> Any:
        """One round where only some devices fire (and/or messages go through the channel)."""
        fresh = self._fresh
        if fires is None or fresh is True:
            fired = torch.ones(self.num_envs, self.n, dtype=torch.bool, device=self.device)
        else:
            fired = fires if fresh is False else fires | fresh
        if alive is not None:
            fired = fired & alive
        mail = self._mail
        topo = ctx.topology
        assert topo is not None
        if mail is not None:
            mail.begin(topo)
            ctx.mail = mail
        try:
            out = self._evaluate(ctx)
        finally:
            ctx.mail = None
        fired_flat = fired.reshape(-1)
        ctx.prev = merge_state(ctx.prev, ctx.cur, fired_flat, None if alive is None else alive.reshape(-1))
        if self._last_out is not None:
            out = merge_output(out, self._last_out, fired if alive is None else fired | ~alive)
        self._last_out = out
        self._fresh = False if alive is None else ~alive
        if mail is not None:
            mail.end(ctx.prev, fired_flat)
        self.round_count += 1
        return out

    def _forget(self, dead: Tensor) -> None:
        """Drop the state of the ``dead`` devices (bool ``[B, N]``); they are fresh when they come back."""
        keep = ~dead.reshape(-1)
        self._ctx.prev = {k: (v, keep if p is None else p & keep) for k, (v, p) in self._ctx.prev.items()}
        fresh = self._fresh
        self._fresh = fresh if fresh is True else dead if fresh is False else fresh | dead

    def _round(self, ctx: _Round) -> Any:
        out = self._evaluate(ctx)
        ctx.prev = ctx.cur
        self.round_count += 1
        return out

    def _evaluate(self, ctx: _Round) -> Any:
        """Run the program once: ``ctx.prev`` in, ``ctx.cur`` out."""
        ctx.domain = ctx.domain_flat = None
        ctx.cur = {}
        ctx.rejected = []
        ctx.nodes = {id(sys._getframe()): ["", 0]}
        _ACTIVE.append(ctx)
        try:
            out = self.program()
        finally:
            _ACTIVE.pop()
            ctx.nodes = {}
            ctx.frames.clear()
        if self._expect is not None:
            self._check_loaded(ctx)
        return out

    def _check_loaded(self, ctx: _Round) -> None:
        """First round after :meth:`load_state_dict`: fail if the program no longer fits the loaded state."""
        loaded, rejected = self._expect, list(dict.fromkeys(ctx.rejected))
        assert loaded is not None
        missing = [k for k in ctx.cur if k not in loaded]
        unused = sorted(loaded.difference(ctx.cur))
        if rejected or (missing and unused):
            parts = []
            if rejected:
                parts.append(f"{len(rejected)} stored value(s) do not fit (arity, shape or dtype): {_few(rejected)}")
            if missing and unused:
                parts.append(
                    f"the program uses {len(missing)} key(s) the state lacks: {_few(missing)}; "
                    f"{len(unused)} loaded key(s) go unused: {_few(unused)}"
                )
            raise StateMismatchError(
                "the loaded aggregate state does not match this program (its aggregate calls changed since the "
                f"state was saved): {'; '.join(parts)}. Nothing was updated; call reset() to discard the loaded "
                "state deliberately."
            )
        self._expect = None

    # ---- state ---------------------------------------------------------------------------------------------

    def reset(self, env_mask: Tensor | None = None) -> None:
        """Forget all ``rep``/``nbr`` state of the devices of the selected environments (``None`` = all).

        Example:
            >>> import torch
            >>> from scarlib.aggregate import AggregateEngine, knn, rep
            >>> eng = AggregateEngine(lambda: rep(0, lambda r: r + 1), num_envs=2, n=3)
            >>> topo = knn(torch.rand(2, 3, 2), k=2)
            >>> eng.step(topo, rounds=3)
            tensor([[3, 3, 3],
                    [3, 3, 3]])
            >>> eng.reset(torch.tensor([True, False]))     # only env 0 starts afresh
            >>> eng.step(topo)
            tensor([[1, 1, 1],
                    [4, 4, 4]])
            >>> eng.reset()                                # every env
            >>> eng.step(topo)
            tensor([[1, 1, 1],
                    [1, 1, 1]])
        """
        if self._mail is not None:
            self._mail.reset(env_mask, self.n)
        if env_mask is None:
            self._ctx.prev = {}
            self._expect = None
            self._fresh, self._last_out = True, None
            return
        env_mask = env_mask.to(self.device).bool()
        keep = (~env_mask).repeat_interleave(self.n)
        self._ctx.prev = {k: (v, keep if p is None else p & keep) for k, (v, p) in self._ctx.prev.items()}
        if self._fresh is not True:
            rows = env_mask[:, None].expand(self.num_envs, self.n)
            self._fresh = rows if self._fresh is False else self._fresh | rows

    def state_dict(self) -> dict[str, Any]:
        """All state as plain tensors (and ints/strings), for checkpoints; restores bit-identically.

        That includes the asynchronous runtime (who has not fired yet, the last output, the channel's mailboxes
        and loss generator); a :class:`~scarlib.aggregate.asynchrony.Clocks` given to :meth:`step` has its own
        ``state_dict``.

        The layout is versioned (``format``, ``key_scheme``): :meth:`load_state_dict` refuses any other.

        Example:
            >>> import torch
            >>> from scarlib.aggregate import AggregateEngine, knn, sense
            >>> from scarlib.aggregate.lib import distance_to
            >>> program = lambda: distance_to(sense("s"))
            >>> topo, s = knn(torch.rand(4, 100, 2)), {"s": torch.arange(100).expand(4, 100) < 3}
            >>> eng = AggregateEngine(program, 4, 100)
            >>> _ = eng.step(topo, s, rounds=5)
            >>> sd = eng.state_dict()
            >>> sd["format"], sd["key_scheme"]
            (2, 'call-path/1')
            >>> eng2 = AggregateEngine(program, 4, 100)
            >>> eng2.load_state_dict(sd)
            >>> torch.equal(eng.step(topo, s), eng2.step(topo, s))
            True
        """
        state = {}
        for key, (values, present) in self._ctx.prev.items():
            entry: dict[str, Any] = {"values": [v.clone() for v in values]}
            if present is not None:
                entry["present"] = present.clone()
            state[key] = entry
        fresh = self._fresh
        runtime: dict[str, Any] = {
            "fresh": fresh.clone() if isinstance(fresh, Tensor) else fresh,
            "last_out": clone_output(self._last_out),
        }
        if self._mail is not None and self.channel is not None:
            runtime["mail"] = self._mail.state_dict()
            runtime["channel"] = self.channel.state_dict()
        return {
            "format": STATE_FORMAT,
            "key_scheme": KEY_SCHEME,
            "round_count": self.round_count,
            "num_envs": self.num_envs,
            "n": self.n,
            "state": state,
            "runtime": runtime,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned.

        Raises ``ValueError`` for a state of another format or key scheme (e.g. one saved before keys were call
        paths) or size; and, in the first round after loading a non-empty state, :class:`StateMismatchError`
        when the program's aggregate calls no longer match the state's keys (instead of silently restarting
        them from their initial values).
        """
        fmt, scheme = d.get("format", 1), d.get("key_scheme")
        if fmt != STATE_FORMAT or scheme != KEY_SCHEME:
            raise ValueError(
                f"aggregate engine state has format {fmt!r} with key scheme {scheme!r}; this version reads only "
                f"format {STATE_FORMAT} with key scheme {KEY_SCHEME!r}"
                + (
                    " (format 1 keyed state by source line numbers and bytecode offsets, which cannot be mapped "
                    "to call paths: start from a fresh state)"
                    if fmt == 1
                    else ""
                )
            )
        if (d["num_envs"], d["n"]) != (self.num_envs, self.n):
            raise ValueError(
                f"state_dict is for {d['num_envs']} environments x {d['n']} devices, "
                f"the engine has {self.num_envs} x {self.n}"
            )
        prev: dict[str, Entry] = {}
        for key, entry in d["state"].items():
            present = entry.get("present")
            prev[key] = (
                tuple(v.to(self.device).clone() for v in entry["values"]),
                None if present is None else present.to(self.device).clone(),
            )
        self.round_count = int(d["round_count"])
        self._ctx.prev = prev
        runtime = d.get("runtime")
        if runtime is None:  # saved before asynchrony: every device had fired in the latest round
            self._fresh, self._last_out = not prev, None
        else:
            fresh = runtime["fresh"]
            self._fresh = fresh.to(self.device).clone() if isinstance(fresh, Tensor) else bool(fresh)
            self._last_out = clone_output(runtime["last_out"])
            if self._mail is not None and self.channel is not None:
                if "mail" in runtime:
                    self._mail.load_state_dict(runtime["mail"])
                    self.channel.load_state_dict(runtime["channel"])
                else:
                    self._mail.reset(None, self.n)
        self._ctx.rejected = []
        self._expect = frozenset(prev) if prev else None


def _few(keys: list[str], limit: int = 3) -> str:
    shown = ", ".join(repr(k) for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")
