"""The one interface through which the runtime drives every algorithm.

The runtime never looks at an algorithm's name: it builds the algorithm with ``hydra.utils.instantiate``
and then only calls the methods below, once per training iteration::

    batch = next(collector)                 # collected with algorithm.collection_policy
    algorithm.process(batch)                # store (replay buffer) or prepare (on-policy)
    losses = algorithm.update()             # optimizer steps with a TorchRL loss
    algorithm.end_iteration()               # exploration schedule, target networks, ...
"""

from __future__ import annotations

import dataclasses
import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import ReplayBuffer, TensorSpec
from torchrl.modules import MultiAgentMLP

from scarlib.algorithms.comm import CommNet, input_keys, message_bytes, output_keys
from scarlib.stopping import stop_point

AGENTS = "agents"
OBS = (AGENTS, "observation")
ACTION = (AGENTS, "action")
#: The env's open-population mask (bool ``[..., N, 1]``, scarlib.envs.swarm_env.ALIVE): present only when agents can
#: die; with asynchronous clocks DECIDES says the action was the agent's own (scarlib.envs.swarm_env.DECIDES).
ALIVE = (AGENTS, "alive")
DECIDES = (AGENTS, "decides")
#: bool ``[..., N, 1]``: the per-agent transitions a loss learns from (DQN/VDN: its ``loss_mask_key``).
LEARN = (AGENTS, "learn")

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,
}
#: ``algorithm.optimizer``'s values.
OPTIMIZERS: dict[str, Callable[..., torch.optim.Optimizer]] = {
    "adam": torch.optim.Adam,
    "rmsprop": torch.optim.RMSprop,
    "sgd": torch.optim.SGD,
}


@dataclass(frozen=True)
class EnvInfo:
    """What an algorithm needs to know about the environment it learns in."""

    n_agents: int
    obs_size: int
    n_actions: int
    action_spec: TensorSpec  # the per-agent action spec, shape [N] (unbatched over envs)
    reward_components: tuple[str, ...] = ()  # the task's named reward terms (under ("agents", "info"))
    open_population: bool = False  # the env reports ALIVE (agents die and join)
    #: the width of each privileged field the env writes (under ("agents", "privileged"); :func:`prediction_loss`)
    privileged: Mapping[str, int] = field(default_factory=dict)

    @classmethod
    def from_env(cls, env) -> EnvInfo:
        spec = env.full_action_spec[ACTION]
        return cls(
            env.n_agents,
            env.obs_size,
            env.task.n_actions,
            spec[0].clone(),
            tuple(env.task.reward_components),
            bool(getattr(env, "open_population", False)),
            dict(getattr(env, "privileged", {})),
        )

    def with_agents(self, n_agents: int) -> EnvInfo:
        return dataclasses.replace(self, n_agents=n_agents, action_spec=self.action_spec[:1].expand(n_agents).clone())


def choose(key: str, value: str, allowed: Mapping[str, Any] | Sequence[str]) -> Any:
    """Look ``value`` up in ``allowed`` or fail naming the key and the allowed values."""
    if value not in allowed:
        raise ValueError(f"{key}={value!r} is not valid; allowed values: {sorted(allowed)}")
    return allowed[value] if isinstance(allowed, Mapping) else value


def make_mlp(
    env: EnvInfo,
    n_outputs: int,
    model: Mapping[str, Any],
    share_params: bool,
    centralized: bool = False,
) -> MultiAgentMLP:
    """A MultiAgentMLP: ``share_params`` is the CTDE (one shared net) vs DTDE (one net per agent) switch."""
    return MultiAgentMLP(
        n_agent_inputs=env.obs_size,
        n_agent_outputs=n_outputs,
        n_agents=env.n_agents,
        centralized=centralized,
        share_params=share_params,
        depth=len(model["hidden"]),
        num_cells=list(model["hidden"]),
        activation_class=choose("model.activation", model["activation"], ACTIVATIONS),
    )


#: ``model.name``'s values: a per-agent MLP (``model=mlp``, the default) or learned communication (``model=comm``).
MODELS = ("mlp", "comm")


