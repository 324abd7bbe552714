"""The greedy policy of a trained run as files that need only torch: ``policy.pt2`` and ``policy_weights.pt``.

TorchRL's ``MultiAgentMLP`` keeps its weights in a separate parameter container and runs a module that lives on
the meta device, so ``torch.export``, ``torch.jit.trace`` and ONNX cannot trace it directly. This module reads the
weights out of the algorithm's greedy policy and rebuilds the same computation as a plain ``nn.Module``
(:class:`GreedyPolicy`): the same ``F.linear`` and activation calls on the same shapes (for per-agent parameters,
the batched products that ``torch.vmap`` runs for TorchRL, written out, since vmap does not export), then the
same greedy choice (``argmax`` of Q-values; the mode of the categorical distribution for a stochastic actor).
That module is exported.

Files written next to each other (the run directory, at the end of a run):

``policy.pt2``
    a ``torch.export`` program: observation ``[B, N, obs_size]`` float32 → action indices ``[B, N]`` int64, with
    a dynamic batch dimension ``B`` and, for a shared (CTDE) policy, a dynamic ``N``; per-agent (DTDE) parameters
    fix ``N``. Its example inputs and ``policy.json`` travel inside the archive. The input contract: rank 3,
    float32, finite. An agent whose observation holds a NaN or an inf gets action ``-1`` (:data:`INVALID_ACTION`,
    never a valid index), not a made-up action; a wrong rank or size fails the program's input check. torch
    offers no public in-graph way to raise on data, so the errors that name the contract come from
    :func:`load_policy` (torch only), which checks each input before the program runs.
``policy_weights.pt``
    the weights as a plain state dict of tensors (``layers.<i>.weight`` ``[out, in]``, or ``[N, out, in]`` per
    agent), loadable with ``torch.load(..., weights_only=True)``.
``policy.json``
    what is needed to rebuild the network with plain torch at any ``N`` (CTDE): ``obs_size``, ``n_actions``,
    ``hidden``, ``activation``, ``mode``, ``share_params``, ``n_agents``, ``greedy``.

A policy that communicates (``model=comm``, :class:`GreedyCommPolicy`) exports its **per-swarm step**: the program
takes ``(observation [B, N, obs_size] float32, neighbours [B, N, K] int64, neighbour_vectors [B, N, K, 2] float32)``
and returns the actions ``[B, N]``. The exchange contract: ``neighbours[b, i, s]`` is the index (in ``0..N-1``, the
same swarm ``b``) of the agent in agent i's neighbour slot ``s`` (nearest first; −1: an empty slot) and
``neighbour_vectors[b, i, s]`` the vector from agent i to it (0 in empty slots) — what ``SwarmEnv`` writes under
``("agents", "neighbours")`` and ``("agents", "neighbour_vectors")`` each step, the task's k slots. Inside the
program every agent sends ``rounds`` messages of ``message_dim`` float32 to the agents that list it, i.e. a device
runs the same program on its own row and needs its neighbours' messages of the previous round; ``policy.json``
says ``rounds``, ``message_dim`` and ``message_bytes_per_agent_step``. An agent whose inputs are not finite, and
every agent that hears it (within ``rounds`` hops), gets :data:`INVALID_ACTION`; the others act as if its
observation were zeros. ``policy_weights.pt`` then holds the network's state dict (``net.*``).

With ``model.memory`` > 0 (a learned ``rep``) the step also takes each agent's carried state ``memory [B, N, S]``
float32 and returns ``(actions, memory')``: a deployment keeps ``memory'`` per device and passes it in at the next
step (zeros at the start and for a device that joins), as ``SwarmEnv`` does; ``policy.json`` says ``memory`` (S).

Example::

    from scarlib.runs.export import export_policy
    path = export_policy(trainer.algorithm, trainer.n_agents, trainer.run_dir)   # run_dir/policy.pt2

    import torch                                  # elsewhere: torch only
    program = torch.export.load("policy.pt2")
    actions = program.module()(torch.randn(4, 50, 10))   # [4, 50] int64

    policy = load_policy("policy.pt2")                    # the same, refusing bad input with a clear error
    policy(torch.full((4, 50, 10), float("nan")))         # ValueError: ... not finite ...
    policy(torch.randn(50, 10))                           # ValueError: ... [B, N, obs_size] = [B, N, 10] ...
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "GreedyCommPolicy",
    "GreedyPolicy",
    "LoadedPolicy",
    "check_graph",
    "check_observation",
    "export_policy",
    "load_policy",
    "policy_network",
    "INVALID_ACTION",
    "POLICY_FILE",
    "WEIGHTS_FILE",
    "METADATA_FILE",
]

POLICY_FILE = "policy.pt2"
WEIGHTS_FILE = "policy_weights.pt"
METADATA_FILE = "policy.json"
FORMAT_VERSION = 1
#: The action of an agent whose observation is not finite (NaN or inf): never a valid action index.
INVALID_ACTION = -1

#: Neighbour slots K of the example graph of a policy that communicates (the program's K is dynamic).
EXAMPLE_SLOTS = 5
#: Activation names of ``model.activation`` and the plain-torch function each stands for.
ACTIVATION_FUNCTIONS = {name: getattr(F, name) for name in ("relu", "tanh", "elu", "gelu", "silu", "leaky_relu")}
#: How the greedy action is read from the network's output.
GREEDY_HEADS = ("argmax", "categorical_mode", "dueling_argmax")


def _greedy(out: torch.Tensor, head: str) -> torch.Tensor:
    if head == "dueling_argmax":  # the DuelingHead's own aggregation, then the argmax
        from scarlib.algorithms.layers import dueling_q_values

        return torch.argmax(dueling_q_values(out), dim=-1)
    if head == "categorical_mode":  # torch's Categorical(logits=out).mode, op for op (the same ties)
        return F.softmax(out - out.logsumexp(-1, keepdim=True), dim=-1).argmax(dim=-1)
    return torch.argmax(out, dim=-1)  # torchrl QValueModule, categorical action space


class GreedyPolicy(nn.Module):
    """A plain-torch greedy policy: observation ``[B, N, obs_size]`` → action indices ``[B, N]`` (int64).

    An agent whose observation is not finite gets :data:`INVALID_ACTION` (``-1``).

    ``weights`` / ``biases``: one tensor per linear layer, ``[out, in]`` / ``[out]`` for one shared network
    (runs at any ``N``) or ``[N, out, in]`` / ``[N, out]`` for one network per agent (runs at that ``N`` only).
    Between layers the named activation (``model.activation``); after the last one the greedy head.

    Example::

        policy = GreedyPolicy([torch.randn(64, 10), torch.randn(8, 64)], [torch.zeros(64), torch.zeros(8)])
        policy(torch.randn(2, 50, 10)).shape        # torch.Size([2, 50])
    """

    def __init__(
        self,
        weights: Sequence[torch.Tensor],
        biases: Sequence[torch.Tensor],
        activation: str = "relu",
        greedy: str = "argmax",
    ) -> None:
        super().__init__()
        if activation not in ACTIVATION_FUNCTIONS:
            raise ValueError(f"activation={activation!r} is not valid; allowed values: {sorted(ACTIVATION_FUNCTIONS)}")
        if greedy not in GREEDY_HEADS:
            raise ValueError(f"greedy={greedy!r} is not valid; allowed values: {list(GREEDY_HEADS)}")
        if len(weights) != len(biases) or not weights:
            raise ValueError("one bias per weight, at least one layer")
        self.activation = activation
        self.greedy = greedy
        self.shared = weights[0].dim() == 2
        self.layers = nn.ModuleList()
        for w, b in zip(weights, biases, strict=True):
            layer = nn.Module()
            layer.weight = nn.Parameter(w.detach().clone(), requires_grad=False)
            layer.bias = nn.Parameter(b.detach().clone(), requires_grad=False)
            self.layers.append(layer)

    @property
    def n_agents(self) -> int | None:
        """The fixed number of agents of per-agent parameters (``None``: shared, any ``N``)."""
        return None if self.shared else int(cast(torch.Tensor, self.layers[0].weight).shape[0])

    def q_values(self, observation: torch.Tensor) -> torch.Tensor:
        """The network's output ``[B, N, n_actions]`` (Q-values or logits; dueling: advantages, then the value)."""
        act = ACTIVATION_FUNCTIONS[self.activation]
        x = observation
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            weight, bias = cast(torch.Tensor, layer.weight), cast(torch.Tensor, layer.bias)  # set in __init__
            if self.shared:
                x = F.linear(x, weight, bias)
            else:
                # One network per agent, with the ops (and layouts) that torch.vmap runs for TorchRL's
                # MultiAgentMLP: a batched product over agents, then the bias (vmap itself does not export).
                n, out = bias.shape
                h = torch.bmm(x.permute(1, 0, 2), weight.transpose(1, 2))
                x = (bias.view(n, 1, out) + h).permute(1, 0, 2)
            if i < last:
                x = act(x)
        return x

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        actions = _greedy(self.q_values(observation), self.greedy)
        finite = torch.isfinite(observation).all(dim=-1)  # a NaN or inf never turns into some valid action
        return actions.masked_fill(~finite, INVALID_ACTION)


