"""Assembling an experiment from its configuration: compose, validate, instantiate."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import socket
from collections.abc import Sequence
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from scarlib.config.schema import check_domains, check_required, register_configs

CONFIG_MODULE = "scarlib.conf"


def compose_config(
    overrides: Sequence[str] = (), config_name: str = "config", return_hydra_config: bool = False
) -> DictConfig:
    """Compose scarlib's packaged configuration with Hydra's compose API, whatever Hydra state is global (inside a
    user's own ``@hydra.main`` app too: that app's config is set aside for the call and restored after).
    ``return_hydra_config`` keeps the ``hydra`` node (launcher, sweeper, run directories) in the result.

    Example::

        cfg = compose_config(["task=leader", "experiment=tiny"])
        cfg.task.n_agents      # 8
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    outer = GlobalHydra.instance().hydra  # a user's own @hydra.main app, say: set aside, never composed from
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONFIG_MODULE, version_base=None):
            return compose(config_name=config_name, overrides=list(overrides), return_hydra_config=return_hydra_config)
    finally:
        GlobalHydra.instance().hydra = outer  # initialize_* may have swapped the singleton: look it up again


def to_container(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def _instantiate(node: DictConfig, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate`` that lets the target's own ``ValueError`` (naming the key) through."""
    from hydra.errors import InstantiationException

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, (ValueError, TypeError)):
            raise ValueError(str(err.__cause__)) from None
        raise


def build_task(task_cfg: DictConfig, **overrides: Any):
    """Instantiate a task (validates its numbers before any work)."""
    import_target(task_cfg, "task")  # a user's task that cannot be imported: say so, not a traceback
    return _instantiate(task_cfg, **overrides)


def build_env(
    task_cfg: DictConfig,
    observation_cfg: DictConfig,
    num_envs: int,
    seed: int,
    device: str = "cpu",
    memory: int = 0,
    **task_overrides: Any,
):
    """A :class:`~scarlib.envs.SwarmEnv` from the task and observation config nodes; ``memory``: the floats of
    learned state per agent the env carries for the policy
    (:func:`scarlib.algorithms.base.memory_size` of the model config)."""
    from scarlib.envs.swarm_env import SwarmEnv

    task = build_task(task_cfg, **task_overrides)
    import_target(observation_cfg, "observation")
    observation = _instantiate(observation_cfg)
    return SwarmEnv(task, observation, num_envs=num_envs, seed=seed, device=device, memory=memory)


#: What :func:`build_algorithm` passes an algorithm's constructor besides its config node's keys.
ALGORITHM_INJECTED = ("env", "mode", "model", "device")


def build_algorithm(cfg: DictConfig, env):
    """Instantiate the configured algorithm for ``env``; checks mode support and the model input size."""
    from scarlib.algorithms.base import EnvInfo

    info = EnvInfo.from_env(env)
    expected = cfg.model.get("input_size")
    if expected is not None and expected != info.obs_size:
        raise ValueError(
            f"model.input_size={expected} does not match the observation size {info.obs_size} of "
            f"observation={cfg.observation.name} on task={cfg.task.name}; set model.input_size=null or {info.obs_size}"
        )
    # Partial first: the env info holds specs, which are not config values.
    factory = _instantiate(cfg.algorithm, _partial_=True, _convert_="all")
    values = (info, to_container(cfg.mode), to_container(cfg.model), cfg.device)
    return factory(**dict(zip(ALGORITHM_INJECTED, values, strict=True)))


def import_target(node: DictConfig, key: str) -> Any:
    """The class or function ``node``'s ``_target_`` names, or a ``ValueError`` saying why it cannot be imported."""
    target = str(node.get("_target_"))
    module, _, attribute = target.rpartition(".")
    try:
        return getattr(importlib.import_module(module), attribute)
    except (ImportError, AttributeError, ValueError) as err:
        raise ValueError(
            f"{key}._target_={target} cannot be imported ({type(err).__name__}: {err}); a task or observation "
            "of your own must be importable: put its package on PYTHONPATH or install it"
        ) from None


def _constructor_parameters(target: Any) -> dict[str, inspect.Parameter] | None:
    """Named parameters of ``target``'s constructor, following ``**kwargs`` up the bases (None: anything goes)."""
    inits = (
        [vars(k)["__init__"] for k in target.__mro__ if "__init__" in vars(k)] if inspect.isclass(target) else [target]
    )
    params: dict[str, inspect.Parameter] = {}
    for init in inits:
        if init is object.__init__:
            return params
        forwards = False
        for name, p in inspect.signature(init, eval_str=True).parameters.items():
            if p.kind is p.VAR_KEYWORD:
                forwards = True
            elif p.kind is not p.VAR_POSITIONAL and name != "self":
                params.setdefault(name, p)
        if not forwards:
            return params
    return None


def constructor_mismatch(node: DictConfig, key: str, injected: Sequence[str] = ()) -> str | None:
    """What keeps ``node`` from building its ``_target_`` here, by the constructor's signature: the keys it has that
    the constructor does not take and the required parameters it lacks (``injected``: those the caller passes);
    ``None`` when they agree. A saved config from another version of scarlib is refused on this, before building.

    Example::

        constructor_mismatch(OmegaConf.create({"_target_": "scarlib.tasks.flocking.Flocking"}), "task")
        # 'task: missing n_agents, k, ...'
    """
    params = _constructor_parameters(import_target(node, key))
    if params is None:
        return None
    given = {str(name) for name in node if not str(name).startswith("_")} | set(injected)
    unexpected = sorted(given - params.keys())
    missing = [n for n, p in params.items() if p.default is p.empty and n not in given]
    parts = [f"unknown {', '.join(unexpected)}"] * bool(unexpected) + [f"missing {', '.join(missing)}"] * bool(missing)
    return f"{key}: {'; '.join(parts)}" if parts else None


def saved_config_mismatch(cfg: DictConfig) -> list[str]:
    """:func:`constructor_mismatch` of the task, observation and algorithm nodes of a saved config: what keeps it
    from building here (a config another version of scarlib wrote); empty when it builds."""
    nodes = (
        (cfg.task, "task", ()),
        (cfg.observation, "observation", ()),
        (cfg.algorithm, "algorithm", ALGORITHM_INJECTED),
    )
    return [m for node, key, injected in nodes if (m := constructor_mismatch(node, key, injected))]


_SIMPLE_TYPES = {int: (int,), float: (int, float), bool: (bool,), str: (str,)}


def check_constructor_keys(node: DictConfig, key: str) -> None:
    """Every key of ``node`` must be a parameter of its ``_target_``'s constructor, of the annotated simple type.

    The check behind open schemas (``/schema_task@_here_``): a user's task declares its own keys in its
    constructor, and a typo in its YAML or on the command line fails here, before any work starts.

    Example::

        check_constructor_keys(OmegaConf.create({"_target_": "scarlib.tasks.flocking.Flocking", "n_agnets": 5}),
                               "task")   # ValueError: task.n_agnets is not a key of ...; allowed keys: ...
    """
    params = _constructor_parameters(import_target(node, key))
    if params is None:
        return
    for name in node:
        if str(name).startswith("_"):
            continue
        if name not in params:
            raise ValueError(
                f"{key}.{name!s} is not a key of {key}={node.get('name', '?')} ({node.get('_target_')}); "
                f"allowed keys: {', '.join(sorted(params))}"
            )
        expected, value = params[str(name)].annotation, node[name]
        if (
            expected in _SIMPLE_TYPES
            and value is not None
            and (not isinstance(value, _SIMPLE_TYPES[expected]) or (expected is not bool and isinstance(value, bool)))
        ):
            raise ValueError(f"{key}.{name}={value!r} is not valid; allowed values: a {expected.__name__}")


def check_ray_address(address: str | None, timeout_s: float = 5.0) -> None:
    """Fail naming ``trainer.ray_address`` unless it is null, ``auto`` or a ``HOST:PORT`` that takes connections
    (Ray itself would retry an unreachable address for minutes)."""
    if address is None or address == "auto":
        return
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"trainer.ray_address={address!r} is not valid; allowed values: null, auto, HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise ValueError(
            f"trainer.ray_address={address}: no Ray cluster answers there ({err.strerror or err}); start one with "
            "`ray start --head --port=PORT`, or set trainer.ray_address=null for a Ray started for the run"
        ) from None


