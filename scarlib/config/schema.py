"""Structured-config schemas: every YAML group is backed by a dataclass in Hydra's ConfigStore.

A value is written once: the schema declares each key's type and domain, the YAML files set the values (a
training schema has no defaults but the class it configures; the commands' schemas hold their own defaults, their
YAML files only Hydra's settings).

A typo (``algorithm.lrr=1``) or a wrong type fails at load with Hydra's own message naming the key. Each field's
value domain (range or closed choice) is declared with :mod:`scarlib.fields` (:func:`~scarlib.fields.ranged`,
:func:`~scarlib.fields.one_of`), and :func:`~scarlib.fields.check_domains` enforces them before any work starts.
The schemas live here, not beside their classes, so that ``--help`` and a refused option answer without importing
torch (the task and algorithm modules do).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from scarlib.fields import INF, MAX_SEED, check_domains, check_required, identifier, one_of, positive, ranged
from scarlib.logging.sinks import LOGGER_NAMES

__all__ = ["SCHEMAS", "register_configs", "check_domains", "check_required"]

#: Closed choices; the modules that map these names to classes test that they agree.
OPTIMIZER_NAMES = ("adam", "rmsprop", "sgd")
ACTIVATION_NAMES = ("relu", "tanh", "elu", "gelu", "silu", "leaky_relu")


# -- task ----------------------------------------------------------------------------------------
@dataclass
class TaskConfig:
    _target_: str = MISSING
    name: str = identifier(MISSING)
    n_agents: int = ranged(MISSING, 1)
    k: int = ranged(MISSING, 1)
    delta: float = positive()
    step_size: float = positive()
    spawn_half_side: float = positive()  # half side at spawn_reference_n agents; grows with sqrt(N)
    spawn_reference_n: int = ranged(MISSING, 1)
    episode_length: int = ranged(MISSING, 1)
    collision_floor: float = ranged(MISSING, -INF, 0, high_open=True)  # lower bound of the 2·ln(d/δ) collision term
    contact_penalty: float = ranged(MISSING, 0)  # subtracted from the collision term while closer than δ/2
    # churn (open populations; scarlib.envs.task.Churn): n_agents is the maximum population, dead agents are slots
    initial_alive_fraction: float = ranged(MISSING, 0, 1, low_open=True)  # share of the slots alive at spawn
    fail_at_step: int | None = ranged(MISSING, 1)  # the step at which fail_fraction of the alive agents die
    fail_fraction: float = ranged(MISSING, 0, 1, high_open=True)  # share of the alive agents dying at fail_at_step
    fail_rate: float = ranged(MISSING, 0, 1, high_open=True)  # per alive agent and step: probability of dying
    join_rate: float = ranged(MISSING, 0, 1)  # per dead slot and step: probability of coming back near the swarm
    join_at_step: int | None = ranged(MISSING, 1)  # the step at which join_count dead slots come back
    join_count: int = ranged(MISSING, 0)


@dataclass
class FlockingConfig(TaskConfig):
    _target_: str = "scarlib.tasks.flocking.Flocking"
    name: str = identifier("flocking")
    cohesion_weight: float = ranged(MISSING, 0)
    collision_weight: float = ranged(MISSING, 0)


@dataclass
class LeaderConfig(TaskConfig):
    _target_: str = "scarlib.tasks.leader.FollowTheLeader"
    name: str = identifier("leader")
    leader_moves: bool = MISSING
    change_every: int = ranged(MISSING, 1)  # h: steps between the moving leader's direction changes
    leader_step_size: float | None = positive()
    train_spawn_scale: float = ranged(MISSING, 1)  # training worlds: spawn square scaled by U[1, this]
    train_leader_scale: float = ranged(MISSING, 1)  # training worlds: the leader's position scaled by U[1, this]
    collision_weight: float = ranged(MISSING, 0)
    leader_distance_weight: float = ranged(MISSING, 0)


# -- observation ---------------------------------------------------------------------------------
@dataclass
class ObservationConfig:
    _target_: str = "scarlib.envs.observation.Observation"
    name: str = identifier(MISSING)
    program: str = MISSING  # dotted path of the aggregate program
    rounds_per_step: int = ranged(MISSING, 1)
    requires: list[str] = MISSING  # sensors the program reads
    # the engine's runtime (docs/asynchrony.md; values in conf/observation_common.yaml, lock-step and perfect)
    clock_period: int = ranged(MISSING, 1)  # engine rounds between a device's firings
    clock_jitter: int = ranged(MISSING, 0)  # each interval is the period plus U{-jitter..jitter} (at least 1)
    fire_prob: float = ranged(MISSING, 0, 1, low_open=True)  # probability that a device fires at its tick
    message_loss: float = ranged(MISSING, 0, 1, high_open=True)  # probability that a link's message of a round is lost
    message_delay: int = ranged(MISSING, 0)  # rounds a message is late
    message_max_age: int | None = ranged(MISSING, 1)  # rounds a received value is used; null: until replaced


# -- model / mode --------------------------------------------------------------------------------
@dataclass
class ModelConfig:
    hidden: list[int] = ranged(MISSING, low=1)  # each layer's width
    activation: str = one_of(MISSING, *ACTIVATION_NAMES)
    input_size: int | None = ranged(MISSING, 1)  # None: taken from the observation spec


@dataclass
class CommModelConfig(ModelConfig):
    """``model=comm``: learned communication (scarlib.algorithms.comm.CommNet); ``hidden`` is the encoder's widths."""

    name: str = one_of(MISSING, "comm")
    message_dim: int = ranged(MISSING, 1)  # floats each agent sends its neighbours per round
    rounds: int = ranged(MISSING, 1)  # message exchanges per env step
    aggregate: str = one_of(MISSING, "mean", "max", "attention")  # the fold over the received messages
    relative: bool = MISSING  # combine each received message with the vector to its sender
    memory: int = ranged(MISSING, 0)  # floats of learned state each agent keeps between steps (a learned rep)
    gradients: int = ranged(MISSING, 0)  # learned distance_to channels (learned source and link metric)
    gradient_rounds: int | None = ranged(MISSING, 1)  # relaxations of the learned gradients per step; None: rounds
    gradient_temperature: float | None = ranged(MISSING, 0, low_open=True)  # their softmin's; None: exact min
    predict: list[str] = MISSING  # the task's privileged fields the messages learn to predict
    predict_weight: float = ranged(MISSING, 0, low_open=True)  # that auxiliary loss's weight