def model_name(model: Mapping[str, Any]) -> str:
    """``model.name`` (``mlp`` when the model config has none, as ``conf/model/mlp.yaml``)."""
    return choose("model.name", str(model.get("name", "mlp")), MODELS)


def graph_keys(model: Mapping[str, Any]) -> list[NestedKey]:
    """The keys (under ``agents``) that ``model``'s network reads besides the observation (the neighbour graph,
    and the carried state of ``model.memory``), so that what an algorithm stores for learning keeps them: none
    for ``mlp``.

    Example::

        graph_keys({"name": "comm", "relative": True})  # [("agents", "neighbours"), ("agents", "neighbour_vectors")]
    """
    if model_name(model) != "comm":
        return []
    return list(input_keys(bool(model["relative"]), memory_size(model))[1:])


def written_keys(model: Mapping[str, Any]) -> list[NestedKey]:
    """The keys ``model``'s policy network writes after its output: the memory update (``model.memory`` > 0)."""
    return list(output_keys(memory_size(model))) if model_name(model) == "comm" else []


#: ``model=comm`` keys added after the first runs were saved: ``CommNet``'s own defaults stand in where a saved
#: config lacks one (a run's ``.hydra/config.yaml`` from before the key existed).
COMM_OPTIONAL = ("memory", "gradients", "gradient_rounds", "gradient_temperature")


def prediction_keys(model: Mapping[str, Any]) -> list[NestedKey]:
    """The privileged fields ``model.predict`` names, as keys of a frame (``("agents", "privileged", name)``)."""
    return [(AGENTS, "privileged", str(name)) for name in model.get("predict", ())]


def check_prediction(model: Mapping[str, Any], env: EnvInfo) -> int:
    """The width of what ``model.predict`` asks the network to predict (0: nothing); refuses names the task
    does not provide."""
    names = [str(name) for name in model.get("predict", ())]
    unknown = [name for name in names if name not in env.privileged]
    if unknown or len(set(names)) < len(names):
        raise ValueError(
            f"model.predict={names}: {unknown or 'a repeated name'} is not valid; allowed values (the task's "
            f"privileged fields, each once): {list(env.privileged)}"
        )
    return sum(int(env.privileged[name]) for name in names)


def prediction_loss(
    module: nn.Module, frames: TensorDictBase, model: Mapping[str, Any], mask_key: NestedKey = LEARN
) -> torch.Tensor | None:
    """``model.predict_weight`` × the mean squared error of what ``module``'s communicating network predicted in
    its last forward with gradients (:attr:`~scarlib.algorithms.comm.CommNet.prediction`) against the privileged
    fields of ``frames`` (an auxiliary loss of centralised training: the task's knowledge trains what the agents
    tell each other; no policy reads it). Agents that do not learn in a frame (``mask_key``, bool ``[..., N, 1]``;
    absent: all learn) leave the mean.
    ``None`` when nothing is predicted.

    Example::

        loss = dqn_loss(frames)["loss"]
        extra = prediction_loss(value_net, frames, model)      # after the forward of dqn_loss
    """
    keys = prediction_keys(model)
    if not keys:
        return None
    nets = [m for m in module.modules() if isinstance(m, CommNet) and m.predict]
    predicted = [m.prediction for m in nets if m.prediction is not None]
    if len(predicted) != 1:
        raise RuntimeError(f"model.predict: expected one prediction from the last forward, found {len(predicted)}")
    target = torch.cat([frames.get(key) for key in keys], dim=-1)
    error = (predicted[0] - target.to(predicted[0].dtype)).pow(2).mean(-1)  # [..., N]
    for net in nets:
        net.prediction = None  # read once: a later forward without gradients must not leave this one behind
    learn = frames.get(mask_key, None)
    if learn is not None:
        keep = learn[..., 0].to(error.dtype)
        return float(model["predict_weight"]) * (error * keep).sum() / keep.sum().clamp_min(1.0)
    return float(model["predict_weight"]) * error.mean()


def memory_size(model: Mapping[str, Any]) -> int:
    """The floats of learned state per agent the env carries for the policy: ``model.memory`` + ``model.gradients``
    (the gated rep, then the learned gradients; 0 for ``mlp``)."""
    if model_name(model) != "comm":
        return 0
    return int(model.get("memory", 0)) + int(model.get("gradients", 0))


