"""``scarlib-bench``: throughput of the aggregate engine, the env and end-to-end training.

Each benchmark prints one JSON object per line with ``--json``, a readable table otherwise.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class BenchArgumentError(ValueError):
    """A benchmark setting that cannot run (the message names the option and what is allowed)."""


#: Config keys the options set, to name the option in an error about the key.
_OPTION_OF_KEY = {
    "task.n_agents": "--n-agents",
    "trainer.num_envs": "--num-envs",
    "num_envs": "--num-envs",
    "trainer.frames_per_batch": "--frames-per-batch",
    "trainer.iterations": "--iterations",
    "model.hidden": "--hidden",
    "'algorithm": "--algorithm",
    "algorithm=": "--algorithm",
    "'mode": "--mode",
    "mode=": "--mode",
    "'task": "--task",
    "task=": "--task",
}


def _config_error(err: BaseException) -> str:
    """One line: the option(s) the error is about, then the error (Hydra's search-path listing left out)."""
    text = " ".join(str(err).split("Config search path")[0].split())
    options = sorted({opt for key, opt in _OPTION_OF_KEY.items() if key in text})
    return f"{', '.join(options)}: {text}" if options else text


def bench_env(task: str = "flocking", n_agents: int = 50, num_envs: int = 64, steps: int = 200,
              warmup: int = 10, seed: int = 0) -> dict[str, Any]:
    """Random-action agent-steps/s of ``SwarmEnv.step`` (world + knn + observation program + reward)."""
    from torchrl.envs.utils import step_mdp

    from scarlib import make_env

    try:
        env = make_env(task, num_envs=num_envs, n_agents=n_agents, seed=seed)
    except Exception as err:  # noqa: BLE001 - an unknown task (Hydra) or a value the task refuses
        raise BenchArgumentError(_config_error(err)) from err
    gen = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, env.task.n_actions, (steps + warmup, num_envs, n_agents), generator=gen)
    td = env.reset()
    for i in range(steps + warmup):
        if i == warmup:
            start = time.perf_counter()
        td.set(("agents", "action"), actions[i])
        td = step_mdp(env.step(td))
        if bool(td.get("done").any()):
            td = env.reset()
    elapsed = time.perf_counter() - start
    return {"bench": "env", "task": task, "n_agents": n_agents, "num_envs": num_envs, "steps": steps,
            "agent_steps_per_s": steps * num_envs * n_agents / elapsed, "step_ms": 1e3 * elapsed / steps,
            "peak_rss_mb": peak_rss_mb()}