def validate_config(cfg: DictConfig) -> None:
    """Every value against its schema's domain, then checks that span groups, before any work starts."""
    check_required(
        cfg,
        "set it in its group's YAML or on the command line (a task of your own: extend "
        "/task_common@_here_ for the common task keys)",
    )
    check_domains(cfg)
    for key in ("task", "observation"):  # open schemas: keys of a user's own are checked by the constructor
        check_constructor_keys(cfg[key], key)
    from scarlib.logging.sinks import check_loggers

    check_loggers(cfg.logger)  # a missing backend package: one line naming the extra, before any work
    allowed_devices = ("cpu", "cuda")
    if str(cfg.device).split(":")[0] not in allowed_devices:
        raise ValueError(f"device={cfg.device!r} is not valid; allowed values: cpu, cuda, cuda:<index>")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device} was asked for but CUDA is not available; use device=cpu")
    t = cfg.trainer
    if t.num_envs % t.collector_workers:
        raise ValueError(
            f"trainer.num_envs={t.num_envs} must be a multiple of trainer.collector_workers={t.collector_workers} "
            "(each worker steps the same number of environments)"
        )
    if t.collector_backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise ValueError("trainer.collector_backend=ray needs Ray: pip install 'scarlib[distributed]'")
        check_ray_address(t.ray_address)
    elif t.ray_address is not None:
        raise ValueError(
            f"trainer.ray_address={t.ray_address} is used only with trainer.collector_backend=ray "
            f"(got collector_backend={t.collector_backend}); set both, or leave ray_address null"
        )
    if t.frames_per_batch % t.num_envs:
        raise ValueError(
            f"trainer.frames_per_batch={t.frames_per_batch} must be a multiple of trainer.num_envs={t.num_envs}"
        )
    if cfg.mode.get("gossip") is not None and t.collector_workers > 1:
        raise ValueError(
            f"mode={cfg.mode.name} gossips between the trainer's own environments, which do not step when "
            f"trainer.collector_workers={t.collector_workers} collect; allowed with it: trainer.collector_workers=1"
        )
    from scarlib.config.budget import check_memory

    check_memory(cfg)  # before any allocation
