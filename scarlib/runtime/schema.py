"""Structured-config schemas: every YAML group is backed by a dataclass in Hydra's ConfigStore.

A typo (``algorithm.lrr=1``) or a wrong type fails at load with Hydra's own message naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING


# -- task ----------------------------------------------------------------------------------------
@dataclass
class TaskConfig:
    _target_: str = MISSING
    name: str = MISSING
    n_agents: int = 50
    k: int = 5
    delta: float = 0.2
    step_size: float = 0.05
    spawn_half_side: float = 5.0  # half side at spawn_reference_n agents; grows with sqrt(N)
    spawn_reference_n: int = 50
    episode_length: int = 100
    collision_floor: float = -10.0  # lower bound of the 2·ln(d/δ) collision term


@dataclass
class FlockingConfig(TaskConfig):
    _target_: str = "scarlib.tasks.flocking.Flocking"
    name: str = "flocking"
    cohesion_weight: float = 1.0
    collision_weight: float = 1.0


@dataclass
class LeaderConfig(TaskConfig):
    _target_: str = "scarlib.tasks.leader.FollowTheLeader"
    name: str = "leader"
    leader_moves: bool = False
    change_every: int = 10  # h: steps between the moving leader's direction changes
    leader_step_size: float | None = None
    collision_weight: float = 1.0
    leader_distance_weight: float = 1.0


# -- observation ---------------------------------------------------------------------------------
@dataclass
class ObservationConfig:
    _target_: str = "scarlib.envs.observation.Observation"
    name: str = MISSING
    program: str = MISSING  # dotted path of the aggregate program
    rounds_per_step: int = 1
    requires: list[str] = field(default_factory=list)  # sensors the program reads


# -- model / mode --------------------------------------------------------------------------------
@dataclass
class ModelConfig:
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "relu"
    input_size: int | None = None  # None: taken from the observation spec


@dataclass
class ModeConfig:
    name: str = MISSING
    share_params: bool = MISSING  # one homogeneous policy (ctde) or one parameter set per agent (dtde)


# -- algorithms ----------------------------------------------------------------------------------
@dataclass
class AlgorithmConfig:
    _target_: str = MISSING
    name: str = MISSING
    lr: float = 5e-4
    gamma: float = 0.9
    optimizer: str = "rmsprop"
    max_grad_norm: float = 1.0
    max_updates_per_iteration: int | None = None  # caps optimizer steps per iteration (quick checks)


@dataclass
class DQNConfig(AlgorithmConfig):
    """Modern defaults; ``algorithm=dqn_original`` restores the original's hyper-parameters."""

    _target_: str = "scarlib.algorithms.dqn.DQN"
    name: str = "dqn"
    lr: float = 1e-3
    optimizer: str = "adam"
    batch_size: int = 64  # frames per minibatch (each frame holds all N agents' transitions)
    buffer_size: int = 20_000  # frames
    updates_per_iteration: int = 100
    loss_function: str = "smooth_l1"
    double_dqn: bool = True
    target_update: str = "hard"  # hard | soft
    target_update_interval: int = 100  # optimizer steps between hard syncs
    tau: float = 0.005  # soft-update rate
    eps_init: float = 0.9
    eps_end: float = 0.05
    eps_anneal_iterations: int = 40  # linear decay from eps_init to eps_end over this many iterations
    clip_mode: str = "value"  # value | norm


@dataclass
class VDNConfig(DQNConfig):
    _target_: str = "scarlib.algorithms.vdn.VDN"
    name: str = "vdn"
    double_dqn: bool = False  # QMixerLoss has no double-Q variant


@dataclass
class PPOConfig(AlgorithmConfig):
    _target_: str = "scarlib.algorithms.ppo.PPO"
    name: str = "ppo"
    lr: float = 3e-4
    gamma: float = 0.99
    optimizer: str = "adam"
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 1.0
    epochs: int = 4
    minibatch_size: int = 100  # frames
    critic: str = "local"  # local (IPPO) | centralized (MAPPO)
    normalize_advantage: bool = True
    loss_critic_type: str = "smooth_l1"  # l1 | l2 | smooth_l1


# -- trainer budget (set by experiment presets) --------------------------------------------------
@dataclass
class TrainerConfig:
    iterations: int = 60
    num_envs: int = 8
    frames_per_batch: int = 800  # env frames per iteration (one frame = one step of one env, all agents)
    eval_every: int = 20  # iterations; 0 disables periodic evaluation
    eval_envs: int = 4
    eval_seed: int = 12345
    eval_steps: int | None = None  # None: the task's episode length
    checkpoint_every: int = 20
    keep_checkpoints: int = 3
    record_eval: bool = True


@dataclass
class Config:
    task: Any = MISSING
    observation: Any = MISSING
    algorithm: Any = MISSING
    mode: Any = MISSING
    model: Any = MISSING
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # torch intra-op threads; 0 = one per core
    progress: bool = True
    logger: list[str] = field(default_factory=lambda: ["csv", "tensorboard"])
    resume: str | None = None


def register_configs() -> None:
    """Register every schema; YAML files extend them via their defaults list."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="task", name="base_task", node=TaskConfig)  # for users' own tasks
    cs.store(group="task", name="base_flocking", node=FlockingConfig)
    cs.store(group="task", name="base_leader", node=LeaderConfig)
    cs.store(group="observation", name="base_observation", node=ObservationConfig)
    cs.store(group="model", name="base_model", node=ModelConfig)
    cs.store(group="mode", name="base_mode", node=ModeConfig)
    cs.store(group="algorithm", name="base_dqn", node=DQNConfig)
    cs.store(group="algorithm", name="base_vdn", node=VDNConfig)
    cs.store(group="algorithm", name="base_ppo", node=PPOConfig)