def bench_train(algorithm: str = "dqn", mode: str = "ctde", task: str = "flocking", n_agents: int = 50,
                num_envs: int = 8, frames_per_batch: int | None = None, minibatch_size: int | None = None,
                optimizer_steps: int | None = None, hidden: Sequence[int] | None = None,
                iterations: int = 5, extra: Sequence[str] = ()) -> dict[str, Any]:
    """End-to-end training agent-steps/s with the collect/train split (no evaluation, no logging)."""
    from scarlib.runtime.config import compose_config
    from scarlib.runtime.trainer import Trainer

    overrides = [f"algorithm={algorithm}", f"mode={mode}", f"task={task}", f"task.n_agents={n_agents}",
                 f"trainer.num_envs={num_envs}", f"trainer.iterations={iterations}", "trainer.eval_every=0",
                 "trainer.checkpoint_every=0", "logger=[csv]", "progress=false"]
    if frames_per_batch:
        overrides.append(f"trainer.frames_per_batch={frames_per_batch}")
    if hidden:
        overrides.append(f"model.hidden=[{','.join(str(h) for h in hidden)}]")
    try:
        cfg = compose_config([*overrides, *extra])
        if minibatch_size or optimizer_steps:
            # The algorithm says how its own keys give this minibatch size and this many optimizer steps.
            from hydra.utils import get_class

            get_class(cfg.algorithm._target_).set_update_work(cfg.algorithm, int(cfg.trainer.frames_per_batch),
                                                             minibatch_size, optimizer_steps)
    except Exception as err:  # noqa: BLE001 - Hydra/OmegaConf composition errors have many types
        raise BenchArgumentError(_config_error(err)) from err
    with tempfile.TemporaryDirectory() as tmp:
        try:
            trainer = Trainer(cfg, Path(tmp), command="scarlib-bench train")
        except ValueError as err:  # a setting the trainer refuses, before any work
            raise BenchArgumentError(_config_error(err)) from err
        # Counting slows the counted update: only when that iteration is left out of the timing below.
        flop_counter = _count_first_update_flop(trainer.algorithm) if iterations > 1 else None
        trainer.run()
        rows = (Path(tmp) / "timings.csv").read_text().splitlines()[1:]
    # The first iteration pays one-off costs (lazy buffer allocation, warm caches): report the rest.
    body = [list(map(float, r.split(","))) for r in rows[1:]] or [list(map(float, rows[0].split(",")))]
    collect_s = sum(r[2] for r in body)
    train_s = sum(r[3] for r in body)
    fpb = cfg.trainer.frames_per_batch
    agent_steps = len(body) * fpb * n_agents
    result = {"bench": "train", "algorithm": algorithm, "mode": mode, "task": task, "n_agents": n_agents,
            "num_envs": num_envs, "frames_per_batch": fpb, "iterations": iterations,
            "hidden": list(cfg.model.hidden), "agent_steps_per_s": agent_steps / (collect_s + train_s),
            "collect_agent_steps_per_s": agent_steps / collect_s, "collect_s": collect_s, "train_s": train_s}
    if flop_counter is not None:
        peak = matmul_gflops()
        # Roofline: even at the machine's peak matmul rate the updates take flop / peak seconds.
        ceiling_s = len(body) * flop_counter.flop / (peak * 1e9) + collect_s
        result.update(update_gflop_per_iteration=flop_counter.flop / 1e9,
                      update_gflops=len(body) * flop_counter.flop / 1e9 / train_s, peak_matmul_gflops=peak,
                      ceiling_agent_steps_per_s=agent_steps / ceiling_s)
    result["peak_rss_mb"] = peak_rss_mb()
    return result


def _count_first_update_flop(algorithm) -> MatmulFlopCounter:
    """Count the matmul FLOPs of the algorithm's first ``update()`` (an iteration the timing leaves out).

    Every iteration runs the same number of optimizer steps on equally sized minibatches, so the returned
    counter's ``flop`` (filled in once that update has run) is the per-iteration figure.
    """
    counter = MatmulFlopCounter()
    update = algorithm.update

    def counted() -> dict[str, float]:
        algorithm.update = update  # only the first call is counted (the counter slows the ops it sees)
        with counter:
            return update()

    algorithm.update = counted
    return counter


class MatmulFlopCounter(TorchDispatchMode):
    """Counts the FLOPs (2·M·N·K) of every matrix product run inside it, forward and backward.

    (torch's FlopCounterMode tracks modules by hashing them, which TensorDict modules refuse.)

    Example::

        with MatmulFlopCounter() as c:
            torch.randn(4, 3) @ torch.randn(3, 2)
        assert c.flop == 2 * 4 * 2 * 3
    """

    def __init__(self) -> None:
        super().__init__()
        self.flop = 0.0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        packet = func.overloadpacket
        if packet in _MATMULS:
            left = args[1] if packet in _WITH_BIAS else args[0]
            self.flop += 2.0 * left.shape[-1] * out.numel()  # out is [(B,) M, N], left is [(B,) M, K]
        return out


_MATMULS = (torch.ops.aten.mm, torch.ops.aten.addmm, torch.ops.aten.bmm, torch.ops.aten.baddbmm)
_WITH_BIAS = (torch.ops.aten.addmm, torch.ops.aten.baddbmm)


def matmul_gflops(size: int = 2048, repeats: int = 5) -> float:
    """This machine's fp32 matmul rate (GFLOP/s) at the current thread count: the roofline for updates."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b  # warm-up (thread pool, caches)
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def _print(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result), flush=True)
    else:
        print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()), flush=True)


def int_at_least(low: int):
    """An argparse type: an integer >= ``low`` (the error names the allowed range)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer; allowed range: integers >= {low}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is out of range; allowed range: integers >= {low}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def int_list(low: int = 1):
    """An argparse type: comma-separated integers, each >= ``low`` (e.g. ``256,256``)."""
    one = int_at_least(low)

    def parse(text: str) -> list[int]:
        parts = [p.strip() for p in text.split(",")]
        if not text.strip() or any(not p for p in parts):
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a comma-separated list; allowed: integers >= {low}, e.g. 50,100"
            )
        try:
            return [one(p) for p in parts]
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"{text!r}: {err}") from None

    parse.__name__ = f"list of integers >= {low}"
    return parse


