"""``scarlib-bench``: throughput of the aggregate engine, the env and end-to-end training and evaluation, and the
memory of a policy network's forward/backward (every benchmark's home).

Each benchmark prints one line per measurement: ``key=value`` pairs, or one JSON object with ``json=true``.
"""

from __future__ import annotations

import json
import resource
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from scarlib.train.callbacks import TrainerCallback

if TYPE_CHECKING:
    pass


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class BenchArgumentError(ValueError):
    """A benchmark setting that cannot run (the message names the option and what is allowed)."""


#: Config keys of scarlib-train that the bench's options set, to name the option in an error about the key.
_OPTION_OF_KEY = {
    "task.n_agents": "n_agents",
    "trainer.num_envs": "num_envs",
    "num_envs": "num_envs",
    "trainer.frames_per_batch": "frames_per_batch",
    "trainer.iterations": "iterations",
    "model.hidden": "hidden",
    "'algorithm": "algorithm",
    "algorithm=": "algorithm",
    "'mode": "mode",
    "mode=": "mode",
    "'task": "task",
    "task=": "task",
}


def _config_error(err: BaseException) -> str:
    """One line: the option(s) the error is about, then the error (Hydra's search-path listing left out)."""
    text = " ".join(str(err).split("Config search path")[0].split())
    options = sorted({opt for key, opt in _OPTION_OF_KEY.items() if key in text})
    return f"{', '.join(options)}: {text}" if options else text


def bench_gradient(
    n: int = 1000, num_envs: int = 64, rounds: int = 100, k: int = 5, warmup: int = 10
) -> dict[str, Any]:
    """Time ``rounds`` gradient rounds of the aggregate engine (kNN topology built once, random positions, fixed
    seed); sets nothing global.

    Example::

        bench_gradient(n=1000, num_envs=64)["device_rounds_per_s"]   # devices x rounds per second
    """
    from scarlib.aggregate.engine import AggregateEngine
    from scarlib.aggregate.lib import distance_to
    from scarlib.aggregate.primitives import sense
    from scarlib.aggregate.topology import knn

    gen = torch.Generator().manual_seed(0)
    positions = torch.rand(num_envs, n, 2, generator=gen) * (n**0.5 / 10)
    topo = knn(positions, k=k)
    sensors = {"source": torch.arange(n).expand(num_envs, n) == 0}
    engine = AggregateEngine(lambda: distance_to(sense("source")), num_envs, n)
    engine.step(topo, sensors, rounds=warmup)
    start = time.perf_counter()
    engine.step(topo, sensors, rounds=rounds)
    elapsed = time.perf_counter() - start
    return {
        "bench": "aggregate",
        "n_agents": n,
        "num_envs": num_envs,
        "rounds": rounds,
        "k": k,
        "device_rounds_per_s": num_envs * n * rounds / elapsed,
        "round_ms": 1000.0 * elapsed / rounds,
    }


#: The overrides ``scarlib-bench env`` takes (``overrides=[...]``): the env's own config groups.
ENV_OVERRIDE_PREFIXES = ("task.", "observation.", "observation=")


def _env_overrides(overrides: Sequence[str]) -> list[str]:
    """``overrides``, checked to set only task / observation keys (the env bench builds nothing else)."""
    out = [str(o) for o in overrides]
    for o in out:
        if not o.startswith(ENV_OVERRIDE_PREFIXES):
            raise BenchArgumentError(
                f"overrides: env takes task.<key>=..., observation.<key>=... or observation=<name> (got {o!r})"
            )
    return out


def _make_env(task: str, n_agents: int, num_envs: int, seed: int, overrides: Sequence[str]) -> Any:
    """``make_env(task, ...)`` with scarlib-train's ``task.`` / ``observation.`` overrides on top (checked at load)."""
    from scarlib.config.build import build_env, compose_config
    from scarlib.fields import check_domains

    cfg = compose_config([f"task={task}", f"task.n_agents={n_agents}", *overrides])
    check_domains(cfg)
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed)