def check_observation(observation: Any, obs_size: int, n_agents: int | None = None) -> torch.Tensor:
    """``observation`` if it meets the exported program's input contract, else ``ValueError`` naming it.

    The contract: a float32 tensor ``[B, N, obs_size]`` (``N == n_agents`` when given: per-agent parameters),
    every value finite. Uses torch only.
    """
    shape = f"[B, N, obs_size] = [B, {n_agents if n_agents is not None else 'N'}, {obs_size}] float32"
    if not isinstance(observation, torch.Tensor):
        raise TypeError(f"observation must be a torch.Tensor {shape}, got {type(observation).__name__}")
    if observation.dim() != 3 or observation.shape[-1] != obs_size or observation.shape[0] < 1:
        raise ValueError(f"observation must be {shape}, got shape {list(observation.shape)}")
    if n_agents is not None and observation.shape[1] != n_agents:
        raise ValueError(f"observation must be {shape} (per-agent parameters), got shape {list(observation.shape)}")
    if observation.dtype != torch.float32:
        raise ValueError(f"observation must be {shape}, got dtype {observation.dtype}")
    bad = ~torch.isfinite(observation)
    if bool(bad.any()):
        where = [tuple(i) for i in torch.nonzero(bad.any(dim=-1))[:5].tolist()]
        raise ValueError(
            f"observation is not finite: {int(bad.sum())} NaN/inf value(s), at (env, agent) {where}"
            f"{' ...' if int(bad.any(dim=-1).sum()) > 5 else ''}; the policy is defined for finite observations only"
        )
    return observation


