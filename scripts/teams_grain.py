"""How the teams task's structure responds to the election grain g: a trained ``task=teams`` policy, the task's
heuristic and random, each evaluated at several grains (same layouts per grain), mean over seeds at the last step.

Usage (from a checkout with scarlib installed)::

    python scripts/teams_grain.py RUN_DIR --grains 1 2 3 4 --n-agents 50 --seeds 16 --out teams_grain.png

Prints one JSON line per (policy, grain) and writes a figure of n_teams, distance to the own leader, team-size
spread and leader churn against g.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from scarlib.config.build import build_env
from scarlib.evaluate.rollout import baseline_rollouts, finals, heuristic_of, rollout, series_to_numpy
from scarlib.evaluate.run import load_run

METRICS = ("n_teams", "leader_distance_mean", "team_size_std", "leader_churn")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--grains", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0])
    parser.add_argument("--n-agents", type=int, default=50)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", default="teams_grain.png")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg, algorithm, _ = load_run(args.run_dir)
    if str(cfg.task.name) != "teams":
        raise SystemExit(f"error: {args.run_dir} is a task={cfg.task.name} run; this study needs task=teams")
    policy = algorithm.policy_for(args.n_agents)
    rows = []
    for grain in args.grains:
        probe = build_env(cfg.task, cfg.observation, 1, seed=0, grain=grain)
        overrides = {**probe.task.evaluation_overrides(), "grain": grain}

        def make_env(overrides=overrides):
            return build_env(cfg.task, cfg.observation, args.seeds, seed=0, n_agents=args.n_agents, **overrides)

        fn, description = heuristic_of(probe)
        if fn is None:
            raise SystemExit(f"error: {description}")
        runs = {"learned": rollout(policy, make_env(), args.steps)}
        base = baseline_rollouts(make_env, args.steps, description)
        runs.update({"heuristic": base["heuristic"].series, "random": base["random"].series})
        for name, series in runs.items():
            last = finals(series_to_numpy(series))  # eval.json's definitions: last step, return over the episode
            row = {"policy": name, "grain": grain, "n_agents": args.n_agents, "seeds": args.seeds}
            row.update({k: float(last[k].mean()) for k in (*METRICS, "return")})
            rows.append(row)
            print(json.dumps(row))
    _plot(rows, args.out)


def _plot(rows: list[dict], out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.2))
    for ax, metric in zip(axes, METRICS, strict=True):
        for name in ("learned", "heuristic", "random"):
            pts = [(r["grain"], r[metric]) for r in rows if r["policy"] == name]
            g, v = np.array(pts).T
            ax.plot(g, v, marker="o", label=name)
        ax.set_xlabel("grain g")
        ax.set_title(metric)
    axes[0].legend()
    fig.suptitle(f"task=teams, N={rows[0]['n_agents']}, {rows[0]['seeds']} seeds, last step")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