@dataclass
class ModeConfig:
    name: str = identifier(MISSING)
    share_params: bool = MISSING  # one homogeneous policy (ctde) or one parameter set per agent (dtde)
    gossip: Any = None  # federated modes only: the parameter-gossip callback (GossipConfig)


@dataclass
class GossipConfig:
    _target_: str = "scarlib.train.federated.Gossip"
    every: int = ranged(MISSING, 0)  # training iterations between exchanges; 0 never gossips (= dtde)
    mixing: float = ranged(MISSING, 0, 1, low_open=True)  # step toward the neighbours' Metropolis average
    k: int | None = ranged(MISSING, 1)  # gossip graph's k (symmetrised k-NN of env 0); None: the task's k
    common_init: bool = MISSING  # every agent starts from agent 0's parameters (one common model, as FedAvg)


@dataclass
class FederatedModeConfig(ModeConfig):
    gossip: GossipConfig = field(default_factory=GossipConfig)


# -- algorithms ----------------------------------------------------------------------------------
@dataclass
class AlgorithmConfig:
    _target_: str = MISSING
    name: str = identifier(MISSING)
    lr: float = positive()
    # linear decay of the learning rate from lr to lr_end over this many iterations (0: constant; null lr_end: lr)
    lr_anneal_iterations: int = ranged(MISSING, 0)
    lr_end: float | None = ranged(MISSING, 0)
    gamma: float = ranged(MISSING, 0, 1)
    # reward components (the task's names) learned through potential-based shaping: (c(s') - c(s)) / (1 - gamma)
    # in place of c(s'); the same optimal policy, smaller Q-values (see Algorithm.learning_reward)
    shaped_components: list[str] = MISSING
    optimizer: str = one_of(MISSING, *OPTIMIZER_NAMES)
    # clipping threshold of the gradients: of their global norm (clip_mode=norm), or of each value (clip_mode=value,
    # the original's); 0 turns clipping off
    # frames per minibatch (a frame holds all N agents' transitions of one env step), for every algorithm
    minibatch_size: int = ranged(MISSING, 1)
    grad_clip: float = ranged(MISSING, 0)
    max_updates_per_iteration: int | None = ranged(MISSING, 1)  # caps optimizer steps per iteration (quick checks)


