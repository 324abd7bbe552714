"""SwarmEnv: a batch of B swarm worlds × N agents as one TorchRL ``EnvBase``.

Keys follow TorchRL's multi-agent conventions: per-agent entries live under the ``agents`` group with
batch shape ``[B, N]`` (observation, action, reward, done/terminated/truncated, reward components under
``agents.info``, and the neighbour graph: :data:`NEIGHBOURS`, :data:`NEIGHBOUR_VECTORS`); the root carries env-level
done flags ``[B, 1]``.
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from scarlib.aggregate import AggregateEngine, Channel, Clocks, Topology
from scarlib.envs.observation import Observation
from scarlib.envs.task import Task, WorldState

AGENTS = "agents"
#: The agents' neighbour graph of this step, for policies that exchange messages with their neighbours
#: (``model=comm``): long ``[B, N, k]`` (``k`` = ``task.k``), the index of the agent in each of an agent's first k
#: topology slots (nearest first), −1 where the slot is empty or holds a device that is not an agent.
NEIGHBOURS = (AGENTS, "neighbours")
#: Float ``[B, N, k, 2]``: the vector from an agent to the neighbour in each slot of :data:`NEIGHBOURS` (0 where −1).
NEIGHBOUR_VECTORS = (AGENTS, "neighbour_vectors")
#: Bool ``[B, N, 1]``, only in an open population (``task.open_population``): the agent is alive in this state. A
#: dead agent's observation is zeros, its reward 0 and its action ignored; the learners treat ``alive`` → dead as
#: the end of its episode and leave out every transition that starts dead (scarlib.algorithms.base.learning_mask).
ALIVE = (AGENTS, "alive")
#: Bool ``[B, N, 1]``, only with asynchronous clocks (``observation.asynchronous``): the agent's device fired in
#: the rounds that made this observation, so the action taken from it is the agent's own; where False the env
#: repeats the agent's previous action and writes that repeated action into the step's ``("agents", "action")``.
DECIDES = (AGENTS, "decides")
#: Float ``[B, N, memory]``, only with ``memory`` > 0 (``model.memory``): the learned state each agent carried into
#: this step (zeros at a reset, for a device that just joined, and for a dead one). The policy writes its update
#: under :data:`MEMORY_UPDATE`, and the env hands that back as the next step's :data:`MEMORY`; an agent that does
#: not decide this step (asynchronous clocks) keeps its state.
MEMORY = (AGENTS, "memory")
MEMORY_UPDATE = (AGENTS, "memory_update")


class SwarmEnv(EnvBase):
    """Batched swarm environment; the observation is an aggregate program run every step.

    Example::

        env = SwarmEnv(make_task("flocking"), make_observation("flocking"), num_envs=64)
        td = env.rollout(100)          # td["next", "agents", "reward"].shape == (64, 100, 50, 1)
    """

    _has_dynamic_specs = False

    def __init__(
        self,
        task: Task,
        observation: Observation,
        num_envs: int = 1,
        seed: int = 0,
        device: str | torch.device = "cpu",
        memory: int = 0,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1 (got {num_envs})")
        if memory < 0:
            raise ValueError(f"memory must be >= 0 (got {memory})")
        observation.check_task(task.name, task.sensors_provided)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self.observation = observation
        self.num_envs = num_envs
        self.n_agents = task.n_agents
        self.memory = int(memory)  # floats of learned state per agent the env carries between steps (MEMORY)
        self.generator = torch.Generator()
        #: the lossy channel's draws and the clocks' come from the env's generator (reproducible with the seed)
        channel = (
            Channel(
                observation.message_loss,
                observation.message_delay,
                observation.message_max_age,
                generator=self.generator,
            )
            if observation.lossy
            else None
        )
        self.engine = AggregateEngine(observation.program, num_envs, task.n_devices, device=device, channel=channel)
        self.open_population = task.open_population
        self.asynchronous = observation.asynchronous
        self.clocks: Clocks | None = None  # made at every full reset (random phases), asynchronous only
        self._decides: torch.Tensor | None = None  # [B, N]: the next action is the agent's own (asynchronous)
        self._last_action: torch.Tensor | None = None  # [B, N]: what an agent that does not decide repeats
        self.state: WorldState | None = None
        self.topology: Topology | None = None
        self._set_seed(seed)
        probe = self.task.spawn(1, torch.Generator().manual_seed(0), self.device)  # one world sizes the specs
        self.obs_size = self._probe_observation_size(probe)
        #: the widths of the task's privileged fields (``("agents", "privileged", name)``), written every step
        self.privileged = self._probe_privileged(probe)
        self._make_specs()

    # -- specs ----------------------------------------------------------------------------------
    def _probe_observation_size(self, state: WorldState) -> int:
        probe = AggregateEngine(self.observation.program, 1, self.task.n_devices, device=self.device)
        out = probe.step(self._graph(state), self.task.sensors(state), rounds=1)
        if out.dim() != 3:
            raise ValueError(
                f"observation '{self.observation.name}' must return a [B, D, F] field, got shape {tuple(out.shape)}"
            )
        return int(out.shape[-1])

    def _probe_privileged(self, state: WorldState) -> dict[str, int]:
        fields = self.task.privileged(state)
        if set(fields) != set(self.task.privileged_provided):
            raise ValueError(
                f"task {self.task.name}: privileged() gave {sorted(fields)}, privileged_provided says "
                f"{sorted(self.task.privileged_provided)}"
            )
        return {name: int(value.shape[-1]) for name, value in fields.items()}

    def _make_specs(self) -> None:
        b, n, k = self.num_envs, self.n_agents, self.task.k
        agent_shape = (b, n)
        info = Composite(
            {c: Unbounded((b, n, 1), device=self.device) for c in self.task.reward_components},
            shape=agent_shape,
        )
        self.observation_spec = Composite(
            {
                AGENTS: Composite(
                    observation=Unbounded((b, n, self.obs_size), device=self.device),
                    info=info,
                    neighbours=Bounded(-1, n - 1, (b, n, k), dtype=torch.int64, device=self.device),
                    neighbour_vectors=Unbounded((b, n, k, 2), device=self.device),
                    shape=agent_shape,
                )
            },
            shape=(b,),
        )
        if self.privileged:
            self.observation_spec[AGENTS, "privileged"] = Composite(
                {name: Unbounded((b, n, d), device=self.device) for name, d in self.privileged.items()},
                shape=agent_shape,
            )
        flag = lambda shape: Categorical(2, shape=shape, dtype=torch.bool, device=self.device)  # noqa: E731
        if self.open_population:
            self.observation_spec[ALIVE] = flag((b, n, 1))
        if self.asynchronous:
            self.observation_spec[DECIDES] = flag((b, n, 1))
        if self.memory:
            self.observation_spec[MEMORY] = Unbounded((b, n, self.memory), device=self.device)
        self.action_spec = Composite(
            {AGENTS: Composite(action=Categorical(self.task.n_actions, shape=agent_shape), shape=agent_shape)},
            shape=(b,),
        )
        self.reward_spec = Composite(
            {AGENTS: Composite(reward=Unbounded((b, n, 1), device=self.device), shape=agent_shape)},
            shape=(b,),
        )
        self.done_spec = Composite(
            {
                "done": flag((b, 1)),
                "terminated": flag((b, 1)),
                "truncated": flag((b, 1)),
                AGENTS: Composite(
                    done=flag((b, n, 1)), terminated=flag((b, n, 1)), truncated=flag((b, n, 1)), shape=agent_shape
                ),
            },
            shape=(b,),
        )

    # -- dynamics -------------------------------------------------------------------------------
    def _graph(self, state: WorldState) -> Topology:
        """The neighbour graph of ``state``: the one the task built with it (``state.topology``, set where the
        positions were made), else built now from the positions."""
        return state.topology if state.topology is not None else self.task.topology(state)

    def _observe(self, fresh: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Advance the world's neighbour graph and run the observation program on it: the agents' observation
        and their neighbour graph (:data:`NEIGHBOURS`, :data:`NEIGHBOUR_VECTORS`); in an open population
        :data:`ALIVE` (a dead agent's observation is zeros), with clocks :data:`DECIDES`. ``fresh`` (bool
        ``[B, N]``): agents that just started (reset, rejoined), which decide whatever their clocks say."""
        assert self.state is not None  # set by _reset, _step or load_state_dict before this
        self.topology = self._graph(self.state)
        rounds = self.observation.rounds_per_step
        sensors = self.task.sensors(self.state)
        if not self.open_population and not self.asynchronous:  # the lock-step, closed-population path
            obs = self.engine.step(self.topology, sensors, rounds=rounds)
            out = {"observation": obs[:, : self.n_agents]}
        else:
            alive = self.task.device_alive(self.state)
            fires = None
            if self.asynchronous:
                assert self.clocks is not None  # made by _reset
                fires = torch.stack([self.clocks.tick() for _ in range(rounds)])  # [rounds, B, D]
                decides = fires[:, :, : self.n_agents].any(0)
                self._decides = decides if fresh is None else decides | fresh
            obs = self.engine.step(self.topology, sensors, rounds=rounds, alive=alive, fires=fires)[:, : self.n_agents]
            out = {}
            if self.state.alive is not None:
                obs = torch.where(self.state.alive[..., None], obs, 0.0)
                out["alive"] = self.state.alive.unsqueeze(-1)
            if self._decides is not None:
                out["decides"] = self._decides.unsqueeze(-1)
            out["observation"] = obs
        neighbours, vectors = self._agent_graph(self.topology)
        return {**out, "neighbours": neighbours, "neighbour_vectors": vectors}

    def _clocks(self) -> Clocks:
        o = self.observation
        return Clocks(
            self.num_envs,
            self.task.n_devices,
            period=o.clock_period,
            jitter=o.clock_jitter,
            fire_prob=o.fire_prob,
            generator=self.generator,
            device=self.device,
        )

    def _agent_graph(self, topology: Topology) -> tuple[torch.Tensor, torch.Tensor]:
        """The first ``task.k`` slots of ``topology`` among the agents: indices ``[B, N, k]`` (−1: none) and
        vectors ``[B, N, k, 2]`` (0 where −1)."""
        n, k = self.n_agents, self.task.k
        idx, mask, vec = topology.idx[:, :n, :k], topology.mask[:, :n, :k], topology.vec[:, :n, :k]
        if topology.n == n and idx.shape[-1] == k and bool(mask.all()):  # k-nearest among agents only: as they are
            return idx, vec
        valid = mask & (idx < n)
        idx = torch.where(valid, idx, -1)
        vec = torch.where(valid[..., None], vec, 0.0)
        if idx.shape[-1] < k:  # a graph with fewer slots than k (a radius graph): empty slots
            idx = torch.nn.functional.pad(idx, (0, k - idx.shape[-1]), value=-1)
            vec = torch.nn.functional.pad(vec, (0, 0, 0, k - vec.shape[-2]))
        return idx, vec

    def _flags(self, truncated: torch.Tensor) -> dict:
        b, n = self.num_envs, self.n_agents
        terminated = torch.zeros(b, 1, dtype=torch.bool, device=self.device)
        trunc = truncated.view(b, 1)
        per_agent = lambda x: x.unsqueeze(1).expand(b, n, 1)  # noqa: E731
        return {
            "done": trunc | terminated,
            "terminated": terminated,
            "truncated": trunc,
            "agents": {"done": per_agent(trunc), "terminated": per_agent(terminated), "truncated": per_agent(trunc)},
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            agent_mask = tensordict.get((AGENTS, "_reset"), None)
            if mask is None and agent_mask is not None:
                mask = agent_mask.flatten(1).any(-1)
        fresh = self.task.spawn(self.num_envs, self.generator, self.device)
        started = torch.ones(self.num_envs, self.n_agents, dtype=torch.bool, device=self.device)
        if mask is None or self.state is None:
            self.state = fresh
            self.engine.reset()
            if self.asynchronous:
                self.clocks = self._clocks()
                self._last_action = torch.zeros(self.num_envs, self.n_agents, dtype=torch.long, device=self.device)
        else:
            mask = mask.reshape(self.num_envs).to(self.device)
            self.state.positions = torch.where(mask[:, None, None], fresh.positions, self.state.positions)
            self.state.step = torch.where(mask, fresh.step, self.state.step)
            for key, value in fresh.extras.items():
                old = self.state.extras[key]
                self.state.extras[key] = torch.where(mask.view(-1, *([1] * (value.dim() - 1))), value, old)
            if fresh.alive is not None and self.state.alive is not None:
                self.state.alive = torch.where(mask[:, None], fresh.alive, self.state.alive)
            self.engine.reset(mask)
            started = started & mask[:, None]
        agents: dict = self._observe(started if self.asynchronous else None)
        if self.memory:
            carried = None if tensordict is None or mask is None else tensordict.get(MEMORY, None)
            zeros = torch.zeros(self.num_envs, self.n_agents, self.memory, device=self.device)
            agents["memory"] = zeros if carried is None else torch.where(started[..., None], zeros, carried)
        assert self.topology is not None  # set by _observe
        # the components of the state reset to, c(s0): what a potential-based shaping reads for the first step
        components = self.task.alive_rewards(self.state, self.task.rewards(self.state, self.topology))
        agents["info"] = {c: v.unsqueeze(-1) for c, v in components.items()}
        if self.privileged:
            agents["privileged"] = self.task.privileged(self.state)
        flags = self._flags(torch.zeros(self.num_envs, dtype=torch.bool, device=self.device))
        agents.update(flags.pop("agents"))
        return self._pack(agents, flags)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((AGENTS, "action"))
        if self.state is None:
            raise RuntimeError("SwarmEnv.step() before reset(): there is no world state to move")
        if self.asynchronous:  # off its ticks an agent repeats its previous action; the step records what was done
            assert self._decides is not None and self._last_action is not None
            actions = torch.where(self._decides, actions, self._last_action)
            tensordict.set((AGENTS, "action"), actions)
            self._last_action = actions
        self.state = self.task.move(self.state, actions, self.generator)
        joined = None
        if self.open_population:
            before = self.state.alive
            self.state = self.task.apply_churn(self.state, self.generator)
            assert before is not None and self.state.alive is not None
            joined = self.state.alive & ~before
        decided = self._decides
        observed = self._observe(joined)
        if self.memory:
            observed["memory"] = self._carry(tensordict, decided, joined)
        assert self.topology is not None  # set by _observe
        components = self.task.alive_rewards(self.state, self.task.rewards(self.state, self.topology))
        reward = cast(torch.Tensor, sum(components.values()))  # one tensor per component, at least one
        flags = self._flags(self.state.step >= self.task.episode_length)
        agents = {
            **observed,
            "reward": reward.unsqueeze(-1),
            "info": {c: v.unsqueeze(-1) for c, v in components.items()},
            **({"privileged": self.task.privileged(self.state)} if self.privileged else {}),
            **flags.pop("agents"),
        }
        return self._pack(agents, flags)

    def _carry(
        self, tensordict: TensorDictBase, decided: torch.Tensor | None, joined: torch.Tensor | None
    ) -> torch.Tensor:
        """The next step's :data:`MEMORY`: the policy's :data:`MEMORY_UPDATE` (zeros if it wrote none: a scripted
        or random policy), the old state where an agent did not decide, zeros for the dead and the joined."""
        new = tensordict.get(MEMORY_UPDATE, None)
        old = tensordict.get(MEMORY, None)
        state = torch.zeros(self.num_envs, self.n_agents, self.memory, device=self.device) if new is None else new
        if decided is not None and old is not None:
            state = torch.where(decided[..., None], state, old)
        alive = cast(WorldState, self.state).alive  # set: _step refuses a step before reset
        if alive is not None:
            keep = alive if joined is None else alive & ~joined
            state = torch.where(keep[..., None], state, 0.0)
        return state.detach()

    def _pack(self, agents: dict, root: dict) -> TensorDict:
        """The step/reset TensorDict from plain tensors (already on the env's device, of the specs' shapes),
        built level by level."""
        agent_shape = torch.Size((self.num_envs, self.n_agents))
        agents = dict(agents)
        agents["info"] = TensorDict(agents["info"], agent_shape, self.device)
        if "privileged" in agents:
            agents["privileged"] = TensorDict(agents["privileged"], agent_shape, self.device)
        root = {AGENTS: TensorDict(agents, agent_shape, self.device), **root}
        return TensorDict(root, self.batch_size, self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(int(seed) if seed is not None else 0)

    # -- introspection for evaluation and recording ---------------------------------------------
    def world_metrics(self) -> dict[str, torch.Tensor]:
        """Distance metrics ``[B]`` of the current state (as the original's exporter defines them)."""
        if self.state is None or self.topology is None:
            raise RuntimeError("SwarmEnv.world_metrics() before reset(): there is no world state")
        return self.task.metrics(self.state, self.topology)

    def state_dict(self, *args, **kwargs) -> dict:
        """World, RNG and aggregate-engine state, so a checkpoint resumes bit-identically."""
        s = self.state
        world: dict | None = None if s is None else {"positions": s.positions, "step": s.step, "extras": dict(s.extras)}
        if s is not None and world is not None and s.alive is not None:
            world["alive"] = s.alive
        out = {"generator": self.generator.get_state(), "engine": self.engine.state_dict(), "world": world}
        if self.clocks is not None:
            out["clocks"] = {**self.clocks.state_dict(), "decides": self._decides, "last_action": self._last_action}
        return out

    def load_state_dict(self, state: dict, *args, **kwargs) -> None:
        self.generator.set_state(state["generator"])
        self.engine.load_state_dict(state["engine"])
        w = state["world"]
        if w is not None:
            alive = w.get("alive")
            self.state = WorldState(
                w["positions"].clone(), w["step"].clone(), dict(w["extras"]), None if alive is None else alive.clone()
            )
            self.topology = self._graph(self.state)
        if "clocks" in state:
            clocks = state["clocks"]
            self.clocks = self._clocks()
            self.clocks.load_state_dict(clocks)
            self._decides, self._last_action = clocks["decides"].clone(), clocks["last_action"].clone()
