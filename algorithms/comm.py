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

import torch
from torch import Tensor, nn

from scarlib.aggregate import NbrField, max_hood, mean_hood, sum_hood
from scarlib.envs.swarm_env import MEMORY, MEMORY_UPDATE, NEIGHBOUR_VECTORS, NEIGHBOURS

__all__ = [
    "AGGREGATES",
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
#: Bytes of one message entry (float32).
BYTES_PER_FLOAT = 4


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
    offset = (torch.arange(f, device=values.device) * n).view(f, 1, 1)
    flat = (neighbours.clamp(min=0) + offset).reshape(-1)
    gathered = values.reshape(f * n, d).index_select(0, flat).view(f, n, k, d)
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
    state too (a PPO critic reads the actor's state but does not hand one on).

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
    ) -> None:
        super().__init__()
        if aggregate not in AGGREGATES:
            raise ValueError(f"model.aggregate={aggregate!r} is not valid; allowed values: {list(AGGREGATES)}")
        if not hidden or rounds < 1 or message_dim < 1 or memory < 0:
            raise ValueError(
                "model.hidden needs a layer, model.rounds and model.message_dim must be >= 1, model.memory >= 0"
            )
        self.n_agents = n_agents
        self.rounds, self.message_dim, self.how, self.relative = int(rounds), int(message_dim), aggregate, relative
        self.act = activation()
        self.memory_size, self.emits_memory = int(memory), bool(emits_memory)
        widths = [obs_size + self.memory_size, *hidden]
        self.encoder = nn.ModuleList(AgentLinear(a, b, n_agents) for a, b in zip(widths[:-1], widths[1:], strict=True))
        h, m = widths[-1], self.message_dim
        self.message = nn.ModuleList(AgentLinear(h, m, n_agents) for _ in range(self.rounds))
        self.edge = nn.ModuleList(AgentLinear(m + 2, m, n_agents) for _ in range(self.rounds if relative else 0))
        scored = self.rounds if aggregate == "attention" else 0
        self.query = nn.ModuleList(AgentLinear(h, m, n_agents) for _ in range(scored))
        self.update = nn.ModuleList(AgentLinear(h + m, h, n_agents) for _ in range(self.rounds))
        s = self.memory_size
        self.remember = nn.ModuleList(AgentLinear(h, s, n_agents) for _ in range(1 if s else 0))
        self.gate = nn.ModuleList(AgentLinear(h + s, s, n_agents) for _ in range(1 if s else 0))
        self.head = AgentLinear(h + s, n_outputs, n_agents)

    @property
    def message_bytes_per_agent_step(self) -> int:
        """Bytes each agent sends per env step: ``rounds × message_dim × 4`` (float32 messages)."""
        return self.rounds * self.message_dim * BYTES_PER_FLOAT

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
        h = observation.reshape(-1, n, observation.shape[-1])
        nbrs = neighbours.reshape(-1, n, k)
        vectors = None
        if self.relative:
            if neighbour_vectors is None:
                raise ValueError("model.relative=true: the network needs the neighbour vectors")
            vectors = neighbour_vectors.reshape(-1, n, k, 2).to(h.dtype)
        state = None
        if self.memory_size:
            if memory is None:
                raise ValueError(f"model.memory={self.memory_size}: the network needs the carried state {MEMORY}")
            state = memory.reshape(-1, n, self.memory_size).to(h.dtype)
            h = torch.cat([h, state], dim=-1)
        for layer in self.encoder:
            h = self.act(layer(h))
        for r in range(self.rounds):
            received = exchange(self.message[r](h), nbrs)  # [F, N, K, M]
            if vectors is not None:
                edges = self.act(self.edge[r](torch.cat([received.values, vectors], dim=-1)))
                received = NbrField(edges, received.mask, received.self_value)
            scores = None
            if self.how == "attention":
                query = self.query[r](h)  # [F, N, M]
                scores = (received.values * query.unsqueeze(-2)).sum(-1) / math.sqrt(self.message_dim)
            folded = aggregate(received, self.how, scores)
            h = self.act(self.update[r](torch.cat([h, folded], dim=-1)))
        if state is None:
            out = self.head(h)
            return out.reshape(*batch, n, out.shape[-1])
        z = torch.sigmoid(self.gate[0](torch.cat([h, state], dim=-1)))
        state = (1 - z) * state + z * torch.tanh(self.remember[0](h))
        out = self.head(torch.cat([h, state], dim=-1)).reshape(*batch, n, -1)
        return (out, state.reshape(*batch, n, -1)) if self.emits_memory else out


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