@dataclass
class DQNConfig(AlgorithmConfig):
    """Values in ``conf/algorithm/dqn.yaml``; ``algorithm=dqn_original`` has the original's hyper-parameters."""

    _target_: str = "scarlib.algorithms.dqn.DQN"
    name: str = identifier("dqn")
    buffer_size: int = ranged(MISSING, 1)  # frames
    updates_per_iteration: int = ranged(MISSING, 1)
    loss_function: str = one_of(MISSING, "l1", "l2", "smooth_l1")
    double_dqn: bool = MISSING
    target_update: str = one_of(MISSING, "hard", "soft")
    target_update_interval: int = ranged(MISSING, 1)  # optimizer steps between hard syncs
    tau: float = ranged(MISSING, 0, 1, low_open=True)  # soft-update rate
    eps_init: float = ranged(MISSING, 0, 1)
    eps_end: float = ranged(MISSING, 0, 1)
    eps_anneal_iterations: int = ranged(MISSING, 0)  # linear decay from eps_init to eps_end over this many iterations
    clip_mode: str = one_of(MISSING, "value", "norm")
    # the greedy policy averages the online network's weights from this iteration on (null: the online network)
    average_from_iteration: int | None = ranged(MISSING, 1)
    dueling: bool = MISSING  # Q = V + A - mean(A) from a value and one advantage per action
    n_steps: int = ranged(MISSING, 1)  # rewards each target sums before it bootstraps (1: one-step Q-learning)


@dataclass
class VDNConfig(DQNConfig):
    _target_: str = "scarlib.algorithms.vdn.VDN"
    name: str = identifier("vdn")
    double_dqn: bool = MISSING  # QMixerLoss has no double-Q variant
    mixer: str = one_of(MISSING, "team", "neighbourhood")  # team: textbook Σ over all N; neighbourhood: per agent


@dataclass
class PPOConfig(AlgorithmConfig):
    _target_: str = "scarlib.algorithms.ppo.PPO"
    name: str = identifier("ppo")
    lmbda: float = ranged(MISSING, 0, 1)
    clip_epsilon: float = positive()
    entropy_coef: float = ranged(MISSING, 0)
    critic_coef: float = ranged(MISSING, 0)
    epochs: int = ranged(MISSING, 1)
    critic: str = one_of(MISSING, "local", "centralized")  # local (IPPO) | centralized (MAPPO)
    normalize_advantage: bool = MISSING
    loss_critic_type: str = one_of(MISSING, "l1", "l2", "smooth_l1")