def bench_env(
    task: str = "flocking",
    n_agents: int = 50,
    num_envs: int = 64,
    steps: int = 200,
    warmup: int = 10,
    seed: int = 0,
    overrides: Sequence[str] = (),
) -> dict[str, Any]:
    """Random-action agent-steps/s of ``SwarmEnv.step`` (world + knn + observation program + reward).

    ``overrides``: ``task.`` / ``observation.`` keys (churn, clocks, a lossy channel: docs/asynchrony.md); the
    row then names them and says what the timed steps had: ``alive_fraction`` (open populations: the mean share
    of alive agents) and ``decides_fraction`` (clocks: the mean share of agents that decided).

    Example::

        bench_env("flocking", 100, 16, overrides=["task.fail_at_step=50", "task.fail_fraction=0.2"])["alive_fraction"]
    """
    from torchrl.envs.utils import step_mdp

    try:
        env = _make_env(task, n_agents, num_envs, seed, _env_overrides(overrides))
    except BenchArgumentError:
        raise
    except Exception as err:  # noqa: BLE001 - an unknown task (Hydra) or a value the task refuses
        raise BenchArgumentError(_config_error(err)) from err
    gen = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, env.task.n_actions, (steps + warmup, num_envs, n_agents), generator=gen)
    seen = {"alive": torch.zeros(()), "decides": torch.zeros(())}  # summed over the timed steps (no sync per step)
    td = env.reset()
    for i in range(steps + warmup):
        if i == warmup:
            start = time.perf_counter()
        td.set(("agents", "action"), actions[i])
        td = step_mdp(env.step(td))
        if i >= warmup:
            for key in ("alive", "decides") if overrides else ():
                if (flag := td.get(("agents", key), None)) is not None:
                    seen[key] = seen[key] + flag.sum()
        if bool(td.get("done").any()):
            td = env.reset()
    elapsed = time.perf_counter() - start
    result: dict[str, Any] = {
        "bench": "env",
        "task": task,
        "n_agents": n_agents,
        "num_envs": num_envs,
        "steps": steps,
        "agent_steps_per_s": steps * num_envs * n_agents / elapsed,
        "step_ms": 1e3 * elapsed / steps,
        "peak_rss_mb": peak_rss_mb(),
    }
    if overrides:
        result["overrides"] = ",".join(overrides)
        if env.open_population:
            result["alive_fraction"] = float(seen["alive"]) / (steps * num_envs * n_agents)
        if env.asynchronous:
            result["decides_fraction"] = float(seen["decides"]) / (steps * num_envs * n_agents)
    return result


def _train_config(
    algorithm: str,
    mode: str,
    task: str,
    n_agents: int,
    num_envs: int,
    frames_per_batch: int | None,
    hidden: Sequence[int] | None,
    iterations: int,
    extra: Sequence[str],
) -> Any:
    """The training config a bench run times: no evaluation, no checkpoints, the CSV logger only."""
    from scarlib.config.build import compose_config

    overrides = [
        f"algorithm={algorithm}",
        f"mode={mode}",
        f"task={task}",
        f"task.n_agents={n_agents}",
        f"trainer.num_envs={num_envs}",
        f"trainer.iterations={iterations}",
        f"trainer.eval_envs={num_envs}",  # the timed greedy rollout runs the training batch
        "trainer.eval_every=0",
        "trainer.checkpoint_every=0",
        "logger=[csv]",
        "progress=false",
    ]
    if frames_per_batch:
        overrides.append(f"trainer.frames_per_batch={frames_per_batch}")
    if hidden:
        overrides.append(f"model.hidden=[{','.join(str(h) for h in hidden)}]")
    try:
        return compose_config([*overrides, *extra])
    except Exception as err:  # noqa: BLE001 - Hydra/OmegaConf composition errors have many types
        raise BenchArgumentError(_config_error(err)) from err


def bench_train(
    algorithm: str = "dqn",
    mode: str = "ctde",
    task: str = "flocking",
    n_agents: int = 50,
    num_envs: int = 8,
    frames_per_batch: int | None = None,
    hidden: Sequence[int] | None = None,
    iterations: int = 5,
    extra: Sequence[str] = (),
) -> dict[str, Any]:
    """End-to-end training agent-steps/s with the collect/train split (no evaluation, no logging), then the trained
    greedy policy's evaluation agent-steps/s (``scarlib-eval``'s rollout over ``num_envs`` envs, one episode).

    ``model`` is the network the run really built (``comm`` where the policy holds a
    :class:`~scarlib.algorithms.comm.CommNet`, whose message exchange the timings then include), so
    ``extra=["model=comm"]`` gives the row with learned messages.
    """
    from scarlib.algorithms.base import message_budget
    from scarlib.evaluate.rollout import rollout
    from scarlib.train.trainer import Trainer

    cfg = _train_config(algorithm, mode, task, n_agents, num_envs, frames_per_batch, hidden, iterations, extra)
    probe = _TrainProbe()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            trainer = Trainer(cfg, Path(tmp), command="scarlib-bench train", callbacks=[probe])
        except ValueError as err:  # a setting the trainer refuses, before any work
            raise BenchArgumentError(_config_error(err)) from err
        trainer.run()
        policy = trainer.algorithm.policy_for(n_agents)
        eval_steps = trainer.eval_steps
        rollout(policy, trainer.eval_env, min(5, eval_steps))  # untimed: one-off costs
        start = time.perf_counter()
        rollout(policy, trainer.eval_env, eval_steps)
        eval_s = time.perf_counter() - start
    # The first iteration pays one-off costs (lazy buffer allocation, warm caches): report the rest.
    body = probe.timings[1:] or probe.timings
    timed_steps = trainer.algorithm.gradient_step.steps - (probe.first_steps if len(probe.timings) > 1 else 0)
    collect_s = sum(t["collect_s"] for t in body)
    train_s = sum(t["train_s"] for t in body)
    fpb = cfg.trainer.frames_per_batch
    agent_steps = len(body) * fpb * n_agents
    result = {
        "bench": "train",
        "algorithm": algorithm,
        "mode": mode,
        "task": task,
        "n_agents": n_agents,
        "num_envs": num_envs,
        "frames_per_batch": fpb,
        "iterations": iterations,
        "hidden": list(cfg.model.hidden),
        "model": _network_kind(policy),
        "message_bytes_per_agent_step": message_budget(cfg.model).get("message_bytes_per_agent_step", 0.0),
        "agent_steps_per_s": agent_steps / (collect_s + train_s),
        "collect_agent_steps_per_s": agent_steps / collect_s,
        "collect_s": collect_s,
        "train_s": train_s,
        "optimizer_steps_per_iteration": timed_steps / len(body),
        "eval_agent_steps_per_s": eval_steps * num_envs * n_agents / eval_s,
        "eval_steps": eval_steps,
        "peak_rss_mb": peak_rss_mb(),
    }
    return result