def message_budget(model: Mapping[str, Any]) -> dict[str, float]:
    """The metric columns of ``model``'s message budget: ``message_bytes_per_agent_step`` for ``comm`` (bytes
    each agent sends its neighbours per env step, :func:`~scarlib.algorithms.comm.message_bytes`), none for
    ``mlp``."""
    if model_name(model) != "comm":
        return {}
    relaxations = model.get("gradient_rounds")
    sent = message_bytes(
        int(model["rounds"]),
        int(model["message_dim"]),
        int(model.get("gradients", 0)),
        None if relaxations is None else int(relaxations),
    )
    return {"message_bytes_per_agent_step": float(sent)}


def make_network(
    env: EnvInfo,
    n_outputs: int,
    model: Mapping[str, Any],
    share_params: bool,
    centralized: bool = False,
    emits_memory: bool = True,
) -> tuple[nn.Module, list[NestedKey]]:
    """The network ``model`` names and the tensordict keys its ``forward`` reads, in order.

    ``mlp``: :func:`make_mlp`, reading the observation; ``comm``: a :class:`~scarlib.algorithms.comm.CommNet`
    (shared, or one parameter set per agent), reading the observation and the neighbour graph (with
    ``model.memory``, also the carried state, and writing its update unless ``emits_memory`` is off). A ``centralized``
    network (MAPPO's critic) is always an MLP over all agents' observations.

    Example::

        net, in_keys = make_network(env, env.n_actions, {"name": "comm", ...}, share_params=True)
        TensorDictModule(net, in_keys=in_keys, out_keys=[("agents", "action_value")])
    """
    if model_name(model) == "mlp" or centralized:
        return make_mlp(env, n_outputs, model, share_params, centralized=centralized), [OBS]
    predict = check_prediction(model, env) if emits_memory else 0  # a critic (emits_memory off) predicts nothing
    net = CommNet(
        obs_size=env.obs_size,
        n_outputs=n_outputs,
        hidden=list(model["hidden"]),
        message_dim=int(model["message_dim"]),
        rounds=int(model["rounds"]),
        aggregate=str(model["aggregate"]),
        relative=bool(model["relative"]),
        activation=choose("model.activation", model["activation"], ACTIVATIONS),
        n_agents=None if share_params else env.n_agents,
        emits_memory=emits_memory,
        predict=predict,
        **{key: model[key] for key in COMM_OPTIONAL if key in model},  # a run saved before a key: its default
    )
    return net, [OBS, *graph_keys(model)]