class GreedyCommPolicy(nn.Module):
    """The plain-torch greedy policy of ``model=comm``: one step of the whole swarm, messages exchanged inside.

    ``forward(observation [B, N, obs_size], neighbours long [B, N, K], neighbour_vectors [B, N, K, 2])`` →
    action indices ``[B, N]`` int64 (the exchange contract is in the module docstring). ``net`` is a
    :class:`~scarlib.algorithms.comm.CommNet`; it is copied (to the CPU, frozen).

    Example::

        policy = GreedyCommPolicy(CommNet(10, 9, [64], message_dim=16), greedy="argmax")
        policy(torch.randn(2, 50, 10), neighbours, vectors).shape     # torch.Size([2, 50])
    """

    def __init__(self, net: nn.Module, greedy: str = "argmax") -> None:
        super().__init__()
        if greedy not in GREEDY_HEADS:
            raise ValueError(f"greedy={greedy!r} is not valid; allowed values: {list(GREEDY_HEADS)}")
        self.net = copy.deepcopy(net).cpu().eval().requires_grad_(False)
        self.greedy = greedy

    @property
    def n_agents(self) -> int | None:
        """The fixed number of agents of per-agent parameters (``None``: shared, any ``N``)."""
        n = getattr(self.net, "n_agents", None)
        return None if n is None else int(n)

    @property
    def memory_size(self) -> int:
        """Floats of carried state per agent (``model.memory``; 0: the step takes and returns none)."""
        return int(cast(Any, self.net).memory_size)

    def forward(
        self,
        observation: torch.Tensor,
        neighbours: torch.Tensor,
        neighbour_vectors: torch.Tensor,
        memory: torch.Tensor | None = None,
    ):
        from scarlib.algorithms.comm import exchange

        net = cast(Any, self.net)
        finite = torch.isfinite(observation).all(dim=-1)
        if bool(net.relative):
            finite = finite & torch.isfinite(neighbour_vectors).all(dim=-1).all(dim=-1)
        vectors = torch.where(torch.isfinite(neighbour_vectors), neighbour_vectors, 0.0)
        inputs = [torch.where(finite.unsqueeze(-1), observation, torch.zeros_like(observation)), neighbours, vectors]
        if self.memory_size:
            if memory is None:
                raise ValueError(f"this policy carries memory [B, N, {self.memory_size}]: pass it (zeros at the start)")
            finite = finite & torch.isfinite(memory).all(dim=-1)
            inputs.append(torch.where(torch.isfinite(memory), memory, 0.0))
        bad = ~finite
        for _ in range(int(net.rounds)):  # a non-finite input reaches its hearers, round by round
            heard = exchange(bad.unsqueeze(-1).to(observation.dtype), neighbours).values.squeeze(-1) > 0
            bad = bad | heard.any(dim=-1)
        out = self.net(*inputs)
        if self.memory_size:
            actions, state = _greedy(out[0], self.greedy), out[1]
            return actions.masked_fill(bad, INVALID_ACTION), state
        return _greedy(out, self.greedy).masked_fill(bad, INVALID_ACTION)


