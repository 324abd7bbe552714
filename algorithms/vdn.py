"""VDN: per-agent Q values (one shared net) summed by TorchRL's ``VDNMixer``, trained on the team reward.

Everything but the loss and what a stored frame holds comes from :class:`~scarlib.algorithms.dqn.DQN`:
ε-greedy exploration, the replay buffer of frames, target-network updates, checkpoints.
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.modules import VDNMixer
from torchrl.objectives import LossModule
from torchrl.objectives.multiagent import QMixerLoss

from scarlib.algorithms.base import ACTION, AGENTS, OBS
from scarlib.algorithms.dqn import ACTION_VALUE, CHOSEN_VALUE, DQN

#: The team's (mixed) chosen-action value, at the root: ``[*B, 1]``.
GLOBAL_VALUE = "chosen_action_value"
TEAM_REWARD = ("next", "reward")
#: Per-agent observations and actions, the team reward and the env-level done flags.
TRANSITION_KEYS = [OBS, ACTION, ("next", OBS), ("next", "done"), ("next", "terminated")]


class VDN(DQN):
    """Value-decomposition network: ``Q_team(s, a) = Σ_i Q(o_i, a_i)`` with one shared per-agent Q-net.

    The TD target is ``r_team + γ·(1 − terminated)·Σ_i max_a Q_target(o'_i, a)``, where the team reward is the
    sum of the agents' rewards of that env step, so one stored frame is one team transition. Centralized by
    definition: only ``mode=ctde``. The trained per-agent net acts alone (greedy, any N).

    Example::

        algo = VDN(env=EnvInfo.from_env(env), mode={"name": "ctde", "share_params": True},
                   model={"hidden": [64, 64], "activation": "relu"}, name="vdn")
    """

    supported_modes = ("ctde",)

    def __init__(self, *, double_dqn: bool = False, **kwargs: Any) -> None:
        super().__init__(double_dqn=double_dqn, **kwargs)

    def _make_loss(self, loss_function: str, double_dqn: bool) -> LossModule:
        if double_dqn:
            raise ValueError("algorithm.double_dqn=true is not supported by vdn (QMixerLoss); "
                             "set algorithm.double_dqn=false")
        self.mixer = TensorDictModule(
            VDNMixer(n_agents=self.env.n_agents, device=self.device),
            in_keys=[CHOSEN_VALUE], out_keys=[GLOBAL_VALUE],
        )
        loss = QMixerLoss(self.value_net, self.mixer, loss_function=loss_function, delay_value=True,
                          action_space=self.env.action_spec)
        loss.set_keys(action_value=ACTION_VALUE, local_value=CHOSEN_VALUE, global_value=GLOBAL_VALUE,
                      action=ACTION, reward="reward", done="done", terminated="terminated")
        return loss

    def process(self, batch: TensorDictBase) -> None:
        frames = batch.select(*TRANSITION_KEYS)
        frames.set(TEAM_REWARD, batch.get(("next", AGENTS, "reward")).sum(-2))  # [B, T, N, 1] -> [B, T, 1]
        self.buffer.extend(frames.reshape(-1))