# -- trainer budget (set by experiment presets) --------------------------------------------------
@dataclass
class TrainerConfig:
    iterations: int = ranged(MISSING, 1)
    num_envs: int = ranged(MISSING, 1)
    frames_per_batch: int = ranged(MISSING, 1)  # env frames per iteration (one frame = one step of one env, all agents)
    eval_every: int = ranged(MISSING, 0)  # iterations; 0 disables periodic evaluation
    eval_envs: int = ranged(MISSING, 1)
    eval_seed: int = ranged(MISSING, 0, MAX_SEED)
    eval_steps: int | None = ranged(MISSING, 1)  # None: the task's episode length
    checkpoint_every: int = ranged(MISSING, 0)  # iterations; 0: only at the end
    keep_checkpoints: int = ranged(MISSING, 1)
    record_eval: bool = MISSING
    # processes that collect (TorchRL's MultiSyncCollector; each steps num_envs / collector_workers envs); 1: in
    # this process. With more, runs stay reproducible run to run but differ from a one-worker run, and a resume
    # restarts the workers' episodes (see the README).
    collector_workers: int = ranged(MISSING, 1)
    # where more than one worker runs (scarlib.train.collection): multiprocessing (one process each, this
    # machine) or ray (one Ray actor each, on the cluster at ray_address; ray also runs a single worker)
    collector_backend: str = one_of(MISSING, "multiprocessing", "ray")
    ray_address: str | None = MISSING  # collector_backend=ray: HOST:PORT or auto; null: a Ray started for the run


@dataclass
class Config:
    task: Any = MISSING
    observation: Any = MISSING
    algorithm: Any = MISSING
    mode: Any = MISSING
    model: Any = MISSING
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    seed: int = ranged(MISSING, 0, MAX_SEED)
    device: str = MISSING
    threads: int = ranged(MISSING, 0)  # torch intra-op threads; 0 = one per core
    progress: bool = MISSING
    logger: list[str] = one_of(MISSING, *LOGGER_NAMES)
    live: bool = MISSING  # serve the recording channels to the Foxglove app while the run goes on
    live_port: int = ranged(MISSING, 0, 65535)  # 0: any free port (logged)
    live_max_clients: int = ranged(MISSING, 1)  # more are refused (HTTP 503); a client that stops reading is dropped
    resume: str | None = None  # a run directory or checkpoint to continue (a command-line setting)


#: Schema nodes, stored outside every config group so that they are not options (``--help`` does not list them and
#: ``algorithm=schema_dqn`` is not a choice): a group's YAML extends one with ``- /schema_dqn@_here_``.
SCHEMAS: dict[str, type] = {}
#: Open schemas: their keys are typed and checked, and a user's task or observation may add keys of its own, which
#: :func:`scarlib.config.build.check_constructor_keys` checks against the target's constructor before any work.
OPEN_SCHEMAS = ("schema_task", "schema_observation")


