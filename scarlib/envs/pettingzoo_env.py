"""A PettingZoo ``ParallelEnv`` view of one swarm world (a :class:`SwarmEnv` with B = 1)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDictBase

from scarlib.envs.swarm_env import SwarmEnv


class SwarmParallelEnv(ParallelEnv):
    """Agents ``agent_0 … agent_{N-1}`` act in lock-step; reward components are in ``infos``.

    In an open population (``task.fail_*``) ``agents`` holds the alive ones: an agent that dies is ``terminated``
    in that step and leaves ``agents`` for the rest of the episode. PettingZoo's API forbids an agent coming back,
    so a task whose dead slots rejoin (``join_rate``, ``join_at_step``) is refused.

    Example::

        penv = SwarmParallelEnv(make_env("flocking", n_agents=10))
        obs, infos = penv.reset(seed=1)
        obs, rew, term, trunc, infos = penv.step({a: 0 for a in penv.agents})
    """

    metadata = {"name": "scarlib_swarm_v0", "render_modes": []}

    def __init__(self, env: SwarmEnv) -> None:
        if env.num_envs != 1:
            raise ValueError(f"a PettingZoo view needs num_envs=1 (got {env.num_envs})")
        churn = env.task.churn
        if churn.join_rate > 0 or (churn.join_at_step is not None and churn.join_count > 0):
            raise ValueError(
                f"a PettingZoo view cannot revive an agent (task.join_rate={churn.join_rate}, "
                f"task.join_at_step={churn.join_at_step}, task.join_count={churn.join_count}); allowed: join_rate=0 "
                "and no join_at_step (failures and initial_alive_fraction are allowed)"
            )
        self.env = env
        self.possible_agents = [f"agent_{i}" for i in range(env.n_agents)]
        self.agents: list[str] = []
        self.render_mode = None
        self._obs_space = {
            a: spaces.Box(-np.inf, np.inf, shape=(env.obs_size,), dtype=np.float32) for a in self.possible_agents
        }
        self._act_space = {a: spaces.Discrete(env.task.n_actions) for a in self.possible_agents}
        self._td: TensorDictBase | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space[agent]

    def _per_agent(self, tensor: torch.Tensor) -> dict[str, Any]:
        values = tensor.detach().cpu().numpy()
        return {a: values[i] for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.env.set_seed(seed)
        self._td = self.env.reset()
        self.agents = [a for a, alive in self._alive(self._td).items() if alive]
        obs = self._per_agent(self._td.get(("agents", "observation"))[0].float())
        return {a: obs[a] for a in self.agents}, {a: {} for a in self.agents}

    def _alive(self, td: TensorDictBase) -> dict[str, bool]:
        alive = td.get(("agents", "alive"), None)
        if alive is None:  # a closed population
            return dict.fromkeys(self.possible_agents, True)
        return {a: bool(x) for a, x in self._per_agent(alive[0, :, 0]).items()}

    def step(self, actions: dict[str, int]):
        acting = list(self.agents)
        missing = [a for a in acting if a not in actions]
        if missing:
            raise ValueError(f"actions missing for agents {missing[:5]}{'...' if len(missing) > 5 else ''}")
        act = torch.tensor([int(actions.get(a, 0)) for a in self.possible_agents], dtype=torch.long).view(1, -1)
        if self._td is None:
            raise RuntimeError("SwarmParallelEnv.step() before reset()")
        self._td.set(("agents", "action"), act)
        out = self.env.step(self._td).get("next")
        self._td = out.clone()
        obs = self._per_agent(out.get(("agents", "observation"))[0].float())
        rewards = {a: float(r) for a, r in self._per_agent(out.get(("agents", "reward"))[0, :, 0]).items()}
        alive = self._alive(out)
        term = {
            a: bool(x) or not alive[a] for a, x in self._per_agent(out.get(("agents", "terminated"))[0, :, 0]).items()
        }
        trunc = {a: bool(x) for a, x in self._per_agent(out.get(("agents", "truncated"))[0, :, 0]).items()}
        comps = {c: self._per_agent(out.get(("agents", "info", c))[0, :, 0]) for c in self.env.task.reward_components}
        infos = {a: {c: float(comps[c][a]) for c in comps} for a in acting}
        self.agents = [a for a in acting if not (term[a] or trunc[a])]

        def keep(d: dict[str, Any]) -> dict[str, Any]:  # the agents that acted in this step
            return {a: d[a] for a in acting}

        return keep(obs), keep(rewards), keep(term), keep(trunc), infos

    def close(self) -> None:
        pass
