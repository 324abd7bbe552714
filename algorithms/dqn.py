"""DQN over a batched swarm: one shared Q-network (ctde) or one per agent (dtde), TorchRL parts only."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.data.replay_buffers import RandomSampler
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate, LossModule, SoftUpdate, ValueEstimators

from scarlib.algorithms.base import (
    ACTION,
    AGENTS,
    ALIVE,
    LEARN,
    OBS,
    Algorithm,
    EnvInfo,
    choose,
    graph_keys,
    learning_mask,
    load_replay_buffer_state,
    make_network,
    mark_deaths,
    message_budget,
    prediction_keys,
    prediction_loss,
    replay_buffer_state,
    written_keys,
)
from scarlib.algorithms.comm import Then
from scarlib.algorithms.layers import DuelingHead

ACTION_VALUE = (AGENTS, "action_value")
CHOSEN_VALUE = (AGENTS, "chosen_action_value")
#: How many env steps a stored transition's reward sums and its next observation lies ahead (``n_steps`` > 1).
STEPS_TO_NEXT_OBS = (AGENTS, "steps_to_next_obs")
#: The env-level end flags an n-step window stops at (one per env step, shared by its agents).
EPISODE_END_KEYS = ("done", "terminated", "truncated")
#: The keys a transition needs; the rest of the collected batch is not stored.
TRANSITION_KEYS = [
    OBS,
    ACTION,
    ("next", OBS),
    ("next", AGENTS, "reward"),
    ("next", AGENTS, "done"),
    ("next", AGENTS, "terminated"),
]


class DQN(Algorithm):
    """Deep Q-learning with ε-greedy exploration, a replay buffer of frames and a target network.

    A stored frame holds all N agents' transitions of one env step, so one minibatch of ``minibatch_size``
    frames trains on ``minibatch_size × N`` transitions (ctde: one shared net; dtde: each agent's net on its
    own). Bootstrapping is masked by ``terminated`` only, so time-limit truncation still bootstraps.

    ``n_steps`` > 1: each stored transition carries the discounted sum of the next ``n_steps`` rewards and the
    observation ``n_steps`` ahead, and its target bootstraps with ``γ^n_steps`` (TorchRL's ``MultiStep`` on the
    collected batch). A window stops where the episode ends and where the collected batch does (it then sums
    fewer rewards and bootstraps sooner, with the matching power of γ), so nothing is carried between batches.

    ``model=comm``: the Q-network exchanges learned messages with the neighbours
    (:class:`~scarlib.algorithms.comm.CommNet`); each stored frame then keeps its neighbour graph (now and next), so
    the online and the target network see the graph the frame was collected on.

    ``dueling=True``: the Q-network's last layer gives a value and one advantage per action, ``Q = V + A - mean(A)``
    (:class:`~scarlib.algorithms.layers.DuelingHead`).

    With ``average_from_iteration`` set, the greedy policy (evaluation, export, :meth:`policy_for`) is the uniform
    average of the online network's weights at the end of every iteration from that one on (stochastic weight
    averaging; Nikishin et al., 2018, "Improving stability in deep reinforcement learning with weight averaging"):
    late in training the greedy policy of the online network swings from one iteration to the next, its average
    does not. Collection keeps the online network.

    Example::

        algo = DQN(env=EnvInfo.from_env(env), mode={"name": "ctde", "share_params": True},
                   model={"hidden": [64, 64], "activation": "relu"}, name="dqn")
    """

    loss_keys = ("loss_qvalue",)
    diagnostic_keys = ("epsilon",)

    def __init__(
        self,
        *,
        grad_clip: float,
        minibatch_size: int,
        buffer_size: int,
        updates_per_iteration: int,
        loss_function: str,
        double_dqn: bool,
        target_update: str,
        target_update_interval: int,
        tau: float,
        eps_init: float,
        eps_end: float,
        eps_anneal_iterations: int,
        clip_mode: str,
        average_from_iteration: int | None,
        dueling: bool,
        n_steps: int,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        self.dueling = bool(dueling)
        graph = graph_keys(self.model)
        #: a frame's neighbour graph, now and next (model=comm; none for mlp)
        self.graph_keys = [*graph, *(("next", *key) for key in graph)]
        #: the privileged fields ``model.predict`` trains the messages on (none without it)
        self.prediction_keys = prediction_keys(self.model)
        self.transition_keys = [*TRANSITION_KEYS, *self.graph_keys, *self.prediction_keys]
        self.loss_keys = (*type(self).loss_keys, *(("loss_prediction",) if self.prediction_keys else ()))
        self.budget = message_budget(self.model)
        self.diagnostic_keys = (*type(self).diagnostic_keys, *self.budget)
        self.updates_per_iteration = updates_per_iteration
        self.value_net = self._make_value_net(self.env)
        self.exploration_module = EGreedyModule(
            spec=self.env.action_spec,
            eps_init=float(eps_init),
            eps_end=float(eps_end),
            annealing_num_steps=max(1, eps_anneal_iterations),
            action_key=ACTION,
            device=self.device,
        )
        self._policy = TensorDictSequential(self.value_net, self.exploration_module)
        self.loss = self._make_loss(loss_function, double_dqn)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=self.gamma)
        self.multi_step = self._make_multi_step(n_steps) if n_steps > 1 else None
        choose("algorithm.target_update", target_update, ("hard", "soft"))
        self.target_updater = (
            HardUpdate(self.loss, value_network_update_interval=target_update_interval)
            if target_update == "hard"
            else SoftUpdate(self.loss, tau=tau)
        )
        self.gradient_step = self.make_gradient_step(self.loss.parameters(), clip_mode=clip_mode, max_value=grad_clip)
        self.optimizer = self.gradient_step.optimizer
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(buffer_size, device=self.device),
            sampler=RandomSampler(),
            batch_size=minibatch_size,
        )
        self.average_from = average_from_iteration or 0  # used only with an average_net
        self.iterations = 0  # iterations ended
        self.averaged = 0  # iterations in the weight average (none: the greedy policy is the online network)
        self.average_net = self._make_value_net(self.env) if average_from_iteration is not None else None

    # -- modules --------------------------------------------------------------------------------
    def _make_value_net(self, env: EnvInfo) -> TensorDictSequential:
        outputs = env.n_actions + 1 if self.dueling else env.n_actions  # dueling: one advantage per action + V
        net, in_keys = make_network(env, outputs, self.model, share_params=self.mode["share_params"])
        net = net.to(self.device)
        body: nn.Module = net
        if self.dueling:
            body = nn.Sequential(net, DuelingHead()) if in_keys == [OBS] else Then(net, DuelingHead())
        q = TensorDictModule(body, in_keys=in_keys, out_keys=[ACTION_VALUE, *written_keys(self.model)])
        greedy = QValueModule(
            action_value_key=ACTION_VALUE,
            out_keys=[ACTION, ACTION_VALUE, CHOSEN_VALUE],
            action_space="categorical",
        )
        return TensorDictSequential(q, greedy)

    def _make_loss(self, loss_function: str, double_dqn: bool) -> LossModule:
        loss = DQNLoss(
            self.value_net,
            loss_function=loss_function,
            delay_value=True,
            double_dqn=double_dqn,
            action_space=self.env.action_spec,
        )
        loss.loss_mask_key = LEARN  # open populations: dead agents' transitions leave the mean (absent: none do)
        loss.set_keys(
            action_value=ACTION_VALUE,
            action=ACTION,
            value=CHOSEN_VALUE,
            reward=(AGENTS, "reward"),
            done=(AGENTS, "done"),
            terminated=(AGENTS, "terminated"),
        )
        return loss

    def _make_multi_step(self, n_steps: int) -> MultiStep:
        multi_step = MultiStep(gamma=self.gamma, n_steps=n_steps)
        multi_step.reward_keys = [(AGENTS, "reward")]
        # windows end at the env's flags; each agent's own done/terminated is read at the window's last step
        multi_step.done_keys = list(EPISODE_END_KEYS)
        self.loss.value_estimator.set_keys(steps_to_next_obs=STEPS_TO_NEXT_OBS)
        return multi_step

    def transitions(self, batch: TensorDictBase) -> TensorDictBase:
        """The collected batch ``[B, T]`` as the frames to store: :data:`TRANSITION_KEYS` (and the neighbour
        graph, for ``model=comm``) with
        :meth:`learning_reward` in place of the env's reward, and with ``n_steps`` > 1 the n-step sums, the
        observation reached and :data:`STEPS_TO_NEXT_OBS`.

        Example::

            frames = algo.transitions(batch)     # [B, T]; algo.buffer.extend(frames.reshape(-1))
        """
        frames = batch.select(*self.transition_keys)  # a new tree: setting in it leaves the batch as it was
        frames.set(("next", AGENTS, "reward"), self.learning_reward(batch))
        learn = learning_mask(batch)
        died = None  # [B, T, 1]: someone died in the step (open populations)
        if learn is not None:  # an open population: a death ends the agent's episode, a dead start is not learnt
            frames.set(ALIVE, batch.get(ALIVE))
            frames.set(("next", *ALIVE), batch.get(("next", *ALIVE)))
            died = mark_deaths(frames)
            assert died is not None  # frames hold ALIVE
            died = died.any(-2)
            frames.set(LEARN, learn)
            # off-tick steps (asynchronous clocks) stay: the env wrote the repeated action, the one taken
            frames = frames.exclude(ALIVE, ("next", *ALIVE))
        if self.multi_step is None:
            return frames
        frames.update(batch.select(*(("next", key) for key in EPISODE_END_KEYS)))
        if died is not None:  # every window of the world ends at a death, so none runs past one (the dying agent's
            # own done/terminated, read at the window's last step, stops its target there)
            frames.set(("next", "done"), frames.get(("next", "done")) | died)
        frames = self.multi_step(frames)
        steps = frames.get("steps_to_next_obs")  # [B, T]
        frames.set(STEPS_TO_NEXT_OBS, steps[..., None, None].expand(frames.get(("next", AGENTS, "reward")).shape))
        return frames.select(*self.transition_keys, STEPS_TO_NEXT_OBS, *([LEARN] if died is not None else []))

    @property
    def collection_policy(self) -> TensorDictSequential:
        return self._policy

    def _policy_at(self, n_agents: int) -> TensorDictSequential:
        net = self._make_value_net(self.env.with_agents(n_agents))
        net.load_state_dict(self._greedy_net().state_dict())
        return net

    def _greedy_net(self) -> TensorDictSequential:
        return self.average_net if self.average_net is not None and self.averaged else self.value_net

    def policy_for(self, n_agents: int) -> TensorDictModuleBase:
        greedy = self._greedy_net()
        return (
            greedy if greedy is not self.value_net and n_agents == self.env.n_agents else super().policy_for(n_agents)
        )

    def copy_targets(self) -> None:
        with torch.no_grad():
            self.loss.target_value_network_params.data.copy_(self.loss.value_network_params.data)

    # -- learning -------------------------------------------------------------------------------
    def process(self, batch: TensorDictBase) -> None:
        self.buffer.extend(self.transitions(batch).reshape(-1))

    def update(self) -> dict[str, float]:
        total = torch.zeros((), device=self.device)
        predicted = torch.zeros((), device=self.device)
        steps = self.capped(self.updates_per_iteration)
        for _ in range(steps):
            sample = self.buffer.sample()
            loss = self.loss(sample)["loss"]
            total += loss.detach()
            extra = prediction_loss(self.value_net, sample, self.model)  # the loss's forward left its prediction
            if extra is not None:
                loss = loss + extra
                predicted += extra.detach()
            self.gradient_step(loss)
            self.target_updater.step()
        out = {"loss_qvalue": float(total / steps)}
        return {**out, "loss_prediction": float(predicted / steps)} if self.prediction_keys else out

    def end_iteration(self) -> None:
        super().end_iteration()
        self.exploration_module.step()
        self.iterations += 1
        if self.average_net is not None and self.iterations >= self.average_from:
            self.averaged += 1
            with torch.no_grad():  # running mean: avg += (w - avg) / count
                for avg, online in zip(self.average_net.parameters(), self.value_net.parameters(), strict=True):
                    avg.lerp_(online, 1.0 / self.averaged)

    def diagnostics(self) -> dict[str, float]:
        return {"epsilon": float(self.exploration_module.eps), **self.budget}

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "optimizer": self.gradient_step.state_dict(),
            "exploration": self.exploration_module.state_dict(),
            "buffer": replay_buffer_state(self.buffer),
            "target_updater": self.target_updater.state_dict(),
            "average": {
                "iterations": self.iterations,
                "averaged": self.averaged,
                "weights": None if self.average_net is None else self.average_net.state_dict(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.gradient_step.load_state_dict(state["optimizer"])
        self.exploration_module.load_state_dict(state["exploration"])
        load_replay_buffer_state(self.buffer, state["buffer"])
        self.target_updater.load_state_dict(state["target_updater"])
        average = state["average"]
        self.iterations, self.averaged = average["iterations"], average["averaged"]
        if self.average_net is not None and average["weights"] is not None:
            self.average_net.load_state_dict(average["weights"])
