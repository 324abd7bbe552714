"""Quality against training seconds: each run's periodic evaluations (``metrics.csv``) at the wall-clock time
they ended (``timings.csv``), one line per run, grouped by label, with the flocking bar (mean 5-NN distance ≤ 2δ
with the minimum ≥ 0.8δ; an evaluation under the minimum is drawn hollow).

Usage (from a checkout with scarlib installed; runs trained with ``trainer.eval_every`` > 0)::

    python scripts/time_to_quality.py --run "flocking_ctde_vdn (VDN)=RUN_A,RUN_B" --run "PPO=RUN_C" \\
        --out docs/figures/time_to_quality.png

Prints one JSON line per run: the seconds of training at each periodic evaluation, the evaluated ``nn_dist_mean``
and ``nn_dist_min`` in units of δ, and the first time both were at the bar. The periodic evaluation is the
trainer's (``trainer.eval_envs`` layouts at the training N), a cheaper check than ``scarlib-eval``'s 16 seeds.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402


def curve(run: Path) -> tuple[list[float], list[float], list[float]]:
    """(seconds of training at each periodic evaluation, its nn_dist_mean / δ, its nn_dist_min / δ) of a run."""
    delta = float(OmegaConf.load(run / ".hydra" / "config.yaml").task.delta)
    with open(run / "timings.csv", newline="") as f:
        wall = {int(r["iteration"]): float(r["wall_s"]) for r in csv.DictReader(f)}
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("eval_nn_dist_mean")]
    if not rows:
        raise SystemExit(f"error: {run}/metrics.csv has no periodic evaluation (train with trainer.eval_every > 0)")
    seconds, mean, low, elapsed = [], [], [], 0.0
    evaluated = {int(r["iteration"]): r for r in rows}
    for iteration in sorted(wall):
        elapsed += wall[iteration]
        if iteration in evaluated:
            seconds.append(elapsed)
            mean.append(float(evaluated[iteration]["eval_nn_dist_mean"]) / delta)
            low.append(float(evaluated[iteration]["eval_nn_dist_min"]) / delta)
    return seconds, mean, low


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="LABEL=RUN_DIR[,RUN_DIR...]")
    parser.add_argument("--bar", type=float, default=2.0, help="the bar on the mean, in units of δ")
    parser.add_argument("--min-bar", type=float, default=0.8, help="the bar on the minimum, in units of δ")
    parser.add_argument("--out", default="time_to_quality.png")
    args = parser.parse_args()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for colour, spec in enumerate(args.run):
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            raise SystemExit(f"error: --run {spec!r}: expected LABEL=RUN_DIR[,RUN_DIR...]")
        for i, d in enumerate(dirs.split(",")):
            seconds, mean, low = curve(Path(d))
            ok = [m <= args.bar and lo >= args.min_bar for m, lo in zip(mean, low, strict=True)]
            at_bar = next((t for t, good in zip(seconds, ok, strict=True) if good), None)
            row = {"label": label, "run": d, "seconds": seconds, "nn_dist_mean_delta": mean}
            print(json.dumps({**row, "nn_dist_min_delta": low, "first_at_bar_s": at_bar}))
            ax.plot(seconds, mean, color=f"C{colour}", alpha=0.8, label=label if i == 0 else None)
            faces = [f"C{colour}" if good else "none" for good in ok]
            ax.scatter(seconds, mean, c=faces, edgecolors=f"C{colour}", zorder=3)
    ax.axhline(args.bar, color="grey", linestyle="-.", linewidth=1, label=f"bar: {args.bar:g}δ")
    ax.set_xlabel("seconds of training (timings.csv wall_s, summed)")
    ax.set_ylabel(f"mean 5-NN distance / δ (hollow: min < {args.min_bar:g}δ)")
    ax.set_ylim(bottom=0)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(json.dumps({"figure": args.out}))


if __name__ == "__main__":
    main()