def check_graph(neighbours: Any, neighbour_vectors: Any, observation: torch.Tensor) -> None:
    """``ValueError`` naming the contract unless ``neighbours`` is int64 ``[B, N, K]`` with values in ``-1..N-1``
    and ``neighbour_vectors`` finite float32 ``[B, N, K, 2]`` (``B, N`` of ``observation``). Uses torch only."""
    b, n = observation.shape[:2]
    if not isinstance(neighbours, torch.Tensor) or not isinstance(neighbour_vectors, torch.Tensor):
        raise TypeError("neighbours and neighbour_vectors must be torch.Tensors (a policy that communicates)")
    if neighbours.dim() != 3 or tuple(neighbours.shape[:2]) != (b, n) or neighbours.dtype != torch.int64:
        raise ValueError(
            f"neighbours must be [B, N, K] = [{b}, {n}, K] int64, got shape {list(neighbours.shape)} {neighbours.dtype}"
        )
    if neighbours.numel() and (int(neighbours.min()) < -1 or int(neighbours.max()) >= n):
        raise ValueError(f"neighbours must hold agent indices 0..{n - 1} of the same swarm, or -1 for an empty slot")
    k = neighbours.shape[2]
    shape = [b, n, k, 2]
    if list(neighbour_vectors.shape) != shape or neighbour_vectors.dtype != torch.float32:
        raise ValueError(
            f"neighbour_vectors must be {shape} float32, got shape {list(neighbour_vectors.shape)} "
            f"{neighbour_vectors.dtype}"
        )
    if not bool(torch.isfinite(neighbour_vectors).all()):
        raise ValueError("neighbour_vectors is not finite; the policy is defined for finite inputs only")


