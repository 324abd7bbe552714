"""scarlib against BenchMARL in one run: the same machine, the same minutes, equal update work.

Runs ``scripts/benchmarl_baseline.py`` under BenchMARL's own interpreter (its supported stack: see that
script's docstring), then ``scarlib-bench train`` at the same batch and update counts, and prints one JSON line
with both results and scarlib's speed-up end to end and in the training phase::

    python scripts/versus_benchmarl.py --benchmarl-python .benchmarl/bin/python --pair mappo --threads 2
    python scripts/versus_benchmarl.py --benchmarl-python .benchmarl/bin/python --pair iql --threads 2

Pairs (BenchMARL's defaults: a batch of 6,000 frames from 50 agents, MLP 256x256):

- ``mappo``: BenchMARL MAPPO (45 epochs x 15 minibatches of 400 frames = 675 optimizer steps) against
  ``algorithm=mappo_benchmarl`` (PPO with a centralized critic and BenchMARL's loss and optimizer settings: no
  advantage normalization, an L2 critic loss, a zero entropy weight, lambda 0.9, its learning rate and
  gradient-norm clip) with the same 675 steps of 400 frames;
- ``iql``: BenchMARL IQL (1,000 optimizer steps of 128 frames) against ``algorithm=dqn`` without double Q-learning
  (IQL's target) with the same 1,000 steps of 128 frames.

``--scarlib KEY=VALUE`` adds scarlib overrides (e.g. ``model.activation=tanh`` for BenchMARL's activation). Run
it on an idle machine: both sides are timed in the same invocation, one after the other.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

PAIRS = {
    # algorithm=mappo_benchmarl: PPO with BenchMARL's MAPPO loss and optimizer settings, the same loss on both sides
    # 45 epochs x (6,000 frames / 400) = 675 optimizer steps of 400 frames, as BenchMARL's MAPPO
    "mappo": dict(algorithm="mappo_benchmarl", overrides=["algorithm.minibatch_size=400", "algorithm.epochs=45"]),
    # 1,000 optimizer steps of 128 frames, as BenchMARL's IQL
    "iql": dict(
        algorithm="dqn",
        overrides=[
            "algorithm.minibatch_size=128",
            "algorithm.updates_per_iteration=1000",
            "algorithm.double_dqn=false",
        ],
    ),
}
BASELINE = Path(__file__).with_name("benchmarl_baseline.py")


def last_json_line(output: str, what: str) -> dict:
    """The JSON line a benchmark prints last (libraries log to stdout before it)."""
    for line in reversed(output.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise SystemExit(f"error: {what} printed no JSON result; its output ended with:\n{output[-2000:]}")


def run(command: list[str], what: str) -> dict:
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"error: {what} failed ({done.returncode}):\n{(done.stdout + done.stderr)[-3000:]}")
    return last_json_line(done.stdout, what)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmarl-python", required=True, help="the interpreter of BenchMARL's own environment")
    parser.add_argument("--pair", choices=sorted(PAIRS), default="mappo")
    parser.add_argument("--n-agents", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--scarlib", action="append", default=[], metavar="KEY=VALUE", help="a scarlib override")
    args = parser.parse_args()
    if not Path(args.benchmarl_python).is_file():
        raise SystemExit(f"error: --benchmarl-python {args.benchmarl_python} is not a file")
    bad = [o for o in args.scarlib if "=" not in o]
    if bad:
        raise SystemExit(f"error: --scarlib takes KEY=VALUE overrides (got {bad})")
    pair = PAIRS[args.pair]
    overrides = [*pair["overrides"], *args.scarlib]
    scarlib_cmd = [
        str(Path(sys.executable).with_name("scarlib-bench")),  # the entry point sets threads and the allocator
        "train",
        f"algorithm={pair['algorithm']}",
        f"n_agents={args.n_agents}",
        "num_envs=60",
        "frames_per_batch=6000",
        "hidden=[256,256]",
        "iterations=2",
        f"threads={args.threads}",
        "json=true",
        f"overrides=[{','.join(repr(o) for o in overrides)}]",
    ]
    ours = run(scarlib_cmd, "scarlib-bench train")
    theirs = run(
        [
            args.benchmarl_python,
            str(BASELINE),
            "--algorithm",
            args.pair,
            "--n-agents",
            str(args.n_agents),
            "--iterations",
            "1",
            "--threads",
            str(args.threads),
        ],
        "the BenchMARL baseline",
    )
    iterations = ours["iterations"] - 1  # scarlib-bench reports every iteration after the first
    print(
        json.dumps(
            {
                "pair": args.pair,
                "scarlib_overrides": overrides,
                "speedup_end_to_end": ours["agent_steps_per_s"] / theirs["agent_steps_per_s"],
                "speedup_training": theirs["train_s"] / theirs["iterations"] / (ours["train_s"] / iterations),
                "scarlib": ours,
                "benchmarl": theirs,
            }
        )
    )


if __name__ == "__main__":
    main()
