"""Learned fields: a network whose forward pass is an aggregate program with trainable parts (``model=comm``).

Every agent (device) runs the same few steps, vectorised over all agents of all frames at once::

    h = encoder(observation)                          # a field [F, N, H]
    repeat rounds times:
        m = message(h)                                # what each device sends: message_dim floats
        e = nbr(m)                                    # its neighbours' messages [F, N, K, M] (masked where none)
        e = edge(e, nbr_vector()) if relative        # each received message with the vector to its sender
        a = fold_hood(e)                              # mean / max / attention over the valid neighbours
        h = update(h, a)
    output = head(h)                                  # Q-values, logits or a value

With ``memory`` > 0 the program also keeps a learned ``rep``: a state ``s`` of ``memory`` floats per device,
carried by the environment from one env step to the next (``("agents", "memory")``, zeros at a reset or when a
device joins)::

    h = encoder(observation, s)                       # what I see and what I remembered
    ... the rounds, as above ...
    s' = (1 - z) * s + z * tanh(remember(h))          # z = sigmoid(gate(h, s)): a gated update of the rep
    output = head(h, s')                              # so the update is trained by this step's loss

With ``gradients`` = G > 0 the program also keeps G **learned gradients**: ``distance_to`` with a learned source
and a learned metric, relaxed over the neighbourhood each round and carried between steps after the gated state::

    src = FAR * (1 - sigmoid(source(observation)))    # each device's own value: 0 where it is a source
    c = softplus(cost(nbr_vector(), |nbr_vector()|))  # a learned non-negative length of each link [F, N, K, G]
    repeat gradient_rounds times:
        d = softmin(src, nbr(d) + c)                  # a smooth min-plus relaxation, as distance_to's (Bellman-Ford)
    h = fuse(h, 1 / (1 + d), Σ softmin weight × unit vector to each neighbour)  # how near, and which way

``d`` travels as ``1 / (1 + d)`` in the last G floats of the carried state (so the env's zeros mean "no route
known", as ``distance_to``'s +inf). A non-source's own value is FAR (:data:`SOURCE_FAR` links), above any route
of a swarm, as ``distance_to``'s +inf, so the gradient does not stop at the distances of the swarms it was trained
on; a device becomes a source by learning to sense it. The softmin (:func:`relax`, temperature
``gradient_temperature``) gives every route a gradient, so the sources and links can be learned from the policy's
loss (a hard minimum trains only the winning route, and its direction not at all). A minimum and its direction do
not blur with the hop count, as a message relayed through a network at every hop does.

The policy writes ``s'`` under ``("agents", "memory_update")`` and the env hands it back as the next step's
``("agents", "memory")``, so what one device heard keeps travelling ``rounds`` hops per step, step after step,
like a hand-written gradient's ``rep``. Learners store ``s`` with each frame (and the next frame's), as they store
the neighbour graph, and train on it as data (a stored-state recurrence, no backpropagation through time).

``nbr`` here is :func:`exchange`: a gather of the senders' values by the neighbour indices of each frame
(``("agents", "neighbours")``, long ``[*B, N, K]``, −1 for an empty slot, which the environment writes at every
reset and step), so each frame is a whole swarm with its own graph and nothing crosses frames. A round costs
O(N·K) per frame; the folds are the engine's own (:func:`scarlib.aggregate.mean_hood`, ...). Everything is
differentiable: gradients flow from an agent's output back through the messages into its neighbours' encoders
(DIAL / GNN-style learned communication). The rounds run within one env step, on that step's observations, as
synchronous rounds of the field calculus: round ``r`` reads the neighbours' messages of round ``r − 1``.

Parameters are shared by all agents (ctde: one network, runs at any N) or one set per agent (dtde, federated:
:class:`AgentLinear` with a leading agent dimension; each message is made with its sender's parameters, each
edge, fold and update with its receiver's).

The observation the encoder reads is whatever the task's observation program computed (hand-written fields:
``distance_to``, ``broadcast``, ...), so hand-written and learned fields compose: see ``docs/learned-fields.md``.

Example::

    net = CommNet(obs_size=10, n_outputs=9, hidden=[64], message_dim=16, rounds=2, aggregate="attention")
    q = net(obs, neighbours, vectors)        # obs [B, N, 10], neighbours long [B, N, K], vectors [B, N, K, 2]
    net.message_bytes_per_agent_step         # 2 rounds x 16 floats x 4 bytes = 128
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from scarlib.aggregate import NbrField, max_hood, mean_hood, sum_hood
from scarlib.envs.swarm_env import MEMORY, MEMORY_UPDATE, NEIGHBOUR_VECTORS, NEIGHBOURS

__all__ = [
    "AGGREGATES",
    "message_bytes",
    "relax",
    "senders",
    "source_value",
    "AgentLinear",
    "CommNet",
    "MEMORY",
    "MEMORY_UPDATE",
    "NEIGHBOURS",
    "NEIGHBOUR_VECTORS",
    "Then",
    "aggregate",
    "exchange",
    "input_keys",
    "output_keys",
]

#: ``model.aggregate``'s values: how a device folds the messages it received.
AGGREGATES = ("mean", "max", "attention")
#: A learned gradient's own value where a device is no source (``model.gradients``), in links: above any route.
SOURCE_FAR = 1000.0
#: Its source logit's initial bias: own value FAR × (1 − sigmoid(−4)) ≈ 982 links, no device starts as a source.
SOURCE_LOGIT = -4.0
#: Bytes of one message entry (float32).
BYTES_PER_FLOAT = 4


def senders(neighbours: Tensor) -> Tensor:
    """The flat index ``frame × N + sender`` of every slot of ``neighbours`` (long ``[F, N, K]``, −1: none), for
    one ``index_select`` of ``[F × N, D]`` values; an empty slot points at its frame's device 0 (mask it).

    Example:
        >>> senders(torch.tensor([[[1], [-1]], [[1], [0]]]))
        tensor([1, 0, 3, 2])
    """
    f, n, _ = neighbours.shape
    offset = (torch.arange(f, device=neighbours.device) * n).view(f, 1, 1)
    return (neighbours.clamp(min=0) + offset).reshape(-1)


def source_value(logits: Tensor) -> Tensor:
    """A learned gradient's own value from its source logits: ``SOURCE_FAR × (1 − sigmoid(logits))`` links, 0 at a
    source, near FAR (above any route) at a device that is none.

    Example:
        >>> source_value(torch.tensor([30.0, -4.0])).round()
        tensor([  0., 982.])
    """
    return SOURCE_FAR * torch.sigmoid(-logits)


def message_bytes(rounds: int, message_dim: int, gradients: int = 0, gradient_rounds: int | None = None) -> int:
    """Bytes each agent sends per env step: ``(rounds × message_dim + gradient_rounds × gradients) × 4``
    (float32; ``gradient_rounds=None``: ``rounds``), for :class:`CommNet` and the ``comm`` config alike.

    Example:
        >>> message_bytes(4, 16), message_bytes(4, 16, gradients=4, gradient_rounds=16)
        (256, 512)
    """
    relaxations = rounds if gradient_rounds is None else gradient_rounds
    return (rounds * message_dim + relaxations * gradients) * BYTES_PER_FLOAT


def exchange(values: Tensor, neighbours: Tensor) -> NbrField:
    """Each device's neighbours' ``values``, within its own frame: the ``nbr`` of a learned field.

    ``values`` is ``[F, N, D]``, ``neighbours`` long ``[F, N, K]`` (the index of the device in each slot, −1 for
    none). Returns a :class:`~scarlib.aggregate.NbrField` with values ``[F, N, K, D]`` (0 in empty slots), the
    validity mask ``[F, N, K]`` and the devices' own values. Differentiable in ``values`` (a gather; its backward
    adds each device's share of its receivers' gradients).

    Example:
        >>> v = torch.tensor([[[1.0], [2.0], [3.0]]])          # one frame, three devices
        >>> nbrs = torch.tensor([[[1, 2], [0, -1], [1, -1]]])  # 0 hears 1, 2; 1 hears 0; 2 hears 1
        >>> exchange(v, nbrs).values[..., 0]
        tensor([[[2., 3.],
                 [1., 0.],
                 [2., 0.]]])
    """
    f, n, d = values.shape
    k = neighbours.shape[-1]
    mask = neighbours >= 0
    gathered = values.reshape(f * n, d).index_select(0, senders(neighbours)).view(f, n, k, d)
    gathered = torch.where(mask.unsqueeze(-1), gathered, torch.zeros_like(gathered))
    return NbrField(gathered, mask, values)


def aggregate(received: NbrField, how: str, scores: Tensor | None = None) -> Tensor:
    """Fold the received messages ``[F, N, K, M]`` over the valid neighbours: ``[F, N, M]``, 0 with none.

    ``how``: ``mean`` (:func:`~scarlib.aggregate.mean_hood`), ``max`` (:func:`~scarlib.aggregate.max_hood`) or
    ``attention``: the sum of the messages weighted by the softmax of ``scores [F, N, K]`` over the valid
    slots (weights 0 on empty slots).

    Example:
        >>> nf = exchange(torch.tensor([[[1.0], [2.0], [4.0]]]), torch.tensor([[[1, 2], [0, -1], [-1, -1]]]))
        >>> aggregate(nf, "mean")[..., 0], aggregate(nf, "max")[..., 0]
        (tensor([[3., 1., 0.]]), tensor([[4., 1., 0.]]))
    """
    if how == "mean":
        return mean_hood(received)
    any_valid = received.mask.any(-1, keepdim=True)
    if how == "max":
        top = max_hood(received)  # -inf where no neighbour
        return torch.where(any_valid, top, torch.zeros_like(top))
    if how == "attention":
        if scores is None:
            raise ValueError("aggregate='attention' needs the scores of the received messages")
        lowest = torch.finfo(scores.dtype).min  # finite: a row with no neighbour gets weights 0, not NaN
        weights = torch.softmax(torch.where(received.mask, scores, lowest), dim=-1) * received.mask
        return sum_hood(NbrField(received.values * weights.unsqueeze(-1), received.mask, received.self_value))
    raise ValueError(f"model.aggregate={how!r} is not valid; allowed values: {list(AGGREGATES)}")


def relax(
    distance: Tensor,
    source: Tensor,
    cost: Tensor,
    neighbours: Tensor,
    rounds: int,
    temperature: float | None = None,
) -> tuple[Tensor, Tensor]:
    """``rounds`` min-plus relaxations of a gradient: ``d = min(source, min_hood(nbr(d) + cost))`` per channel.

    ``distance`` and ``source`` are ``[F, N, G]`` (the start and each device's own value), ``cost`` ``[F, N, K, G]``
    the length of each link, ``neighbours`` long ``[F, N, K]`` (−1: none). Each round reads the previous round's
    values, as :func:`scarlib.aggregate.lib.distance_to`'s ``rep``. Returns the distances ``[F, N, G]`` and each
    neighbour slot's share of them in the last round ``[F, N, K, G]``: with ``temperature=None`` the exact minimum
    (share 1 on the slot it came from, all 0 where the device's own source wins); with a temperature τ the
    smooth minimum ``−τ·ln(mean(exp(−t/τ)))`` over the device's own source and its valid neighbours' values t
    (never below the minimum, so never negative) and the softmin weights, so that every route within ``rounds``
    hops gets a gradient, not only the shortest. Differentiable in ``source`` and ``cost``.

    Example:
        >>> nbrs = torch.tensor([[[1], [2], [-1]]])                 # a path: 0 hears 1, 1 hears 2
        >>> src = torch.tensor([[[9.0], [9.0], [0.0]]])             # device 2 is the source
        >>> d, share = relax(src, src, torch.ones(1, 3, 1, 1), nbrs, rounds=2)
        >>> d[..., 0], share[..., 0, 0]
        (tensor([[2., 1., 0.]]), tensor([[1., 1., 0.]]))
    """
    f, n, k = neighbours.shape
    mask = (neighbours >= 0).unsqueeze(-1)
    far = torch.finfo(cost.dtype).max / 4  # an empty slot is never heard; finite, so its gradient is 0, not NaN
    link = torch.where(mask, cost, torch.full_like(cost, far))  # so the gather needs no mask of its own
    flat = senders(neighbours)
    log_count = torch.log(1 + mask.sum(2).to(source.dtype))  # [F, N, 1]: the own source and the valid neighbours
    share = torch.zeros_like(cost)
    own = -source / (temperature or 1.0)  # the softmin's own-source term, once for every round
    for _ in range(rounds):
        heard = distance.reshape(f * n, -1).index_select(0, flat).view(f, n, k, -1) + link
        if temperature is None:
            best, slot = heard.min(dim=2)
            distance = torch.minimum(source, best)
            won = nn.functional.one_hot(slot, k).movedim(-1, 2).to(cost.dtype)
            share = won * (best < source).unsqueeze(2).to(cost.dtype)
        else:
            spread = torch.logaddexp(own, torch.logsumexp(-heard / temperature, dim=2))
            distance = -temperature * (spread - log_count)
            share = torch.exp(-heard / temperature - spread.unsqueeze(2))  # the softmin weights
    return distance, share


def input_keys(relative: bool, memory: int) -> list[tuple[str, str]]:
    """The tensordict keys a :class:`CommNet` reads, in ``forward``'s order (positional: with memory the vectors'
    place is kept, read only when ``relative``)."""
    keys = [("agents", "observation"), NEIGHBOURS]
    if memory:
        return [*keys, NEIGHBOUR_VECTORS, MEMORY]
    return [*keys, NEIGHBOUR_VECTORS] if relative else keys


def output_keys(memory: int, emits_memory: bool = True) -> list[tuple[str, str]]:
    """The tensordict keys a :class:`CommNet` writes after its output: the updated memory, if it hands one on."""
    return [MEMORY_UPDATE] if memory and emits_memory else []


class AgentLinear(nn.Module):
    """A linear layer shared by all agents (``n_agents=None``: weight ``[out, in]``) or one per agent (weight
    ``[N, out, in]``, bias ``[N, out]``), applied to ``x [F, N, ..., in]`` along its agent dimension 1.

    Each agent's layer is initialised as ``nn.Linear`` initialises one.

    Example:
        >>> layer = AgentLinear(4, 3, n_agents=5)
        >>> layer(torch.randn(2, 5, 4)).shape, layer(torch.randn(2, 5, 6, 4)).shape
        (torch.Size([2, 5, 3]), torch.Size([2, 5, 6, 3]))
    """

    def __init__(self, in_features: int, out_features: int, n_agents: int | None = None) -> None:
        super().__init__()
        layers = [nn.Linear(in_features, out_features) for _ in range(1 if n_agents is None else n_agents)]
        if n_agents is None:
            self.weight = nn.Parameter(layers[0].weight.detach().clone())
            self.bias = nn.Parameter(layers[0].bias.detach().clone())
        else:
            self.weight = nn.Parameter(torch.stack([layer.weight.detach() for layer in layers]))
            self.bias = nn.Parameter(torch.stack([layer.bias.detach() for layer in layers]))

    def forward(self, x: Tensor) -> Tensor:
        if self.weight.dim() == 2:
            return nn.functional.linear(x, self.weight, self.bias)
        extra = x.dim() - 3  # slot dimensions between the agent and the feature dimension
        out = torch.einsum("fn...i,noi->fn...o", x, self.weight)
        n, o = self.bias.shape
        return out + self.bias.view(n, *([1] * extra), o)


class CommNet(nn.Module):
    """The learned-communication network of ``model=comm`` (the module docstring has the program).

    ``hidden``: the encoder's layer widths (the last is the hidden state H); ``message_dim``: M, the floats a
    device sends per round; ``rounds``: exchanges per env step; ``aggregate``: :data:`AGGREGATES`;
    ``relative``: each received message is combined with the vector to its sender (``forward``'s
    ``neighbour_vectors``); ``n_agents``: one parameter set per agent (``None``: shared); ``memory``: floats of
    the learned ``rep`` each device keeps between env steps (0: none); ``emits_memory``: return the updated
    state too (a PPO critic reads the actor's state but does not hand one on); ``gradients``: G learned gradients
    (module docstring), carried in the state after the ``memory`` floats (so the state is ``memory + G`` wide),
    relaxed ``gradient_rounds`` times per step (``None``: ``rounds``) by a softmin at ``gradient_temperature``
    (``None``: the exact minimum, which trains only the winning route).

    ``forward(observation [*B, N, obs], neighbours long [*B, N, K], neighbour_vectors [*B, N, K, 2] (read when
    relative), memory [*B, N, memory] (when memory > 0))`` gives ``[*B, N, n_outputs]`` (with memory and
    ``emits_memory``: that and the updated state); the leading dimensions are flattened into frames, and each
    frame is one swarm.

    Example:
        >>> net = CommNet(obs_size=4, n_outputs=3, hidden=[8], message_dim=5, rounds=2, aggregate="max")
        >>> nbrs = torch.tensor([[[1], [0], [-1]]])                       # 0 <-> 1; 2 hears nobody
        >>> net(torch.randn(1, 3, 4), nbrs, torch.zeros(1, 3, 1, 2)).shape
        torch.Size([1, 3, 3])
        >>> net.message_bytes_per_agent_step                              # 2 rounds x 5 floats x 4 bytes
        40
    """

    def __init__(
        self,
        obs_size: int,
        n_outputs: int,
        hidden: Sequence[int],
        message_dim: int,
        rounds: int = 1,
        aggregate: str = "mean",
        relative: bool = True,
        activation: type[nn.Module] = nn.ReLU,
        n_agents: int | None = None,
        memory: int = 0,
        emits_memory: bool = True,
        gradients: int = 0,
        gradient_rounds: int | None = None,
        gradient_temperature: float | None = 1.0,
        predict: int = 0,
    ) -> None:
        super().__init__()
        if aggregate not in AGGREGATES:
            raise ValueError(f"model.aggregate={aggregate!r} is not valid; allowed values: {list(AGGREGATES)}")
        bad_rounds = gradient_rounds is not None and gradient_rounds < 1
        bad_rounds |= gradient_temperature is not None and not gradient_temperature > 0
        if not hidden or rounds < 1 or message_dim < 1 or min(memory, gradients, predict) < 0 or bad_rounds:
            raise ValueError(
                "model.hidden needs a layer, model.rounds, model.message_dim and model.gradient_rounds must be >= 1, "
                "model.memory, model.gradients and the predicted width >= 0, model.gradient_temperature > 0"
            )
        self.n_agents = n_agents
        self.rounds, self.message_dim, self.how, self.relative = int(rounds), int(message_dim), aggregate, relative
        self.act = activation()
        self.rep_size, self.gradients, self.emits_memory = int(memory), int(gradients), bool(emits_memory)
        self.memory_size = self.rep_size + self.gradients  # the carried state: the gated rep, then the gradients
        self.gradient_rounds = int(rounds if gradient_rounds is None else gradient_rounds)
        self.temperature = None if gradient_temperature is None else float(gradient_temperature)
        widths = [obs_size + self.rep_size, *hidden]
        self.encoder = nn.ModuleList(AgentLinear(a, b, n_agents) for a, b in zip(widths[:-1], widths[1:], strict=True))
        h, m = widths[-1], self.message_dim
        self.message = nn.ModuleList(AgentLinear(h, m, n_agents) for _ in range(self.rounds))
        self.edge = nn.ModuleList(AgentLinear(m + 2, m, n_agents) for _ in range(self.rounds if relative else 0))
        scored = self.rounds if aggregate == "attention" else 0
        self.query = nn.ModuleList(AgentLinear(h, m, n_agents) for _ in range(scored))
        self.update = nn.ModuleList(AgentLinear(h + m, h, n_agents) for _ in range(self.rounds))
        g = self.gradients
        self.source = nn.ModuleList(AgentLinear(obs_size, g, n_agents) for _ in range(1 if g else 0))
        self.cost = nn.ModuleList(AgentLinear(3, g, n_agents) for _ in range(1 if g else 0))
        for layer in self.source:  # own values start near FAR: no device is a source until it learns
            nn.init.constant_(cast(AgentLinear, layer).bias, SOURCE_LOGIT)
        for layer in self.cost:  # links start near one unit each (softplus(ln(e - 1)) = 1): hop counts
            nn.init.constant_(cast(AgentLinear, layer).bias, math.log(math.e - 1))
        self.fuse = nn.ModuleList(AgentLinear(h + 3 * g, h, n_agents) for _ in range(1 if g else 0))
        s = self.rep_size
        self.remember = nn.ModuleList(AgentLinear(h, s, n_agents) for _ in range(1 if s else 0))
        self.gate = nn.ModuleList(AgentLinear(h + s, s, n_agents) for _ in range(1 if s else 0))
        self.head = AgentLinear(h + s, n_outputs, n_agents)
        self.predict = int(predict)
        # it reads the head's input and the gradients' fields, so a loss on the way trains their sources directly
        seen = h + s + 3 * g
        self.predictor = nn.ModuleList(AgentLinear(seen, self.predict, n_agents) for _ in range(1 if predict else 0))
        #: the last forward's prediction of the privileged fields ``[*B, N, predict]``, kept only where it can be
        #: trained (its graph needs gradients): the learner's auxiliary loss reads it after its own forward
        self.prediction: Tensor | None = None

    @property
    def message_bytes_per_agent_step(self) -> int:
        """Bytes each agent sends per env step (:func:`message_bytes`)."""
        return message_bytes(self.rounds, self.message_dim, self.gradients, self.gradient_rounds)

    @property
    def in_keys(self) -> list[tuple[str, str]]:
        """The tensordict keys ``forward`` reads, in its order (:func:`input_keys`)."""
        return input_keys(self.relative, self.memory_size)

    @property
    def out_keys(self) -> list[tuple[str, str]]:
        """The tensordict keys ``forward`` writes after its output (:func:`output_keys`)."""
        return output_keys(self.memory_size, self.emits_memory)

    def forward(
        self,
        observation: Tensor,
        neighbours: Tensor,
        neighbour_vectors: Tensor | None = None,
        memory: Tensor | None = None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        *batch, n, _ = observation.shape
        k = neighbours.shape[-1]
        h = sensed = observation.reshape(-1, n, observation.shape[-1])
        nbrs = neighbours.reshape(-1, n, k)
        vectors = None
        if self.relative or self.gradients:
            if neighbour_vectors is None:
                raise ValueError("model.relative=true or model.gradients > 0: the network needs the neighbour vectors")
            vectors = neighbour_vectors.reshape(-1, n, k, 2).to(h.dtype)
        state = carried = None
        if self.memory_size:
            if memory is None:
                raise ValueError(f"model.memory={self.memory_size}: the network needs the carried state {MEMORY}")
            carried = memory.reshape(-1, n, self.memory_size).to(h.dtype)
            if self.rep_size:
                state = carried[..., : self.rep_size]
                h = torch.cat([h, state], dim=-1)
        for layer in self.encoder:
            h = self.act(layer(h))
        new_gradients = fields = None
        if self.gradients and vectors is not None and carried is not None:
            h, new_gradients, fields = self._gradients(h, sensed, carried[..., self.rep_size :], nbrs, vectors)
        for r in range(self.rounds):
            received = exchange(self.message[r](h), nbrs)  # [F, N, K, M]
            if self.relative and vectors is not None:
                edges = self.act(self.edge[r](torch.cat([received.values, vectors], dim=-1)))
                received = NbrField(edges, received.mask, received.self_value)
            scores = None
            if self.how == "attention":
                query = self.query[r](h)  # [F, N, M]
                scores = (received.values * query.unsqueeze(-2)).sum(-1) / math.sqrt(self.message_dim)
            folded = aggregate(received, self.how, scores)
            h = self.act(self.update[r](torch.cat([h, folded], dim=-1)))
        if carried is None:
            out = self.head(h)
            self._predict(h, batch, n)
            return out.reshape(*batch, n, out.shape[-1])
        parts = []
        if state is not None:
            z = torch.sigmoid(self.gate[0](torch.cat([h, state], dim=-1)))
            state = (1 - z) * state + z * torch.tanh(self.remember[0](h))
            parts.append(state)
            h = torch.cat([h, state], dim=-1)
        if new_gradients is not None:
            parts.append(new_gradients)
        out = self.head(h).reshape(*batch, n, -1)
        self._predict(h if fields is None else torch.cat([h, fields], dim=-1), batch, n)
        new = torch.cat(parts, dim=-1).reshape(*batch, n, -1)
        return (out, new) if self.emits_memory else out

    def _predict(self, h: Tensor, batch: Sequence[int], n: int) -> None:
        """Keep the prediction of the privileged fields from the head's input (and the learned gradients' fields),
        where it carries gradients (a learner's forward; not collection, evaluation or export, which run without)."""
        if not self.predict:
            return
        prediction = self.predictor[0](h)
        if prediction.requires_grad:  # a later forward without (double DQN's next actions) leaves it
            self.prediction = prediction.reshape(*batch, n, -1)

    def _gradients(
        self, h: Tensor, sensed: Tensor, carried: Tensor, nbrs: Tensor, vectors: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The learned gradients (module docstring): ``h`` fused with them, their carried form ``1 / (1 + d)`` and
        their fields ``(1 / (1 + d), heading)`` ``[F, N, 3G]``. A source is what a device senses (its observation),
        as ``distance_to``'s source is a sensor."""
        start = 1 / carried.clamp(min=1e-6, max=1) - 1  # 0 (the env's reset value): far away, no route known
        source = source_value(self.source[0](sensed))
        length = vectors.norm(dim=-1, keepdim=True)
        cost = nn.functional.softplus(self.cost[0](torch.cat([vectors, length], dim=-1)))  # [F, N, K, G]
        distance, share = relax(start, source, cost, nbrs, self.gradient_rounds, temperature=self.temperature)
        unit = vectors / length.clamp(min=1e-12)  # [F, N, K, 2]; 0 in an empty slot
        heading = torch.einsum("fnkg,fnkc->fngc", share, unit)  # toward the neighbours the gradient came through
        near = 1 / (1 + distance)  # bounded, so a swarm wider than the training ones gives no unseen input
        fields = torch.cat([near, heading.flatten(-2)], dim=-1)
        return self.act(self.fuse[0](torch.cat([h, fields], dim=-1))), near, fields


class Then(nn.Module):
    """``second(first(*inputs))``: a network of several inputs followed by a head (``nn.Sequential`` passes one).

    Example::

        body = Then(CommNet(10, 9 + 1, [64], 16), DuelingHead())    # a dueling Q-network that communicates
    """

    def __init__(self, first: nn.Module, second: nn.Module) -> None:
        super().__init__()
        self.first, self.second = first, second

    def forward(self, *inputs: Tensor) -> Tensor | tuple[Tensor, ...]:
        out = self.first(*inputs)
        if isinstance(out, tuple):  # a network that also hands on a state: the head reads the output only
            return (self.second(out[0]), *out[1:])
        return self.second(out)