class LoadedPolicy:
    """An exported program and its ``policy.json``; calling it checks the input (:func:`check_observation`)."""

    def __init__(self, program: torch.export.ExportedProgram, meta: dict[str, Any]) -> None:
        self.program, self.meta = program, meta
        self.obs_size = int(meta["obs_size"])
        self.n_agents = None if meta.get("share_params", True) else int(meta["n_agents"])
        self._module = program.module()

    @property
    def communicates(self) -> bool:
        """Whether the program also takes the neighbour graph (``model=comm``)."""
        return "neighbours" in self.meta.get("inputs", ["observation"])

    def __call__(
        self,
        observation: torch.Tensor,
        neighbours: torch.Tensor | None = None,
        neighbour_vectors: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> Any:
        """Action indices ``[B, N]`` int64 of a finite float32 ``observation [B, N, obs_size]`` (and, for a policy
        that communicates, its ``neighbours`` and ``neighbour_vectors``: :func:`check_graph`; for one that carries
        memory, also ``memory [B, N, S]``, and then ``(actions, memory')``)."""
        observation = check_observation(observation, self.obs_size, self.n_agents)
        if not self.communicates:
            return self._module(observation)
        check_graph(neighbours, neighbour_vectors, observation)
        size = int(self.meta.get("memory", 0))
        if not size:
            return self._module(observation, neighbours, neighbour_vectors)
        shape = [*observation.shape[:2], size]
        if not isinstance(memory, torch.Tensor) or list(memory.shape) != shape or memory.dtype != torch.float32:
            got = list(memory.shape) if isinstance(memory, torch.Tensor) else type(memory).__name__
            raise ValueError(f"memory must be {shape} float32 (zeros at the start), got {got}")
        if not bool(torch.isfinite(memory).all()):
            raise ValueError("memory is not finite; pass back the memory the previous step returned")
        return self._module(observation, neighbours, neighbour_vectors, memory)


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load ``policy.pt2`` (a file, or the run directory holding it) as a :class:`LoadedPolicy` (torch only)."""
    path = Path(path)
    target = path / POLICY_FILE if path.is_dir() else path
    extra = {METADATA_FILE: ""}
    program = torch.export.load(target, extra_files=extra)
    return LoadedPolicy(program, json.loads(extra[METADATA_FILE]))


def _multi_agent_mlp(policy: nn.Module):
    from torchrl.modules import MultiAgentMLP

    nets = [m for m in policy.modules() if isinstance(m, MultiAgentMLP)]
    if len(nets) != 1:
        raise TypeError(f"expected exactly one MultiAgentMLP in the policy, found {len(nets)}")
    net = nets[0]
    if net.centralized:
        raise TypeError("a centralized MultiAgentMLP (each agent sees all observations) is not a greedy policy")
    return net


def _greedy_head(policy: nn.Module) -> str:
    from tensordict.nn import ProbabilisticTensorDictModule

    from scarlib.algorithms.layers import DuelingHead

    if any(isinstance(m, DuelingHead) for m in policy.modules()):
        return "dueling_argmax"
    stochastic = [m for m in policy.modules() if isinstance(m, ProbabilisticTensorDictModule)]
    if not stochastic:
        return "argmax"
    dist = stochastic[0].distribution_class
    if not issubclass(dist, torch.distributions.Categorical):
        raise TypeError(
            f"cannot export the greedy action of a {dist.__module__}.{dist.__qualname__} actor "
            "(only torch.distributions.Categorical and its subclasses)"
        )
    return "categorical_mode"


def policy_network(algorithm: Any, n_agents: int) -> tuple[GreedyPolicy | GreedyCommPolicy, dict[str, Any]]:
    """The plain-torch :class:`GreedyPolicy` (:class:`GreedyCommPolicy` for ``model=comm``) equal to
    ``algorithm.policy_for(n_agents)`` and its metadata.

    The weights are copied to the CPU.
    """
    policy = algorithm.policy_for(n_agents)
    comm = _comm_net(policy)
    if comm is not None:
        return _comm_policy_network(algorithm, policy, comm, n_agents)
    net = _multi_agent_mlp(policy)
    params = net.params
    layers = [params.get(k) for k in sorted(params.keys(), key=int)]  # "0", "2", ...: the Linear layers
    weights = [layer.get("weight").detach().cpu() for layer in layers]
    biases = [layer.get("bias").detach().cpu() for layer in layers]
    model = dict(getattr(algorithm, "model", {}) or {})
    mode = dict(getattr(algorithm, "mode", {}) or {})
    head = _greedy_head(policy)
    module = GreedyPolicy(weights, biases, activation=str(model.get("activation", "relu")), greedy=head).eval()
    meta = {
        "format": FORMAT_VERSION,
        "obs_size": int(weights[0].shape[-1]),
        "n_actions": int(weights[-1].shape[-2]) - (head == "dueling_argmax"),  # dueling: + the value output
        "hidden": [int(w.shape[-2]) for w in weights[:-1]],
        "activation": module.activation,
        "greedy": head,
        "mode": str(mode.get("name", "ctde" if module.shared else "dtde")),
        "share_params": module.shared,
        "n_agents": int(n_agents),
        "input": "observation [B, N, obs_size] float32",
        "output": f"action indices [B, N] int64 ({INVALID_ACTION} for an agent whose observation is not finite)",
        "weights": "layers.<i>.weight [out, in] ([N, out, in] per agent), layers.<i>.bias [out] ([N, out])",
    }
    return module, meta


def _comm_net(policy: nn.Module) -> nn.Module | None:
    from scarlib.algorithms.comm import CommNet

    nets = [m for m in policy.modules() if isinstance(m, CommNet)]
    return nets[0] if len(nets) == 1 else None


def _comm_policy_network(
    algorithm: Any, policy: nn.Module, net: nn.Module, n_agents: int
) -> tuple[GreedyCommPolicy, dict[str, Any]]:
    head = _greedy_head(policy)
    module = GreedyCommPolicy(net, greedy=head)
    model = dict(getattr(algorithm, "model", {}) or {})
    mode = dict(getattr(algorithm, "mode", {}) or {})
    comm = cast(Any, module.net)
    n_out = int(comm.head.weight.shape[-2])
    meta = {
        "format": FORMAT_VERSION,
        "model": "comm",
        "obs_size": int(comm.encoder[0].weight.shape[-1]) - int(comm.rep_size),  # the encoder reads both
        "n_actions": n_out - (head == "dueling_argmax"),
        "hidden": [int(layer.weight.shape[-2]) for layer in comm.encoder],
        "activation": str(model.get("activation", "relu")),
        "message_dim": comm.message_dim,
        "rounds": comm.rounds,
        "aggregate": comm.how,
        "relative": bool(comm.relative),
        "memory": module.memory_size,
        "gradients": int(comm.gradients),
        "gradient_rounds": int(comm.gradient_rounds),
        "gradient_temperature": comm.temperature,
        "predict": int(comm.predict),  # the width of a training-only head (model.predict): weights, no action
        "message_bytes_per_agent_step": comm.message_bytes_per_agent_step,
        "greedy": head,
        "mode": str(mode.get("name", "ctde" if module.n_agents is None else "dtde")),
        "share_params": module.n_agents is None,
        "n_agents": int(n_agents),
        "inputs": ["observation", "neighbours", "neighbour_vectors", *(["memory"] if module.memory_size else [])],
        "input": "observation [B, N, obs_size] float32, neighbours [B, N, K] int64 (-1: empty slot), "
        "neighbour_vectors [B, N, K, 2] float32",
        "output": f"action indices [B, N] int64 ({INVALID_ACTION} for an agent whose inputs, or whose neighbours' "
        "within rounds hops, are not finite)",
        "weights": "net.*: the state dict of scarlib.algorithms.comm.CommNet",
    }
    return module, meta


def _example_graph(b: int, n: int, k: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random neighbour slots (some empty) and vectors: export examples and probes of a policy that communicates."""
    idx = torch.randint(0, n, (b, n, k), generator=gen)
    idx = torch.where(torch.rand(b, n, k, generator=gen) < 0.2, torch.full_like(idx, -1), idx)
    vectors = torch.randn(b, n, k, 2, generator=gen) * (idx >= 0).unsqueeze(-1)
    return idx, vectors


def _policy_device(policy: nn.Module) -> torch.device:
    return next((p.device for p in policy.parameters()), torch.device("cpu"))


def _reference_actions(
    algorithm: Any, n_agents: int, obs: torch.Tensor, graph: Sequence[torch.Tensor] = ()
) -> torch.Tensor:
    """``algorithm.policy_for(n_agents)``'s greedy actions on ``obs`` (and ``graph``: the neighbours and their
    vectors, for a policy that communicates), on the policy's device (returned on the CPU)."""
    from tensordict import TensorDict
    from torchrl.envs import ExplorationType, set_exploration_type

    policy = algorithm.policy_for(n_agents)
    b, n, _ = obs.shape
    device = _policy_device(policy)
    agents = {"observation": obs.to(device)}
    names = ("neighbours", "neighbour_vectors", "memory")
    agents.update({k: v.to(device) for k, v in zip(names, graph, strict=False)})
    td = TensorDict({"agents": TensorDict(agents, batch_size=[b, n])}, batch_size=[b])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td).get(("agents", "action")).cpu()