class Algorithm(ABC):
    """Base class of every learning algorithm.

    Subclasses build TorchRL modules and losses in ``__init__`` and declare the metrics they report.

    Example::

        algo = instantiate(cfg.algorithm, env=EnvInfo.from_env(env), mode=cfg.mode, model=cfg.model)
        collector = Collector(env, algo.collection_policy, frames_per_batch=800, total_frames=8000)
    """

    #: Modes the algorithm supports; the runtime refuses others before any work starts.
    supported_modes: tuple[str, ...] = ("ctde", "dtde", "federated")
    #: Column names of :meth:`update`'s result (losses) and of :meth:`diagnostics`' result.
    loss_keys: tuple[str, ...] = ()
    diagnostic_keys: tuple[str, ...] = ()
    #: The optimizer step over the learnable parameters (built by each subclass's ``__init__``).
    gradient_step: GradientStep

    def __init__(
        self,
        *,
        env: EnvInfo,
        mode: Mapping[str, Any],
        model: Mapping[str, Any],
        name: str,
        optimizer: str,
        lr: float,
        lr_end: float | None,
        lr_anneal_iterations: int,
        gamma: float,
        shaped_components: Sequence[str],
        device: str = "cpu",
        max_updates_per_iteration: int | None = None,
    ) -> None:
        if mode["name"] not in self.supported_modes:
            raise ValueError(
                f"algorithm={name} does not support mode={mode['name']}; allowed modes for {name}: "
                f"{list(self.supported_modes)}"
            )
        self.env = env
        self.mode = mode
        self.model = model
        self.name = name
        self.device = torch.device(device)
        self.max_updates = max_updates_per_iteration
        self.gamma = float(gamma)
        self.shaped_components = tuple(shaped_components)
        unknown = [c for c in self.shaped_components if c not in env.reward_components]
        if unknown:
            raise ValueError(
                f"algorithm.shaped_components={list(self.shaped_components)}: {unknown} are not reward components "
                f"of this task; allowed values: {list(env.reward_components)}"
            )
        if self.shaped_components and self.gamma >= 1.0:
            raise ValueError("algorithm.shaped_components needs algorithm.gamma < 1 (the potential is c / (1 - γ))")
        # the shared optimizer knobs (AlgorithmConfig), read once here for every algorithm's GradientStep
        self._gradient_step = functools.partial(
            GradientStep, optimizer=optimizer, lr=lr, lr_end=lr_end, lr_anneal_iterations=lr_anneal_iterations
        )

    def make_gradient_step(self, params, *, clip_mode: str, max_value: float) -> GradientStep:
        """The :class:`GradientStep` over ``params`` with the shared optimizer settings (optimizer, lr, schedule)."""
        return self._gradient_step(params, clip_mode=clip_mode, max_value=max_value)

    def capped(self, steps: int) -> int:
        """Optimizer steps this iteration: ``steps``, capped by ``max_updates_per_iteration`` if set."""
        return steps if self.max_updates is None else max(1, min(steps, self.max_updates))

    # -- acting ---------------------------------------------------------------------------------
    @property
    @abstractmethod
    def collection_policy(self) -> TensorDictModuleBase:
        """The policy the collector runs (explores under ``ExplorationType.RANDOM``)."""

    def policy_for(self, n_agents: int) -> TensorDictModuleBase:
        """A greedy-capable policy for ``n_agents`` (a shared CTDE policy runs at any N)."""
        if n_agents == self.env.n_agents:
            return self.collection_policy
        if not self.mode["share_params"]:
            raise ValueError(
                f"a {self.mode['name']} policy has one parameter set per agent and runs only at its own "
                f"n_agents={self.env.n_agents} (asked for n_agents={n_agents})"
            )
        return self._policy_at(n_agents)

    def _policy_at(self, n_agents: int) -> TensorDictModuleBase:
        raise NotImplementedError

    def agent_parameters(self) -> list[torch.Tensor]:
        """The per-agent parameters (each with leading dim ``n_agents``) that a federated mode mixes; none
        for a shared policy. By default: everything the algorithm's :class:`GradientStep` optimizes."""
        if self.mode["share_params"]:
            return []
        params = list(self.gradient_step.params)
        wrong = [tuple(p.shape) for p in params if p.dim() == 0 or p.shape[0] != self.env.n_agents]
        if wrong:
            raise ValueError(
                f"algorithm={self.name} optimizes parameters that are not per agent {wrong[:3]}; "
                "it cannot run in a federated mode"
            )
        return params

    def start_from_one_model(self) -> None:
        """Give every agent agent 0's parameters (its :meth:`agent_parameters`, then :meth:`copy_targets`).

        Federated training starts from one common model, as FedAvg does: averaging independently initialised
        networks mixes hidden units that do not correspond, and the average of N random layers is a smaller one.

        Example::

            algo.start_from_one_model()   # every p in algo.agent_parameters(): p[i] == p[0]
        """
        with torch.no_grad():
            for p in self.agent_parameters():
                p.copy_(p[:1].expand_as(p))
        self.copy_targets()

    def copy_targets(self) -> None:
        """Set any target network to the online parameters (after they were set from outside); none by default."""
        return None

    # -- learning -------------------------------------------------------------------------------
    def learning_reward(self, batch: TensorDictBase) -> torch.Tensor:
        """The per-agent reward ``[..., N, 1]`` the algorithm learns from: the env's, with each of
        ``shaped_components`` turned into its potential-based shaping (Ng, Harada & Russell, 1999).

        A shaped component ``c`` is a function of the state reached (the env reports ``c(s')`` under
        ``("next", "agents", "info", c)`` and ``c(s)`` under ``("agents", "info", c)``). With the potential
        ``Φ(s) = c(s) / (1 − γ)`` the learning reward ``r + γΦ(s') − Φ(s)`` holds ``(c(s') − c(s)) / (1 − γ)`` in
        place of ``c(s')``: the same optimal policy, but Q-values no longer carry ``c / (1 − γ)``, which for a
        distance term dwarfs the differences between actions. Nothing in ``batch`` changes.

        Example::

            algo.shaped_components            # ('distance_to_leader',)
            algo.learning_reward(batch)       # [B, T, N, 1]
        """
        reward = batch.get(("next", AGENTS, "reward"))
        for c in self.shaped_components:
            now, after = batch.get((AGENTS, "info", c)), batch.get(("next", AGENTS, "info", c))
            reward = reward - after + (after - now) / (1.0 - self.gamma)
        return reward

    @abstractmethod
    def process(self, batch: TensorDictBase) -> None:
        """Take one collected batch ``[B, T]`` (replay buffer extend, or advantage computation)."""

    @abstractmethod
    def update(self) -> dict[str, float]:
        """Run this iteration's optimizer steps; return mean losses keyed by ``loss_keys``."""

    def end_iteration(self) -> None:
        """Advance schedules (the learning rate; in subclasses exploration, ...) after an iteration."""
        self.gradient_step.end_iteration()

    def diagnostics(self) -> dict[str, float]:
        """What describes the acting policy after an iteration, keyed by ``diagnostic_keys`` (DQN: its ε; PPO: the
        behaviour policy's entropy); written to ``metrics.csv`` beside the losses."""
        return {}

    # -- checkpoints ----------------------------------------------------------------------------
    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit-identically (params, targets, optimizers, buffers)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def learning_mask(batch: TensorDictBase, decided_only: bool = False) -> torch.Tensor | None:
    """Bool ``[..., N, 1]``: the transitions to learn from, or None (all: a closed, lock-step population).

    A transition that starts with the agent dead is its absorbing state (zero observation, reward 0) and is left
    out; with ``decided_only`` also one whose action the agent did not choose (an off-tick step, the env repeated
    its previous action). Example::

        mask = learning_mask(batch)          # None, or batch["agents", "alive"]
    """
    keys = batch.keys(True)
    mask = batch.get(ALIVE) if ALIVE in keys else None
    if decided_only and DECIDES in keys:
        decides = batch.get(DECIDES)
        mask = decides if mask is None else mask & decides
    return mask