POSITIVE = int_at_least(1)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse and check every option (exit code 2 and a message naming the option on a bad one), then run."""
    parser = argparse.ArgumentParser(prog="scarlib-bench", description=__doc__)
    sub = parser.add_subparsers(dest="bench", required=True)
    agg = sub.add_parser("aggregate", help="gradient device-rounds/s")
    agg.add_argument("--n", type=POSITIVE, default=1000, help="devices per environment (>= 1)")
    agg.add_argument("--num-envs", type=POSITIVE, default=64, help=">= 1")
    agg.add_argument("--rounds", type=POSITIVE, default=100, help=">= 1")
    env = sub.add_parser("env", help="random-action agent-steps/s, observation program included")
    env.add_argument("--task", default="flocking")
    env.add_argument("--n-agents", type=POSITIVE, default=50, help="> the task's k")
    env.add_argument("--num-envs", type=POSITIVE, default=64, help=">= 1")
    env.add_argument("--steps", type=POSITIVE, default=200, help=">= 1")
    env.add_argument("--sweep-n", type=int_list(1), default=None, help="comma-separated N values, one line each")
    tr = sub.add_parser("train", help="end-to-end training agent-steps/s")
    tr.add_argument("--algorithm", default="dqn")
    tr.add_argument("--mode", default="ctde")
    tr.add_argument("--task", default="flocking")
    tr.add_argument("--n-agents", type=POSITIVE, default=50, help="> the task's k")
    tr.add_argument("--num-envs", type=POSITIVE, default=8, help=">= 1")
    tr.add_argument("--frames-per-batch", type=POSITIVE, default=None, help=">= 1")
    tr.add_argument("--minibatch-size", type=POSITIVE, default=None, help=">= 1")
    tr.add_argument("--optimizer-steps", type=POSITIVE, default=None, help=">= 1")
    tr.add_argument("--hidden", type=int_list(1), default=None, help="e.g. 256,256 (each >= 1)")
    tr.add_argument("--iterations", type=POSITIVE, default=5, help=">= 1")
    tr.add_argument("overrides", nargs="*", help="extra Hydra overrides")
    for p in (agg, env, tr):
        p.add_argument("--json", action="store_true")
        p.add_argument("--threads", type=int_at_least(0), default=0, help="torch threads (0: one per core)")
    args = parser.parse_args(argv)
    sub_parser = {"aggregate": agg, "env": env, "train": tr}[args.bench]
    from scarlib.runtime.cpu import configure_cpu

    configure_cpu(args.threads)
    try:
        if args.bench == "aggregate":
            from scarlib.aggregate.bench import bench_gradient

            _print(bench_gradient(n=args.n, num_envs=args.num_envs, rounds=args.rounds), args.json)
        elif args.bench == "env":
            ns = args.sweep_n or [args.n_agents]
            for n in ns:  # every N is checked before the first one is timed
                _check_env(args.task, n, "--sweep-n" if args.sweep_n else "--n-agents")
            for n in ns:
                _print(bench_env(args.task, n, args.num_envs, args.steps), args.json)
        else:
            _print(bench_train(args.algorithm, args.mode, args.task, args.n_agents, args.num_envs,
                               args.frames_per_batch, args.minibatch_size, args.optimizer_steps, args.hidden,
                               args.iterations, args.overrides), args.json)
    except BenchArgumentError as err:
        sub_parser.error(str(err))  # usage + "error: ...", exit code 2
    return 0


def _check_env(task: str, n_agents: int, option: str) -> None:
    """Build the task's env once at ``n_agents`` (one env): a bad task or N fails before any timing."""
    from scarlib import make_env

    try:
        make_env(task, num_envs=1, n_agents=n_agents)
    except Exception as err:  # noqa: BLE001 - an unknown task (Hydra) or a value the task refuses
        text = _config_error(err)
        if "--n-agents" in text and option != "--n-agents":
            text = text.replace("--n-agents", option, 1)
        raise BenchArgumentError(text) from err