def _network_kind(module: torch.nn.Module) -> str:
    """``comm`` where ``module`` holds a :class:`~scarlib.algorithms.comm.CommNet` (it exchanges messages), else
    ``mlp``."""
    from scarlib.algorithms.comm import CommNet

    return "comm" if any(isinstance(m, CommNet) for m in module.modules()) else "mlp"


def _rss_mb(field: str) -> float | None:
    """``VmRSS`` / ``VmHWM`` (the peak) of this process from ``/proc/self/status``, in MiB (None off Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (``VmHWM``) to its current RSS (Linux ``clear_refs``); whether it worked."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def saved_tensor_bytes(fn: Callable[[], Any], exclude: Iterable[torch.Tensor] = ()) -> tuple[Any, int]:
    """``fn()`` and the bytes of the tensors autograd saved for its backward: each storage counted once, those of
    ``exclude`` (parameters, which exist anyway) left out.

    Example::

        x = torch.ones(1000, requires_grad=True)
        saved_tensor_bytes(lambda: x.exp())[1]    # 4000: exp saves its float32 result
    """
    skip = {t.untyped_storage().data_ptr() for t in exclude}
    storages: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            storages[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(storages.values())


def bench_model(
    task: str = "flocking",
    n_agents: int = 1000,
    num_envs: int = 1,
    hidden: Sequence[int] | None = None,
    passes: int = 3,
    mode: str = "ctde",
    extra: Sequence[str] = (),
    seed: int = 0,
) -> dict[str, Any]:
    """Memory and time of one forward/backward of the policy network (``model=comm`` unless ``extra`` names
    another) on ``num_envs`` swarms of ``n_agents``, on the env's own observations and neighbour graph.

    ``saved_mib``: the tensors autograd keeps for the backward (each storage once, parameters left out), the
    activation memory a training batch of these frames costs; ``rss_growth_mb``: how far the process's resident
    memory rose above where it stood before the first pass (Linux; null elsewhere); ``ms``: a forward/backward,
    the mean of ``passes - 1`` after an untimed one.

    Example::

        bench_model(n_agents=10_000, extra=["model.rounds=2", "model.aggregate=attention"])["saved_mib"]
    """
    from scarlib.algorithms.base import EnvInfo, make_network, memory_size, message_budget
    from scarlib.config.build import build_env, compose_config

    overrides = [f"task={task}", f"mode={mode}", "model=comm", f"task.n_agents={n_agents}"]
    if hidden:
        overrides.append(f"model.hidden=[{','.join(str(h) for h in hidden)}]")
    try:
        cfg = compose_config([*overrides, *extra])
        env = build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed, memory=memory_size(cfg.model))
        net, in_keys = make_network(EnvInfo.from_env(env), env.task.n_actions, cfg.model, cfg.mode.share_params)
    except Exception as err:  # noqa: BLE001 - Hydra composition, a value the task or model refuses
        raise BenchArgumentError(_config_error(err)) from err
    td = env.reset()
    inputs = [td.get(key) for key in in_keys]
    rss_before = _rss_mb("VmRSS")
    reset = _reset_peak_rss()
    times, saved = [], 0
    for i in range(max(passes, 2)):
        net.zero_grad(set_to_none=True)
        start = time.perf_counter()
        out, saved = saved_tensor_bytes(lambda: net(*inputs), exclude=net.parameters())
        outputs = out if isinstance(out, tuple) else (out,)  # model.memory: the output and the updated state
        sum(o.square().mean() for o in outputs).backward()
        if i:
            times.append(time.perf_counter() - start)
    peak = _rss_mb("VmHWM")
    growth = peak - rss_before if reset and peak is not None and rss_before is not None else None
    return {
        "bench": "model",
        "task": task,
        "mode": mode,
        "model": _network_kind(net),
        "n_agents": n_agents,
        "num_envs": num_envs,
        "hidden": list(cfg.model.hidden),
        "rounds": int(cfg.model.get("rounds", 0)),
        "aggregate": cfg.model.get("aggregate"),
        "memory": memory_size(cfg.model),
        "k": int(inputs[1].shape[-1]) if len(inputs) > 1 else None,
        "message_bytes_per_agent_step": message_budget(cfg.model).get("message_bytes_per_agent_step", 0.0),
        "parameters": sum(p.numel() for p in net.parameters()),
        "ms": 1e3 * sum(times) / len(times),
        "saved_mib": saved / 2**20,
        "saved_bytes_per_agent": saved / (num_envs * n_agents),
        "rss_growth_mb": growth,
        "peak_rss_mb": peak if reset and peak is not None else peak_rss_mb(),
    }


class _TrainProbe(TrainerCallback):
    """Trainer callback of ``bench_train``: each iteration's timings."""

    def __init__(self) -> None:
        self.timings: list[dict[str, float]] = []
        self.first_steps = 0  # optimizer steps of the untimed first iteration

    def on_iteration_logged(self, trainer: Any, row: dict[str, Any], timing: dict[str, float]) -> None:
        self.timings.append(dict(timing))
        if len(self.timings) == 1:
            self.first_steps = trainer.algorithm.gradient_step.steps


