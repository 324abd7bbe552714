"""The peer baseline: BenchMARL's MAPPO/IPPO/IQL on VMAS flocking, timed the way ``scarlib-bench train`` times.

It runs on BenchMARL's own supported stack (BenchMARL 1.5.2 requires torchrl < 0.12), in an environment of its
own so scarlib's stays untouched::

    python -m venv .benchmarl
    .benchmarl/bin/pip install torch==2.10.0 torchrl==0.11.1 tensordict==0.11.0 vmas==1.5.2 benchmarl==1.5.2 \
        hydra-core==1.3.2 tqdm
    .benchmarl/bin/python scripts/benchmarl_baseline.py --algorithm mappo --n-agents 50 --iterations 1

It runs BenchMARL's own defaults (6,000 frames a batch from 10 envs, 45 passes of 400-frame minibatches for
on-policy, MLP 256×256), no evaluation, CSV logging only, and prints one JSON line with agent-steps/s end to end,
the collection/training split from BenchMARL's own timers, and the versions it ran on.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

import torch
import torchrl

SUPPORTED_TORCHRL = (0, 12)  # BenchMARL 1.5.2's requirement: torchrl < 0.12
if tuple(int(x) for x in torchrl.__version__.split(".")[:2]) >= SUPPORTED_TORCHRL:
    raise SystemExit(
        f"error: BenchMARL 1.5.2 needs torchrl < 0.12, this environment has {torchrl.__version__}; "
        "install its own stack (see this script's docstring)"
    )

from benchmarl.algorithms import IppoConfig, IqlConfig, MappoConfig  # noqa: E402
from benchmarl.environments import VmasTask  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig, "iql": IqlConfig}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithm", choices=sorted(ALGORITHMS), default="mappo")
    parser.add_argument("--n-agents", type=int, default=50)
    parser.add_argument("--iterations", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    experiment = ExperimentConfig.get_from_yaml()
    experiment.max_n_iters = args.iterations
    experiment.evaluation = False
    experiment.render = False
    experiment.loggers = ["csv"]
    experiment.create_json = False
    task = VmasTask.FLOCKING.get_from_yaml()
    task.config["n_agents"] = args.n_agents
    with tempfile.TemporaryDirectory() as tmp:
        experiment.save_folder = tmp
        run = Experiment(
            task=task,
            algorithm_config=ALGORITHMS[args.algorithm].get_from_yaml(),
            model_config=MlpConfig.get_from_yaml(),
            seed=0,
            config=experiment,
        )
        run.run()
        scalars = next(Path(tmp).rglob("scalars"))
        timer = {}
        for name in ("collection", "training", "iteration"):
            with open(scalars / f"timers_{name}_time.csv", newline="") as f:
                timer[name] = [float(row[1]) for row in csv.reader(f)]
    frames = experiment.collected_frames_per_batch(run.on_policy)
    agent_steps = frames * args.n_agents * len(timer["iteration"])
    print(
        json.dumps(
            {
                "bench": "benchmarl",
                "algorithm": args.algorithm,
                "n_agents": args.n_agents,
                "iterations": len(timer["iteration"]),
                "frames_per_batch": frames,
                "agent_steps_per_s": agent_steps / sum(timer["iteration"]),
                "collect_s": sum(timer["collection"]),
                "train_s": sum(timer["training"]),
                "threads": args.threads,
                "versions": {"torch": torch.__version__, "torchrl": torchrl.__version__, "benchmarl": _version()},
            }
        )
    )


def _version() -> str:
    from importlib.metadata import version

    return version("benchmarl")


if __name__ == "__main__":
    main()