def mark_deaths(
    batch: TensorDictBase, keys: Sequence[NestedKey] = ((AGENTS, "done"), (AGENTS, "terminated"))
) -> torch.Tensor | None:
    """In place: each agent that dies in a step (alive, then dead in ``next``) gets ``next``'s ``keys`` set, the end
    of its episode (BenchMARL #177: an absorbing state, reward 0). The env cannot raise them itself: TorchRL resets
    an env on any done flag. Returns the deaths ``[..., N, 1]``; nothing happens without :data:`ALIVE` (None).
    Example::

        frames = batch.select(*keys); died = mark_deaths(frames_with_alive)
    """
    if ALIVE not in batch.keys(True):
        return None
    died = batch.get(ALIVE) & ~batch.get(("next", *ALIVE))
    for key in keys:
        batch.set(("next", *key), batch.get(("next", *key)) | died)
    return died


def replay_buffer_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """A replay buffer's state holding only the filled part of its storage, so a checkpoint grows with what is
    stored, not with the preallocated capacity (the sampler's and the writer's state as TorchRL gives them).

    Example::

        state = replay_buffer_state(buffer)        # 60 frames stored of 20,000: 60 frames saved
        load_replay_buffer_state(other, state)     # other samples exactly as buffer would
    """
    n = len(buffer.storage)
    return {
        "frames": buffer.storage[:n].clone() if n else None,
        "sampler": buffer.sampler.state_dict(),
        "writer": buffer.writer.state_dict(),
    }


def load_replay_buffer_state(buffer: ReplayBuffer, state: dict[str, Any]) -> None:
    """Restore what :func:`replay_buffer_state` returned into an empty buffer of the same capacity."""
    frames = state["frames"]
    if frames is not None:
        buffer.storage.set(torch.arange(len(frames)), frames)  # allocates the capacity on first write
    buffer.sampler.load_state_dict(state["sampler"])
    buffer.writer.load_state_dict(state["writer"])