def _export(module: GreedyPolicy | GreedyCommPolicy, example: Sequence[torch.Tensor]) -> torch.export.ExportedProgram:
    batch = torch.export.Dim("batch", min=1)
    dims: dict[int, Any] = {0: batch}
    if module.n_agents is None:
        dims[1] = torch.export.Dim("n_agents", min=1)
    shapes: dict[str, Any] = {"observation": dims}
    if isinstance(module, GreedyCommPolicy):
        slots = {**dims, 2: torch.export.Dim("slots", min=1)}
        shapes.update(neighbours=slots, neighbour_vectors=slots)
        if module.memory_size:
            shapes["memory"] = dims
    with torch.no_grad():
        return torch.export.export(module, tuple(example), dynamic_shapes=shapes, strict=False)


def _replace(tmp: Path, dst: Path) -> None:
    with tmp.open("rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, dst)


def export_policy(algorithm: Any, n_agents: int, path: str | Path) -> Path:
    """Write ``policy.pt2``, ``policy_weights.pt`` and ``policy.json``; return the path of ``policy.pt2``.

    ``path`` is a directory (the run directory) or the ``.pt2`` file to write (the other two go beside it).
    The program and the weights are on the CPU. Before anything is written, the plain module is checked to choose
    exactly the actions of ``algorithm.policy_for(n_agents)`` on random observations (on the policy's device), and
    the program exactly the plain module's (on the CPU); a mismatch raises ``RuntimeError``.
    Each file is written to a temporary name and renamed, so a failure leaves no half-written file.
    """
    path = Path(path)
    target = path if path.suffix == ".pt2" else path / POLICY_FILE
    directory = target.parent
    module, meta = policy_network(algorithm, n_agents)
    gen = torch.Generator().manual_seed(0)
    communicates = isinstance(module, GreedyCommPolicy)
    memory = int(meta.get("memory", 0))

    def inputs(b: int, scale: float) -> list[torch.Tensor]:
        out = [torch.randn(b, n_agents, meta["obs_size"], generator=gen) * scale]
        if communicates:
            out += _example_graph(b, n_agents, EXAMPLE_SLOTS, gen)
        if memory:
            out.append(torch.rand(b, n_agents, memory, generator=gen) * 2 - 1)
        return out

    def as_tuple(out: Any) -> tuple[torch.Tensor, ...]:  # the actions (and, with memory, the updated state)
        return out if isinstance(out, tuple) else (out,)

    program = _export(module, inputs(2, 1.0))
    probe = inputs(3, 3.0)
    device = _policy_device(algorithm.policy_for(n_agents))
    expected = _reference_actions(algorithm, n_agents, probe[0], probe[1:])
    with torch.no_grad():  # the plain module on the policy's own device, the program (CPU) against it on the CPU
        same_device = as_tuple(copy.deepcopy(module).to(device)(*(p.to(device) for p in probe)))[0].cpu()
        got_module, got_program = as_tuple(module(*probe)), as_tuple(program.module()(*probe))
    same = all(torch.equal(a, b) for a, b in zip(got_program, got_module, strict=True))
    if not (torch.equal(same_device, expected) and same):
        raise RuntimeError("the exported policy does not reproduce the algorithm's greedy actions; nothing written")

    directory.mkdir(parents=True, exist_ok=True)
    meta_text = json.dumps(meta, indent=2) + "\n"
    weights = {k: v.detach().clone() for k, v in module.state_dict().items()}
    outputs = [
        (directory / WEIGHTS_FILE, lambda p: torch.save(weights, p)),
        (directory / METADATA_FILE, lambda p: p.write_text(meta_text)),
        (target, lambda p: torch.export.save(program, p, extra_files={METADATA_FILE: meta_text})),
    ]
    for dst, write in outputs:
        tmp = dst.with_name(f".{dst.stem}.tmp{dst.suffix}")
        try:
            write(tmp)
            _replace(tmp, dst)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return target
