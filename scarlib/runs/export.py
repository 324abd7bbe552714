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
    "GreedyPolicy",
    "LoadedPolicy",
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


class LoadedPolicy:
    """An exported program and its ``policy.json``; calling it checks the input (:func:`check_observation`)."""

    def __init__(self, program: torch.export.ExportedProgram, meta: dict[str, Any]) -> None:
        self.program, self.meta = program, meta
        self.obs_size = int(meta["obs_size"])
        self.n_agents = None if meta.get("share_params", True) else int(meta["n_agents"])
        self._module = program.module()

    def __call__(self, observation: torch.Tensor) -> torch.Tensor:
        """Action indices ``[B, N]`` int64 of a finite float32 ``observation [B, N, obs_size]``."""
        return self._module(check_observation(observation, self.obs_size, self.n_agents))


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


def policy_network(algorithm: Any, n_agents: int) -> tuple[GreedyPolicy, dict[str, Any]]:
    """The plain-torch :class:`GreedyPolicy` equal to ``algorithm.policy_for(n_agents)`` and its metadata.

    The weights are copied to the CPU.
    """
    policy = algorithm.policy_for(n_agents)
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


def _policy_device(policy: nn.Module) -> torch.device:
    return next((p.device for p in policy.parameters()), torch.device("cpu"))


def _reference_actions(algorithm: Any, n_agents: int, obs: torch.Tensor) -> torch.Tensor:
    """``algorithm.policy_for(n_agents)``'s greedy actions on ``obs``, on the policy's device (returned on the CPU)."""
    from tensordict import TensorDict
    from torchrl.envs import ExplorationType, set_exploration_type

    policy = algorithm.policy_for(n_agents)
    b, n, _ = obs.shape
    td = TensorDict(
        {"agents": TensorDict({"observation": obs.to(_policy_device(policy))}, batch_size=[b, n])}, batch_size=[b]
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td).get(("agents", "action")).cpu()


def _export(module: GreedyPolicy, example: torch.Tensor) -> torch.export.ExportedProgram:
    batch = torch.export.Dim("batch", min=1)
    dims: dict[int, Any] = {0: batch}
    if module.shared:
        dims[1] = torch.export.Dim("n_agents", min=1)
    with torch.no_grad():
        return torch.export.export(module, (example,), dynamic_shapes={"observation": dims}, strict=False)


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
    example = torch.randn(2, n_agents, meta["obs_size"], generator=gen)
    program = _export(module, example)
    probe = torch.randn(3, n_agents, meta["obs_size"], generator=gen) * 3.0
    device = _policy_device(algorithm.policy_for(n_agents))
    expected = _reference_actions(algorithm, n_agents, probe)
    with torch.no_grad():  # the plain module on the policy's own device, the program (CPU) against it on the CPU
        same_device = copy.deepcopy(module).to(device)(probe.to(device)).cpu()
        got_module, got_program = module(probe), program.module()(probe)
    if not (torch.equal(same_device, expected) and torch.equal(got_program, got_module)):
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