#: clip(params, max_value, total_norm): the norm clipper reuses the gradient norm the finiteness check computed
CLIPPERS = {
    "value": lambda params, max_value, total_norm: nn.utils.clip_grad_value_(params, max_value),
    "norm": nn.utils.clip_grads_with_norm_,
}


class NumericError(RuntimeError):
    """A NaN or inf reached a loss, a gradient, the parameters or a metric; nothing was updated with it."""


class GradientStep:
    """One optimizer step on a loss: zero the gradients, backward, clip, step.

    Built in the algorithm's ``__init__``, so a bad ``optimizer`` or ``clip_mode`` fails before any work starts.
    ``clip_mode="value"`` (the original) clamps each gradient to ±``max_value``; ``"norm"`` rescales their global
    norm; ``max_value <= 0`` turns clipping off. With ``lr_anneal_iterations > 0`` the learning rate falls linearly
    from ``lr`` to ``lr_end`` over that many iterations (:meth:`end_iteration`), then stays at ``lr_end``. A
    non-finite loss or gradient raises :class:`NumericError` before the optimizer steps (the parameters stay as
    they were); parameters that the step itself drives to inf/NaN (a huge ``lr``) raise it too, so a broken model
    never reaches collection or a checkpoint.

    Example::

        step = GradientStep(loss_module.parameters(), optimizer="adam", lr=1e-3, clip_mode="norm", max_value=1.0)
        step(loss_module(batch)["loss"])
        step.end_iteration()                       # advances the learning-rate schedule, if any
    """

    def __init__(
        self,
        params,
        *,
        optimizer: str,
        lr: float,
        clip_mode: str,
        max_value: float,
        lr_end: float | None = None,
        lr_anneal_iterations: int = 0,
    ) -> None:
        self.params = list(params)
        self.optimizer = choose("algorithm.optimizer", optimizer, OPTIMIZERS)(self.params, lr=lr)
        self.clip = choose("algorithm.clip_mode", clip_mode, CLIPPERS)
        self.max_value = max_value
        self.lr = lr
        self.steps = 0
        self.schedule = None
        if lr_anneal_iterations > 0:
            end = lr if lr_end is None else lr_end
            if not 0 <= end <= lr:
                raise ValueError(f"algorithm.lr_end must be in [0, algorithm.lr={lr}] (got {end})")
            self.schedule = torch.optim.lr_scheduler.LinearLR(
                self.optimizer, start_factor=1.0, end_factor=end / lr, total_iters=lr_anneal_iterations
            )

    def end_iteration(self) -> None:
        """One iteration of the learning-rate schedule."""
        if self.schedule is not None:
            self.schedule.step()

    def state_dict(self) -> dict[str, Any]:
        """The optimizer's and the schedule's state."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "lr_schedule": None if self.schedule is None else self.schedule.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s result."""
        self.optimizer.load_state_dict(state["optimizer"])
        if self.schedule is not None and state["lr_schedule"] is not None:
            self.schedule.load_state_dict(state["lr_schedule"])

    def __call__(self, loss: torch.Tensor) -> None:
        stop_point()  # a pending SIGTERM / Ctrl-C stops here, between optimizer steps
        self.steps += 1
        if not math.isfinite(loss.item()):
            raise NumericError(f"the loss is {loss.item()} at optimizer step {self.steps}; no update was applied")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.params if p.grad is not None]
        norm = nn.utils.get_total_norm(grads)
        if not math.isfinite(norm.item()):
            raise NumericError(
                f"the gradient norm is {norm.item()} at optimizer step {self.steps}; no update was applied"
            )
        if self.max_value > 0:
            self.clip(self.params, self.max_value, norm)
        try:
            self.optimizer.step()
        except RuntimeError as err:  # e.g. Adam's step size overflows float32 for a huge lr
            raise NumericError(
                f"the optimizer step failed at optimizer step {self.steps} ({err}; algorithm.lr={self.lr})"
            ) from None
        if not math.isfinite(nn.utils.get_total_norm(self.params).item()):
            raise NumericError(
                f"the parameters became non-finite at optimizer step {self.steps} (algorithm.lr={self.lr} is too large)"
            )