def _print(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result), flush=True)
    else:
        print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()), flush=True)


def run(cfg: Any) -> int:
    """The body of ``scarlib-bench`` (a Hydra app, :func:`scarlib.cli.bench_main`): run the benchmark ``cfg.what``;
    a setting that cannot run is one line (exit code 2) before any timing."""
    import sys

    try:
        if cfg.what == "aggregate":
            _print(bench_gradient(n=cfg.n_agents, num_envs=cfg.num_envs, rounds=cfg.steps), cfg.json)
        elif cfg.what == "env":
            ns = list(cfg.sweep_n or [cfg.n_agents])
            extra = _env_overrides(cfg.overrides)
            for n in ns:  # every N is checked before the first one is timed
                _check_env(cfg.task, n, "sweep_n" if cfg.sweep_n else "n_agents", extra)
            for n in ns:  # with overrides: the env without them, then with them, in the same run (their cost)
                for variant in [[], extra] if extra else [[]]:
                    row = bench_env(cfg.task, n, cfg.num_envs, cfg.steps, overrides=variant)
                    _print({**row, "overrides": row.get("overrides", "none")} if extra else row, cfg.json)
        elif cfg.what == "model":
            ns = list(cfg.sweep_n or [cfg.n_agents])
            for n in ns:  # every N is checked before the first one is timed
                _check_env(cfg.task, n, "sweep_n" if cfg.sweep_n else "n_agents")
            for n in ns:
                row = bench_model(cfg.task, n, cfg.num_envs, cfg.hidden, cfg.iterations, cfg.mode, list(cfg.overrides))
                _print(row, cfg.json)
        else:
            _print(
                bench_train(
                    cfg.algorithm,
                    cfg.mode,
                    cfg.task,
                    cfg.n_agents,
                    cfg.num_envs,
                    cfg.frames_per_batch,
                    cfg.hidden,
                    cfg.iterations,
                    list(cfg.overrides),
                ),
                cfg.json,
            )
    except BenchArgumentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def _check_env(task: str, n_agents: int, option: str, overrides: Sequence[str] = ()) -> None:
    """Build the task's env once at ``n_agents`` (one env), then with ``overrides``: a bad task, N or override
    fails before any timing."""
    try:
        _make_env(task, n_agents, 1, 0, [])
    except Exception as err:  # noqa: BLE001 - an unknown task (Hydra) or a value the task refuses
        text = _config_error(err)
        if text.startswith("n_agents") and option != "n_agents":
            text = text.replace("n_agents", option, 1)
        raise BenchArgumentError(text) from err
    if overrides:
        try:
            _make_env(task, n_agents, 1, 0, overrides)
        except Exception as err:  # noqa: BLE001 - a key the schema lacks, a value out of its range
            raise BenchArgumentError(f"overrides: {' '.join(str(err).split('Config search path')[0].split())}") from err