def register_configs() -> None:
    """Register the primary config and every schema; YAML files extend them via their defaults list."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for name, schema in SCHEMAS.items():
        node = OmegaConf.structured(schema)
        if name in OPEN_SCHEMAS:
            OmegaConf.set_struct(node, False)
        cs.store(name=name, node=node)


@dataclass
class TeamsConfig(TaskConfig):
    """``task=teams``: leaders by S (grain), partitions by G, every step (scarlib.tasks.teams)."""

    _target_: str = "scarlib.tasks.teams.Teams"
    name: str = identifier("teams")
    grain: float = positive()  # g: shortest-path distance between leaders is >= g
    structure_rounds: int = ranged(MISSING, 1)  # structure-program rounds per env step
    spawn_rounds: int = ranged(MISSING, 1)  # structure-program rounds at spawn
    collision_weight: float = ranged(MISSING, 0)
    leader_distance_weight: float = ranged(MISSING, 0)


@dataclass
class CoverageConfig(TaskConfig):
    """``task=coverage``: spread around a base, stay linked to it; the linked count by G, C (scarlib.tasks.coverage)."""

    _target_: str = "scarlib.tasks.coverage.Coverage"
    name: str = identifier("coverage")
    spawn_half_side: float = positive()
    comm_range: float = positive()  # r: devices within r are linked
    max_hops: int = ranged(MISSING, 1)  # routes to the base longer than this count as cut off
    structure_rounds: int = ranged(MISSING, 1)  # structure-program rounds per env step
    spawn_rounds: int = ranged(MISSING, 1)  # structure-program rounds at spawn
    spread_weight: float = ranged(MISSING, 0)
    connectivity_weight: float = ranged(MISSING, 0)


# -- commands other than training -----------------------------------------------------------------
@dataclass
class EvalConfig:
    """``scarlib-eval``: a run's greedy policy at several N over many seeds, with the task's baselines."""

    run_dir: str = MISSING  # a run directory (checkpoints/last.pt), or a sweep directory: each of its runs
    n_agents: Any = None  # N or [N, ...]; None: [50, 100, 200] for a shared (ctde) policy, the run's own N for dtde
    seeds: int = ranged(16, 1)  # layouts per N, one batched environment each
    steps: int = ranged(100, 1)
    render: bool = False  # per-N episode GIF and first/last frames
    record: bool = True  # recordings/eval_n<N>.mcap
    baselines: bool = True  # random, stand_still and the task's heuristic
    env_seed: int = ranged(0, 0, MAX_SEED)  # generator of the layouts
    device: str = "cpu"
    live: bool = False  # serve the recordings' channels to the Foxglove app while evaluating
    live_port: int = ranged(8765, 0, 65535)  # 0: any free port
    live_max_clients: int = ranged(8, 1)  # more are refused (HTTP 503)
    # resilience (scarlib.evaluate.resilience): perturbations of the evaluation world; eval.json then reports the
    # re-convergence of the task's main metric after kill_step (or add_step)
    kill_fraction: float = ranged(0.0, 0, 1, high_open=True)  # share of the alive agents killed at kill_step
    kill_step: int | None = ranged(None, 1)
    add_agents: int = ranged(0, 0)  # agents that join at add_step (slots killed before, or left empty at spawn)
    add_step: int | None = ranged(None, 1)  # None: kill_step (without a kill), else after it is required
    message_loss: float | None = ranged(None, 0, 1, high_open=True)  # the channel's loss; None: as trained
    clock_jitter: int | None = ranged(None, 0)  # the devices' clock jitter in rounds; None: as trained


@dataclass
class ReportConfig:
    """``scarlib-report``: report.md/report.json/marl_eval.json over a run or a sweep."""

    path: str = MISSING  # a run directory, a Hydra multirun directory, or a directory of runs
    out: str | None = None  # where to write (default: path)


@dataclass
class BenchConfig:
    """``scarlib-bench``: throughput of the aggregate engine, the env, or end-to-end training."""

    what: str = one_of("train", "aggregate", "env", "model", "train")  # also the first argument: scarlib-bench env
    task: str = "flocking"  # env, train
    n_agents: int = ranged(50, 1)  # env, train (aggregate: devices)
    sweep_n: list[int] | None = ranged(None, 1)  # env, model: one line per N
    num_envs: int = ranged(8, 1)  # environments in the batch
    steps: int = ranged(200, 1)  # env steps / aggregate rounds, timed
    algorithm: str = "dqn"  # train
    mode: str = "ctde"  # train
    frames_per_batch: int | None = ranged(None, 1)  # train; None: the preset's
    hidden: list[int] | None = ranged(None, 1)  # train: e.g. [256,256]
    iterations: int = ranged(5, 1)  # train (the first is left out of the timing)
    overrides: list[str] = field(default_factory=list)  # train: more scarlib-train overrides
    json: bool = False  # one JSON object per line instead of key=value
    threads: int = ranged(0, 0)  # torch intra-op threads; 0 = one per core


SCHEMAS.update(
    {
        "schema_eval": EvalConfig,
        "schema_bench": BenchConfig,
        "schema_report": ReportConfig,
        "schema_task": TaskConfig,  # for users' own tasks (open: they may add keys of their own)
        "schema_flocking": FlockingConfig,
        "schema_leader": LeaderConfig,
        "schema_teams": TeamsConfig,
        "schema_coverage": CoverageConfig,
        "schema_observation": ObservationConfig,  # for built-in and users' own observations (open too)
        "schema_model": ModelConfig,
        "schema_comm": CommModelConfig,
        "schema_mode": ModeConfig,
        "schema_federated": FederatedModeConfig,
        "schema_dqn": DQNConfig,
        "schema_vdn": VDNConfig,
        "schema_ppo": PPOConfig,
    }
)
