"""VDN: per-agent Q values (one shared net) summed by a VDN mixer, trained on the summed reward.

Everything but the loss and what a stored frame holds comes from :class:`~scarlib.algorithms.dqn.DQN`:
ε-greedy exploration, the replay buffer of frames, target-network updates, checkpoints.

Two mixers (``algorithm.mixer``):

- ``team`` (``algorithm.mixer=team``, the textbook method): ``Q_team = Σ_i Q(o_i, a_i)`` over the whole swarm,
  trained on the team reward ``Σ_i r_i`` with TorchRL's ``VDNMixer``.
- ``neighbourhood`` (``algorithm=vdn``, the default): one VDN sum per agent over its aggregate neighbourhood,
  ``Q_i^loc = Q(o_i, a_i) + Σ_{j ∈ M(i)} Q(o_j, a_j)`` against ``Σ_{j ∈ {i} ∪ M(i)} r_j + γ Σ_j max_a Q'(o'_j, a)``
  over the same agents, where ``M(i)`` are i's *mutual* k-nearest neighbours at time t (j is among i's k
  nearest and i among j's). The team sum hands every agent the same TD error of N summed agents (its own
  contribution is 1/N of it); the neighbourhood sum keeps the value decomposition but over k + 1 ≤ 6 agents.
  Mutual neighbours are found from the observation itself: each of the two sees the other at exactly the
  opposite relative vector (``p_j − p_i`` and ``p_i − p_j`` are exact negations in IEEE arithmetic); a vector
  that is not matched exactly once in its frame is left out.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import VDNMixer
from torchrl.objectives import LossModule
from torchrl.objectives.multiagent import QMixerLoss

from scarlib.algorithms.base import ACTION, AGENTS, ALIVE, OBS, choose
from scarlib.algorithms.dqn import ACTION_VALUE, CHOSEN_VALUE, DQN

#: The team's (mixed) chosen-action value, at the root: ``[*B, 1]`` (team) or ``[*B, N, 1]`` (neighbourhood).
GLOBAL_VALUE = "chosen_action_value"
TEAM_REWARD = ("next", "reward")
#: Each agent's mutual neighbours at time t, ``[*B, N, K]`` (−1: none); stored at the root and under
#: ``next`` so the target network's mixer sums over the same agents.
NEIGHBOURS = (AGENTS, "mutual_neighbours")
#: Per-agent observations and actions, the team reward and the env-level done flags.
TRANSITION_KEYS = [OBS, ACTION, ("next", OBS), ("next", "done"), ("next", "terminated")]
LOCAL_TRANSITION_KEYS = [OBS, ACTION, ("next", OBS), ("next", AGENTS, "done"), ("next", AGENTS, "terminated")]
MIXERS = ("team", "neighbourhood")


def _float_keys(v: torch.Tensor) -> torch.Tensor:
    """An int64 key per 2-vector ``[..., 2]`` (float32) from the bit patterns of its components (−0 as +0)."""
    bits = (v.to(torch.float32) + 0.0).view(torch.int32).to(torch.int64)
    return (bits[..., 0] << 32) | (bits[..., 1] & 0xFFFFFFFF)


def mutual_neighbours(obs: torch.Tensor) -> torch.Tensor:
    """Each agent's mutual nearest neighbours, recovered from neighbour-vector observations.

    ``obs`` is ``[*B, N, 2k]`` (the k neighbour vectors, zero-padded); returns ``[*B, N, k]`` long, the index of
    the agent that slot points to when that agent sees this one at the exactly opposite vector, else −1.

    Example::

        >>> pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])     # 1-NN: 0→1, 1→0, 2→1
        >>> obs = torch.stack([pos[1] - pos[0], pos[0] - pos[1], pos[1] - pos[2]])
        >>> mutual_neighbours(obs)
        tensor([[ 1],
                [ 0],
                [-1]])
    """
    *batch, n, f = obs.shape
    k = f // 2
    v = obs.reshape(-1, n * k, 2)  # [F, N*k, 2]
    present = (v != 0).any(-1)
    own = _float_keys(v)
    wanted = _float_keys(0.0 - v)  # the vector the neighbour must hold to see this agent
    sorted_keys, order = torch.sort(own, dim=-1)
    lo = torch.searchsorted(sorted_keys, wanted, right=False)
    hi = torch.searchsorted(sorted_keys, wanted, right=True)
    unique = (hi - lo) == 1
    slot = order.gather(-1, lo.clamp(max=n * k - 1))  # flat (agent, slot) index of the match
    ok = present & unique & present.gather(-1, slot)
    out = torch.where(ok, torch.div(slot, k, rounding_mode="floor"), torch.full_like(slot, -1))
    return out.reshape(*batch, n, k)


def neighbourhood_sum(values: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """``values[..., i, :] + Σ_{j ∈ neighbours[..., i, :], j ≥ 0} values[..., j, :]``: ``[*B, N, 1]``."""
    *batch, n, k = neighbours.shape
    flat = values.reshape(-1, n)  # [F, N]
    idx = neighbours.reshape(-1, n * k)
    gathered = flat.gather(-1, idx.clamp(min=0)).reshape(-1, n, k)
    gathered = torch.where(idx.reshape(-1, n, k) >= 0, gathered, torch.zeros_like(gathered))
    return (flat + gathered.sum(-1)).reshape(*batch, n, 1)


class NeighbourhoodVDNMixer(nn.Module):
    """A VDN mixer per agent: the sum of the chosen values of the agent and its (mutual) neighbours."""

    def forward(self, chosen_value: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        return neighbourhood_sum(chosen_value, neighbours)


class AliveMixer(nn.Module):
    """``mixer(chosen_value x alive, ...)``: dead agents (an open population) add nothing to a VDN sum, now or at the
    target's next state, so their transitions train nothing."""

    def __init__(self, mixer: nn.Module) -> None:
        super().__init__()
        self.mixer = mixer

    def forward(self, chosen_value: torch.Tensor, alive: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        return self.mixer(torch.where(alive, chosen_value, 0.0), *rest)


class VDN(DQN):
    """Value-decomposition network: ``Q_team(s, a) = Σ_i Q(o_i, a_i)`` with one shared per-agent Q-net.

    The TD target is ``r_team + γ·(1 − terminated)·Σ_i max_a Q_target(o'_i, a)``, where the team reward is the
    sum of the agents' rewards of that env step, so one stored frame is one team transition. Centralized by
    definition: only ``mode=ctde``. The trained per-agent net acts alone (greedy, any N).
    ``mixer="neighbourhood"`` sums over each agent's mutual neighbours instead (module docstring).
    ``model=comm``: the per-agent Q-net communicates, and each stored frame keeps its neighbour graph (as DQN's).

    Example::

        algo = VDN(env=EnvInfo.from_env(env), mode={"name": "ctde", "share_params": True},
                   model={"hidden": [64, 64], "activation": "relu"}, name="vdn")
    """

    supported_modes = ("ctde",)

    def __init__(self, *, double_dqn: bool, mixer: str, n_steps: int, **kwargs: Any) -> None:
        self.mixer_kind = choose("algorithm.mixer", mixer, MIXERS)
        if n_steps != 1:  # its frames hold team (or neighbourhood) rewards, not DQN's
            raise ValueError(f"algorithm.n_steps={n_steps} is not supported by vdn; set algorithm.n_steps=1")
        super().__init__(double_dqn=double_dqn, n_steps=n_steps, **kwargs)

    def _make_loss(self, loss_function: str, double_dqn: bool) -> LossModule:
        if double_dqn:
            raise ValueError(
                "algorithm.double_dqn=true is not supported by vdn (QMixerLoss); set algorithm.double_dqn=false"
            )
        done: str | tuple[str, str]  # a key of the team or of each agent
        terminated: str | tuple[str, str]
        mixer: nn.Module
        if self.mixer_kind == "team":
            mixer, in_keys = VDNMixer(n_agents=self.env.n_agents, device=self.device), [CHOSEN_VALUE]
            done, terminated, reward = "done", "terminated", "reward"
        else:
            mixer, in_keys = NeighbourhoodVDNMixer(), [CHOSEN_VALUE, NEIGHBOURS]
            done, terminated, reward = (AGENTS, "done"), (AGENTS, "terminated"), "reward"
        if self.env.open_population:  # frames then hold ALIVE now and next (see process)
            mixer, in_keys = AliveMixer(mixer), [in_keys[0], ALIVE, *in_keys[1:]]
        self.mixer = TensorDictModule(mixer, in_keys=in_keys, out_keys=[GLOBAL_VALUE])
        loss = QMixerLoss(
            self.value_net, self.mixer, loss_function=loss_function, delay_value=True, action_space=self.env.action_spec
        )
        loss.set_keys(
            action_value=ACTION_VALUE,
            local_value=CHOSEN_VALUE,
            global_value=GLOBAL_VALUE,
            action=ACTION,
            reward=reward,
            done=done,
            terminated=terminated,
        )
        return loss

    def process(self, batch: TensorDictBase) -> None:
        rewards = self.learning_reward(batch)  # [B, T, N, 1]
        if self.mixer_kind == "team":
            frames = batch.select(*TRANSITION_KEYS, *self.graph_keys, *self.prediction_keys)
            frames.set(TEAM_REWARD, rewards.sum(-2))  # [B, T, N, 1] -> [B, T, 1]
        else:
            frames = batch.select(*LOCAL_TRANSITION_KEYS, *self.graph_keys, *self.prediction_keys)
            nbrs = mutual_neighbours(batch.get(OBS))  # [B, T, N, k]
            frames.set(NEIGHBOURS, nbrs)
            frames.set(("next", *NEIGHBOURS), nbrs)
            frames.set(TEAM_REWARD, neighbourhood_sum(rewards.squeeze(-1), nbrs))  # [B, T, N, 1]
        if self.env.open_population:  # dead agents leave the sums (AliveMixer); their rewards are 0 already
            frames.set(ALIVE, batch.get(ALIVE))
            frames.set(("next", *ALIVE), batch.get(("next", *ALIVE)))
        self.buffer.extend(frames.reshape(-1))
