"""Swarms as they really run: per-device clocks and an imperfect channel, options of the engine's runtime (not of
the programs, which stay the same few lines).

* :class:`Clocks` says which devices fire in a round: each device has its own period (in engine rounds), an
  optional jitter of its intervals and an optional probability of firing at a tick. Give it (or any bool
  ``[B, N]`` tensor) to :meth:`AggregateEngine.step` as ``fires``.
* :class:`Channel` makes ``nbr`` go through per-link mailboxes: each message can be lost (probability ``loss``
  per link and round), arrives ``delay`` rounds late, and a received value is used for at most ``max_age``
  rounds. Give it to the engine at construction (``AggregateEngine(..., channel=Channel(...))``).

What a round means then (the engine's module docstring has the alive mask):

* A device that fires runs the program as in a synchronous round. A device that does not fire keeps its exports
  and ``rep`` state unchanged, sends nothing, and its output for the round is its last output. A device always
  fires in its first round alive (at the start, after ``reset``, after rejoining): it has no output before.
* A message is a device's whole export of a round (every ``nbr``/``share`` site), as in ScaFi: one loss draw per
  link and round covers all sites. Sent at the end of round ``r``, it arrives at the start of round
  ``r + 1 + delay`` if the link exists then (the topology of the arrival round) and the draw does not drop it.
  Each link keeps, per alignment site, the value of the last message that arrived (the mailbox, ``[B, N, K,
  ...]``) and the link's age (rounds since that message arrived, 0 in the round it arrives). A neighbour is seen
  at a site iff it is a link of the current topology, a message arrived on it at most ``max_age - 1`` rounds ago
  (any time, for ``max_age=None``), and that message had a value at the site (it had taken the same branch).
* Mailboxes are keyed on the neighbour's device id: when the topology changes, a slot whose neighbour was already
  a neighbour takes that neighbour's mailbox (wherever its old slot was), a slot with a new neighbour starts
  empty, and a link that disappears (the neighbour moved away or died) forgets what it received. So an old
  neighbour's value is never shown as a new neighbour's.
* With every device firing every round and a perfect channel (``loss=0, delay=0, max_age=None``) the values seen
  are exactly those of the lock-step engine.

Example:
    >>> import torch
    >>> from scarlib.aggregate import AggregateEngine, knn, sense
    >>> from scarlib.aggregate.lib import distance_to
    >>> pos, src = torch.rand(2, 50, 2), {"s": torch.arange(50).expand(2, 50) == 0}
    >>> eng = AggregateEngine(lambda: distance_to(sense("s")), 2, 50, channel=Channel(loss=0.2, max_age=4))
    >>> clocks = Clocks(2, 50, period=torch.randint(1, 4, (2, 50)), jitter=1)
    >>> d = eng.step(knn(pos, k=5, symmetric=True), src, rounds=40, fires=clocks)
    >>> d.shape, bool((d[:, 0] == 0).all())
    (torch.Size([2, 50]), True)
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

import torch
from torch import Tensor

from .field import NbrField, NbrIndex
from .topology import Topology

__all__ = ["Clocks", "Channel"]

#: the age of a link on which nothing arrived since it appeared
NEVER = 1 << 30


def _generator(generator: torch.Generator | None, seed: int, device: torch.device) -> torch.Generator:
    return generator if generator is not None else torch.Generator(device=device).manual_seed(seed)


class Clocks:
    """Per-device clocks: which of the ``B x N`` devices fire in each round, reproducibly from a generator.

    Each device waits ``period`` rounds between firings (an int, or a long ``[B, N]`` tensor of periods >= 1);
    with ``jitter`` each interval is the period plus a uniform integer in ``[-jitter, jitter]`` (at least 1); with
    ``fire_prob < 1`` a device fires at a tick only with that probability (a skipped round; its next tick is not
    moved). ``phase`` is the number of rounds until each device's first tick: ``"random"`` (uniform in ``[0,
    period)``), an int, or a ``[B, N]`` tensor. Every :meth:`tick` draws the same numbers of values from
    ``generator`` (default: a new one seeded with ``seed``): ``B * N`` integers when ``jitter > 0``, then
    ``B * N`` floats when ``fire_prob < 1``; so a seed replays the same firings.

    Example:
        >>> clocks = Clocks(1, 4, period=torch.tensor([[1, 2, 3, 4]]), phase=0)
        >>> torch.stack([clocks.tick()[0] for _ in range(4)]).int().T.tolist()   # per device, its 4 rounds
        [[1, 1, 1, 1], [1, 0, 1, 0], [1, 0, 0, 1], [1, 0, 0, 0]]
        >>> Clocks(2, 3, period=2, fire_prob=0.5, seed=7).tick().shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        num_envs: int,
        n: int,
        period: int | Tensor = 1,
        jitter: int = 0,
        fire_prob: float = 1.0,
        phase: str | int | Tensor = "random",
        generator: torch.Generator | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        self.device = torch.device(device)
        self.shape = (int(num_envs), int(n))
        per = torch.as_tensor(period, dtype=torch.long, device=self.device).expand(self.shape).clone()
        if bool((per < 1).any()):
            raise ValueError("Clocks: every period must be >= 1 round")
        if jitter < 0 or not 0.0 < fire_prob <= 1.0:
            raise ValueError(f"Clocks: need jitter >= 0 and 0 < fire_prob <= 1, got {jitter}, {fire_prob}")
        self.period = per  #: long [B, N] rounds between ticks
        self.jitter = int(jitter)
        self.fire_prob = float(fire_prob)
        self.generator = _generator(generator, seed, self.device)
        if isinstance(phase, str):
            if phase != "random":
                raise ValueError(f"Clocks: phase must be 'random', an int or a [B, N] tensor, got {phase!r}")
            draw = torch.rand(self.shape, generator=self.generator, device=self.device)
            wait = torch.minimum((draw * per).long(), per - 1)
        else:
            wait = torch.as_tensor(phase, dtype=torch.long, device=self.device).expand(self.shape).clone()
            if bool((wait < 0).any()):
                raise ValueError("Clocks: phase must be >= 0")
        self.wait = wait  #: long [B, N] rounds until each device's next tick (0: it fires at the next tick())

    def tick(self) -> Tensor:
        """Advance one round; bool ``[B, N]``: the devices that fire in it."""
        due = self.wait == 0
        interval = self.period
        if self.jitter:
            noise = torch.randint(
                -self.jitter, self.jitter + 1, self.shape, generator=self.generator, device=self.device
            )
            interval = (interval + noise).clamp_min(1)
        self.wait = torch.where(due, interval - 1, self.wait - 1)
        if self.fire_prob < 1.0:
            due = due & (torch.rand(self.shape, generator=self.generator, device=self.device) < self.fire_prob)
        return due

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`load_state_dict` needs to go on with the same firings (countdowns, generator)."""
        return {"wait": self.wait.clone(), "period": self.period.clone(), "generator": self.generator.get_state()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.wait = d["wait"].to(self.device).clone()
        self.period = d["period"].to(self.device).clone()
        self.generator.set_state(d["generator"])


class Channel:
    """How messages travel between neighbours: ``loss`` (probability that a link's message of a round is
    dropped), ``delay`` (rounds a message is late, >= 0) and ``max_age`` (rounds a received value is used: in
    the round it arrives and ``max_age - 1`` more; ``None``: until a newer one arrives or the link goes).

    The loss draws come from ``generator`` (default: a new one seeded with ``seed``): one ``torch.rand`` of the
    topology's ``[B, N, K]`` per round while ``loss > 0``, ``lost = rand < loss``. :meth:`replay` builds a channel
    that uses given ``lost`` masks instead (to replay a recording, or share draws with a reference). The
    mailboxes themselves are the engine's state (see the module docstring).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import AggregateEngine, mid, nbr, radius, reify_hood
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0]]])        # 0 - 1 - 2
        >>> eng = AggregateEngine(lambda: reify_hood(nbr(mid() * 1.0), -1.0), 1, 3, channel=Channel(delay=1))
        >>> [eng.step(radius(pos, 1.5))[0, 1].tolist() for _ in range(3)]  # what device 1 hears: from round 3
        [[-1.0, -1.0], [-1.0, -1.0], [0.0, 2.0]]
    """

    def __init__(
        self,
        loss: float = 0.0,
        delay: int = 0,
        max_age: int | None = None,
        generator: torch.Generator | None = None,
        seed: int = 0,
    ) -> None:
        if not 0.0 <= loss <= 1.0 or delay < 0 or (max_age is not None and max_age < 1):
            raise ValueError(f"Channel: need 0 <= loss <= 1, delay >= 0, max_age >= 1; got {loss}, {delay}, {max_age}")
        self.loss = float(loss)
        self.delay = int(delay)
        self.max_age = None if max_age is None else int(max_age)
        self.generator = generator
        self.seed = int(seed)
        self._replay: Iterator[Tensor] | None = None

    @classmethod
    def replay(cls, lost: Iterable[Tensor], delay: int = 0, max_age: int | None = None) -> Channel:
        """A channel whose ``r``-th round drops the links where ``lost[r]`` (bool ``[B, N, K]``) is true.

        Example:
            >>> ch = Channel.replay(torch.zeros(5, 1, 3, 2, dtype=torch.bool), delay=1)   # 5 rounds, no loss
            >>> ch.draw_lost((1, 3, 2), torch.device("cpu")).shape
            torch.Size([1, 3, 2])
        """
        ch = cls(0.0, delay, max_age)
        ch._replay = iter(lost)
        return ch

    def draw_lost(self, shape: tuple[int, int, int], device: torch.device) -> Tensor | None:
        """This round's dropped links, bool ``shape`` (``None``: none dropped, nothing drawn)."""
        if self._replay is not None:
            try:
                return next(self._replay).to(device).bool()
            except StopIteration:
                raise RuntimeError("Channel.replay: the given loss masks ran out") from None
        if self.loss <= 0.0:
            return None
        if self.generator is None:
            self.generator = _generator(None, self.seed, device)
        return torch.rand(shape, generator=self.generator, device=device) < self.loss

    def state_dict(self) -> dict[str, Any]:
        """The generator's state (for a checkpoint)."""
        return {} if self.generator is None else {"generator": self.generator.get_state()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        if "generator" in d:
            if self.generator is None:
                self.generator = torch.Generator().manual_seed(self.seed)
            self.generator.set_state(d["generator"])


# ---- the engine's side: mailboxes and the merge of non-firing devices ----------------------------------------

Entry = tuple[tuple[Tensor, ...], Tensor | None]


class Mailboxes:
    """Per-link mailboxes of an engine with a :class:`Channel` (internal; the engine drives it).

    ``begin(topology)`` before a round works out which messages arrive (and remaps the slots if the topology
    changed), ``gather(key, e, topology)`` is ``nbr``'s view of a site, ``end(state, sent)`` after the round posts
    the round's exports.
    """

    def __init__(self, channel: Channel, device: torch.device) -> None:
        self.channel = channel
        self.device = device
        self._clear()

    def _clear(self) -> None:
        channel = self.channel
        self.src: Tensor | None = None  # long [B, N, K] neighbour id each slot's mailbox holds
        self.link: Tensor | None = None  # bool [B, N, K] the slot was a link in the last round
        self.age: Tensor | None = None  # int32 [B, N, K] rounds since a message arrived (NEVER: none)
        self.boxes: dict[str, tuple[Tensor, Tensor]] = {}  # key -> (values [B, N, K, ...], present [B, N, K])
        self.history: deque[tuple[dict[str, Entry], Tensor]] = deque(maxlen=channel.delay + 1)
        self._topo: Topology | None = None
        # the current round
        self.remap: tuple[Tensor, Tensor] | None = None  # (old slot of each slot's neighbour, it had one)
        self.arrive: Tensor | None = None  # bool [B, N, K] a message arrives on the link now
        self.visible: Tensor | None = None  # bool [B, N, K] link whose last message is still fresh enough
        self.msg: dict[str, Entry] | None = None  # the exports that arrive now (state of round t - 1 - delay)
        self.touched: dict[str, tuple[Tensor, Tensor]] = {}

    def begin(self, topo: Topology) -> None:
        b, n, k = topo.idx.shape
        dev = topo.idx.device
        self.remap = None
        if self.age is None or self.src is None or self.link is None:
            age = torch.full((b, n, k), NEVER, dtype=torch.int32, device=dev)
        elif topo is not self._topo:
            match = (self.src[:, :, None, :] == topo.idx[..., None]) & self.link[:, :, None, :]  # [B, N, K, K_old]
            found = match.any(-1)
            frm = match.to(torch.uint8).argmax(-1) if match.shape[-1] else torch.zeros_like(topo.idx)
            old = self.age.gather(2, frm) if match.shape[-1] else torch.full_like(frm, NEVER, dtype=torch.int32)
            age = torch.where(found, old, NEVER)
            self.remap = (frm, found)
        else:
            age = self.age
        lost = self.channel.draw_lost((b, n, k), dev)
        d = self.channel.delay
        if len(self.history) > d:
            self.msg, sent = self.history[-(d + 1)]
            arrive = topo.mask & sent.index_select(0, topo.flat_idx).view(b, n, k)
            if lost is not None:
                arrive = arrive & ~lost
        else:
            self.msg, arrive = None, torch.zeros_like(topo.mask)
        age = torch.where(topo.mask, age, NEVER)  # a link that is gone forgets what it received
        self.age = torch.where(arrive, 0, (age + 1).clamp_max(NEVER)).to(torch.int32)
        max_age = self.channel.max_age
        self.arrive = arrive
        self.visible = topo.mask & (self.age < (NEVER if max_age is None else max_age))
        self.touched = {}
        self._topo = topo

    def gather(self, key: str, e: Tensor, topo: Topology) -> tuple[Tensor, Tensor]:
        """What each device last received from each neighbour at ``key`` (values ``[B, N, K, ...]``, mask)."""
        assert self.arrive is not None and self.visible is not None
        b, n, k = topo.idx.shape
        rest = e.shape[2:]
        arrive = self.arrive
        box = self.boxes.get(key)
        if box is not None and (box[0].shape[3:] != rest or box[0].dtype != e.dtype):
            box = None
        if box is not None and self.remap is not None:
            frm, found = self.remap
            view = frm.view(b, n, k, *([1] * len(rest))).expand(b, n, k, *rest)
            box = (box[0].gather(2, view), box[1].gather(2, frm) & found)
        mv: Tensor | None = None
        entry = None if self.msg is None else self.msg.get(key)
        if entry is not None and len(entry[0]) == 1:
            flat = entry[0][0]
            if flat.shape[1:] == rest and flat.dtype == e.dtype:
                mv = flat.index_select(0, topo.flat_idx).view(b, n, k, *rest)
                exported = entry[1]
                mp = arrive
                if exported is not None:
                    mp = arrive & exported.index_select(0, topo.flat_idx).view(b, n, k)
        if mv is None:  # nothing arrives with a value here (messages that arrive say: not aligned)
            if box is None:
                values, present = e.new_zeros((b, n, k, *rest)), torch.zeros_like(arrive)
            else:
                values, present = box[0], box[1] & ~arrive
        else:
            # slots that are no link read the plain gather, so a perfect channel gives the lock-step values
            take = _expand(arrive | ~topo.mask, mv)
            if box is None:
                values, present = torch.where(take, mv, torch.zeros((), dtype=mv.dtype)), mp
            else:
                values, present = torch.where(take, mv, box[0]), mp | (box[1] & ~arrive)
        self.touched[key] = (values, present)
        return values, present & self.visible

    def end(self, state: dict[str, Entry], sent: Tensor) -> None:
        """After a round: its exports ``state`` (sent by the devices ``sent``, flat ``[B*N]``) go out."""
        self.history.append((state, sent))
        self.boxes, self.touched = self.touched, {}
        topo = self._topo
        assert topo is not None
        self.src, self.link = topo.idx, topo.mask
        self.msg = self.arrive = self.visible = self.remap = None

    def reset(self, env_mask: Tensor | None, n: int) -> None:
        """Forget what the devices of the selected environments received and have in flight (``None``: all)."""
        if env_mask is None:
            self._clear()
            return
        keep = ~env_mask.to(self.device).bool()
        if self.age is not None:
            self.age = torch.where(keep.view(-1, 1, 1), self.age, NEVER).to(torch.int32)
        self.boxes = {k: (v, p & keep.view(-1, 1, 1)) for k, (v, p) in self.boxes.items()}
        flat = keep.repeat_interleave(n)
        self.history = deque(((s, sent & flat) for s, sent in self.history), maxlen=self.history.maxlen)

    def state_dict(self) -> dict[str, Any]:
        return {
            "src": self.src,
            "link": self.link,
            "age": self.age,
            "boxes": {k: (v.clone(), p.clone()) for k, (v, p) in self.boxes.items()},
            "history": [(_clone_state(s), sent.clone()) for s, sent in self.history],
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        to = self.device
        self.src = None if d["src"] is None else d["src"].to(to)
        self.link = None if d["link"] is None else d["link"].to(to)
        self.age = None if d["age"] is None else d["age"].to(to)
        self.boxes = {k: (v.to(to), p.to(to)) for k, (v, p) in d["boxes"].items()}
        self.history = deque(
            ((_clone_state(s, to), sent.to(to)) for s, sent in d["history"]), maxlen=self.channel.delay + 1
        )
        self._topo = None  # the next round remaps by device id, whatever topology it gets


def _clone_state(state: dict[str, Entry], device: torch.device | None = None) -> dict[str, Entry]:
    def c(t: Tensor) -> Tensor:
        return t.clone() if device is None else t.to(device).clone()

    return {k: (tuple(c(v) for v in vs), None if p is None else c(p)) for k, (vs, p) in state.items()}


def _expand(mask: Tensor, like: Tensor) -> Tensor:
    return mask.view(*mask.shape, *([1] * (like.dim() - mask.dim())))


def merge_state(prev: dict[str, Entry], cur: dict[str, Entry], fired: Tensor, alive: Tensor | None) -> dict[str, Entry]:
    """The state after a round where only the devices ``fired`` (flat ``[B*N]``) ran: theirs from ``cur``, the
    others' kept from ``prev``; nothing for the dead (``alive`` flat, ``None``: all alive)."""
    out: dict[str, Entry] = {}
    for key, (values, present) in cur.items():
        exported = fired if present is None else present & fired
        old = prev.get(key)
        if old is not None and len(old[0]) == len(values):
            olds, old_present = old
            if all(o.shape == v.shape and o.dtype == v.dtype for o, v in zip(olds, values, strict=True)):
                values = tuple(torch.where(_expand(fired, v), v, o) for v, o in zip(values, olds, strict=True))
                kept = ~fired if old_present is None else old_present & ~fired
                exported = exported | kept
        out[key] = (values, exported if alive is None else exported & alive)
    for key, (olds, old_present) in prev.items():
        if key not in cur:  # a site no device reached this round: the devices that slept keep theirs
            kept = ~fired if old_present is None else old_present & ~fired
            if alive is not None:
                kept = kept & alive
            if bool(kept.any()):
                out[key] = (olds, kept)
    return out


def merge_output(new: Any, old: Any, pick: Tensor) -> Any:
    """``new`` where ``pick`` (bool ``[B, N]``), else ``old``, leaf by leaf (tuples, lists, dicts, NbrField,
    NbrIndex); a leaf whose shape or type changed is ``new``'s."""
    if isinstance(new, Tensor):
        if (
            isinstance(old, Tensor)
            and new.dim() >= 2
            and new.shape[:2] == pick.shape
            and old.shape == new.shape
            and old.dtype == new.dtype
        ):
            return torch.where(_expand(pick, new), new, old)
        return new
    if isinstance(new, NbrField) and isinstance(old, NbrField):
        return NbrField(
            merge_output(new.values, old.values, pick),
            merge_output(new.mask, old.mask, pick),
            merge_output(new.self_value, old.self_value, pick),
        )
    if isinstance(new, NbrIndex) and isinstance(old, NbrIndex):
        is_self = None
        if new.is_self is not None:
            is_self = new.is_self if old.is_self is None else merge_output(new.is_self, old.is_self, pick)
        return NbrIndex(merge_output(new.slot, old.slot, pick), merge_output(new.valid, old.valid, pick), is_self)
    if isinstance(new, (tuple, list)) and type(old) is type(new) and len(old) == len(new):
        items = [merge_output(a, b, pick) for a, b in zip(new, old, strict=True)]
        if hasattr(new, "_fields"):  # a namedtuple
            return type(new)(*items)
        return type(new)(items)
    if isinstance(new, dict) and isinstance(old, dict) and new.keys() == old.keys():
        return {k: merge_output(v, old[k], pick) for k, v in new.items()}
    return new


def clone_output(x: Any) -> Any:
    """A copy of a program's output tree (tensors cloned), for a checkpoint."""
    if isinstance(x, Tensor):
        return x.clone()
    if isinstance(x, NbrField):
        return NbrField(x.values.clone(), x.mask.clone(), x.self_value.clone())
    if isinstance(x, NbrIndex):
        return NbrIndex(x.slot.clone(), x.valid.clone(), None if x.is_self is None else x.is_self.clone())
    if isinstance(x, (tuple, list)):
        items = [clone_output(v) for v in x]
        return type(x)(*items) if hasattr(x, "_fields") else type(x)(items)
    if isinstance(x, dict):
        return {k: clone_output(v) for k, v in x.items()}
    return x
