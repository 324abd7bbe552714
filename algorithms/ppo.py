"""PPO over a batched swarm: categorical actor + value critic; IPPO (local critic) or MAPPO (centralized).

TorchRL parts only: ``ProbabilisticActor`` over MultiAgentMLP logits, ``ClipPPOLoss`` with ``GAE`` keyed to
the agents group, and on-policy minibatches drawn without replacement from the collected batch.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch.distributions import Categorical
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import ExplorationType
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from scarlib.algorithms.base import (
    ACTION,
    AGENTS,
    OBS,
    Algorithm,
    EnvInfo,
    choose,
    graph_keys,
    learning_mask,
    make_network,
    mark_deaths,
    message_budget,
    prediction_keys,
    prediction_loss,
    written_keys,
)

LOGITS = (AGENTS, "logits")
LOG_PROB = (AGENTS, "action_log_prob")
VALUE = (AGENTS, "state_value")
ADVANTAGE = (AGENTS, "advantage")
VALUE_TARGET = (AGENTS, "value_target")
#: What a minibatch needs once the advantage is computed; the rest of the collected batch is not kept.
MINIBATCH_KEYS = [OBS, ACTION, LOG_PROB, ADVANTAGE, VALUE_TARGET]
#: TorchRL's validity mask of a minibatch: ClipPPOLoss leaves its False entries out of every loss term's mean (its
#: ``loss_mask_key="auto"``) and out of the advantage standardisation. Set only in an open population or with clocks.
VALID = "shifted_valid"
CRITICS = ("local", "centralized")


class PPO(Algorithm):
    """Clipped PPO with GAE, per agent: each agent's advantage comes from its own reward and value.

    ``critic=local`` gives every agent a value of its own observation (IPPO); ``critic=centralized`` gives
    every agent a value of all agents' observations (MAPPO; training only, the actor stays decentralized).
    ctde shares one actor and one critic among the agents (the actor runs at any N); dtde gives each agent
    its own. ``model=comm``: the actor, and a local critic, exchange learned messages with the neighbours
    (:class:`~scarlib.algorithms.comm.CommNet`; a centralized critic stays an MLP over all observations), and each
    minibatch frame keeps its neighbour graph. Each iteration runs ``epochs`` passes over the collected frames in
    minibatches of ``minibatch_size`` frames (one frame = one env step, all N agents), clamped to the batch size.

    Example::

        algo = PPO(env=EnvInfo.from_env(env), mode={"name": "ctde", "share_params": True},
                   model={"hidden": [64, 64], "activation": "tanh"}, name="ppo", critic="centralized")
    """

    loss_keys = ("loss_objective", "loss_critic", "loss_entropy")
    diagnostic_keys = ("entropy",)

    def __init__(
        self,
        *,
        grad_clip: float,
        lmbda: float,
        clip_epsilon: float,
        entropy_coef: float,
        critic_coef: float,
        epochs: int,
        minibatch_size: int,
        critic: str,
        normalize_advantage: bool,
        loss_critic_type: str,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        self.critic_kind = choose("algorithm.critic", critic, CRITICS)
        self.epochs, self.minibatch_size = epochs, minibatch_size
        # model=comm: each frame's graph, and the privileged fields model.predict trains the messages on
        predicted = prediction_keys(self.model)
        self.minibatch_keys = [*MINIBATCH_KEYS, *graph_keys(self.model), *predicted]
        self.loss_keys = (*type(self).loss_keys, *(("loss_prediction",) if predicted else ()))
        self.budget = message_budget(self.model)
        self.diagnostic_keys = (*type(self).diagnostic_keys, *self.budget)
        self.actor = self._make_actor(self.env)
        critic_net, critic_keys = make_network(
            self.env,
            1,
            self.model,
            share_params=self.mode["share_params"],
            centralized=self.critic_kind == "centralized",
            emits_memory=False,  # the critic reads the actor's carried state; only the actor hands one on
        )
        self.critic = TensorDictModule(critic_net.to(self.device), in_keys=critic_keys, out_keys=[VALUE])
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=clip_epsilon,
            entropy_bonus=True,
            entropy_coeff=entropy_coef,
            critic_coeff=critic_coef,
            loss_critic_type=loss_critic_type,
            normalize_advantage=normalize_advantage,
            # Advantages are [frames, N, 1]: ctde standardizes over all agents' experience (only the
            # trailing 1 is excluded), dtde over each agent's own (the agent dim is excluded too).
            normalize_advantage_exclude_dims=(-1,) if self.mode["share_params"] else (-2, -1),
            log_explained_variance=False,  # not a metric scarlib logs
            functional=False,  # nothing here needs functional copies of the parameters
        )
        self.loss.set_keys(
            reward=(AGENTS, "reward"),
            done=(AGENTS, "done"),
            terminated=(AGENTS, "terminated"),
            action=ACTION,
            sample_log_prob=LOG_PROB,
            value=VALUE,
            advantage=ADVANTAGE,
            value_target=VALUE_TARGET,
        )
        self.loss.make_value_estimator(ValueEstimators.GAE, gamma=self.gamma, lmbda=lmbda)
        self.gradient_step = self.make_gradient_step(self.loss.parameters(), clip_mode="norm", max_value=grad_clip)
        self.optimizer = self.gradient_step.optimizer
        self.buffer: ReplayBuffer | None = None  # sized by the first batch
        self._frames = 0
        self._fresh = False
        self._entropy = float("nan")

    # -- modules --------------------------------------------------------------------------------
    def _make_actor(self, env: EnvInfo) -> ProbabilisticActor:
        net, in_keys = make_network(env, env.n_actions, self.model, share_params=self.mode["share_params"])
        return ProbabilisticActor(
            TensorDictModule(net.to(self.device), in_keys=in_keys, out_keys=[LOGITS, *written_keys(self.model)]),
            in_keys={"logits": LOGITS},
            out_keys=[ACTION],
            distribution_class=Categorical,
            return_log_prob=True,
            log_prob_key=LOG_PROB,
            default_interaction_type=ExplorationType.RANDOM,
        )

    @property
    def collection_policy(self) -> ProbabilisticActor:
        return self.actor

    def _policy_at(self, n_agents: int) -> ProbabilisticActor:
        actor = self._make_actor(self.env.with_agents(n_agents))
        actor.load_state_dict(self.actor.state_dict())
        return actor

    # -- learning -------------------------------------------------------------------------------
    def process(self, batch: TensorDictBase) -> None:
        """GAE over the ``[B, T]`` batch with the current critic, then keep its frames for minibatching."""
        if self.shaped_components:  # GAE on the learning reward, in a new tree: the batch keeps the env's reward
            shaped = self.learning_reward(batch)
            batch = batch.clone(recurse=False)
            batch.set(("next", AGENTS, "reward"), shaped)
        # Open populations: GAE stops at an agent's death (terminated), and its dead steps leave every loss term.
        # Asynchronous clocks: an off-tick step's action was the env's repeat, not a sample of the policy (its
        # log-prob would not match), so it leaves the loss too; its reward still reaches the deciding step by GAE.
        valid = learning_mask(batch, decided_only=True)
        if valid is not None:
            batch = batch.clone(recurse=False)
            mark_deaths(batch)
        with torch.no_grad():
            self.loss.value_estimator(batch)
            # The behaviour policy's logits came with the batch: no second forward pass over every frame.
            self._entropy = float(Categorical(logits=batch.get(LOGITS)).entropy().mean())
        if valid is not None:  # after GAE: the estimator would read it as its own (shifted) mask
            batch.set(VALID, valid)
        keys = [*self.minibatch_keys, *([VALID] if valid is not None else [])]
        frames = batch.select(*keys).reshape(-1).detach()
        if self.buffer is None or frames.numel() != self._frames:
            self._frames = frames.numel()
            self.buffer = ReplayBuffer(
                storage=LazyTensorStorage(self._frames, device=self.device),
                sampler=SamplerWithoutReplacement(drop_last=True),
                batch_size=min(self.minibatch_size, self._frames),
            )
        # Emptied every iteration: on-policy data never outlives its iteration (so nothing to checkpoint), and
        # the sampler restarts from a fresh permutation.
        self.buffer.empty()
        self.buffer.extend(frames)
        self._fresh = True

    def update(self) -> dict[str, float]:
        if not self._fresh:
            raise RuntimeError("PPO.update() needs a new batch: call process(batch) first")
        assert self.buffer is not None  # process() made it
        minibatches = max(1, self._frames // min(self.minibatch_size, self._frames))
        totals = dict.fromkeys(self.loss_keys, torch.zeros((), device=self.device))
        # epochs x minibatches steps; the sampler (drop_last) gives each epoch a fresh permutation of the frames
        steps = self.capped(self.epochs * minibatches)
        for _ in range(steps):
            sample = self.buffer.sample()
            out = self.loss(sample)
            extra = prediction_loss(self.actor, sample, self.model, mask_key=VALID)  # the actor's forward in loss
            if extra is not None:
                out.set("loss_prediction", extra)
            self.gradient_step(sum(out[k] for k in self.loss_keys))
            totals = {k: totals[k] + out[k].detach() for k in self.loss_keys}
        self._fresh = False
        return {k: float(v / steps) for k, v in totals.items()}

    def diagnostics(self) -> dict[str, float]:
        """Mean entropy of the behaviour policy over the last collected batch (all agents, all steps)."""
        return {"entropy": self._entropy, **self.budget}

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.gradient_step.state_dict(), "entropy": self._entropy}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.gradient_step.load_state_dict(state["optimizer"])
        self._entropy = state["entropy"]
