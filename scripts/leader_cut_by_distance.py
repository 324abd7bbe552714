"""Where a follow-the-leader policy gains or loses: ``python scripts/leader_cut_by_distance.py RUN_DIR N [--still]``.

Steps the run's greedy policy at N followers on 16 evaluation layouts (env seed 0, 100 steps, the leader moving
as in ``scarlib-eval``; ``--still``: standing, as in training) and prints

- the leader-distance cut of the followers in each fifth of the starting distances to the leader (nearest first);
- at a few steps, for the nearest and the farthest fifth: the share of followers that moved, and the mean cosine
  between each one's step and the way to the leader (1: straight at it; 0: no knowledge of where it is);
- for a run trained with ``model.predict=[leader_direction]``: at the same steps, per fifth, the mean cosine
  between the direction each follower predicts from what it heard and the true one.

A learned relay that loses the way hop after hop shows low cosines far away; one that misleads the agents near the
leader shows them near it.
"""

from __future__ import annotations

import argparse

import torch
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp

from scarlib.algorithms.base import memory_size
from scarlib.algorithms.comm import CommNet
from scarlib.config.build import build_env
from scarlib.evaluate.args import load_run

PRIVILEGED = ("agents", "privileged", "leader_direction")
SHOWN = (5, 10, 25, 50, 100)


def report(run_dir: str, n: int, still: bool, seeds: int = 16, steps: int = 100) -> list[str]:
    """The report lines (module docstring)."""
    cfg, algorithm, _ = load_run(run_dir)
    probe = build_env(cfg.task, cfg.observation, 1, seed=0)
    overrides = {**probe.task.evaluation_overrides(), **({"leader_moves": False} if still else {})}
    env = build_env(cfg.task, cfg.observation, seeds, seed=0, memory=memory_size(cfg.model), n_agents=n, **overrides)
    task = env.task
    if "leader_direction" not in task.privileged_provided:  # the way to the leader is what the task knows of it
        raise SystemExit(f"{run_dir}: task {task.name} has no leader (privileged fields: {task.privileged_provided})")
    policy = algorithm.policy_for(n)
    predicts = "leader_direction" in list(cfg.model.get("predict", []))
    (net,) = [m for m in policy.modules() if isinstance(m, CommNet)] if predicts else [None]
    positions, distances, ways, predicted = [], [], [], {}
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(steps + 1):
            assert env.state is not None
            positions.append(env.state.positions[:, :n].double().clone())  # the agents come first: [B, N, 2]
            distances.append(task.leader_distance(env.state).double())
            ways.append(task.privileged(env.state)["leader_direction"].double())
            if net is not None and t in SHOWN:
                with torch.enable_grad():  # the network keeps its prediction only where it could be trained
                    policy(td.clone())
                assert net.prediction is not None
                way = td.get(PRIVILEGED)
                guess = net.prediction.detach()
                predicted[t] = (guess * way).sum(-1) / guess.norm(dim=-1).clamp_min(1e-12)
                net.prediction = None
            if t == steps:
                break
            with torch.no_grad():
                td = step_mdp(env.step(policy(td)))
    pos, dist = torch.stack(positions), torch.stack(distances)  # [T + 1, B, N, 2], [T + 1, B, N]
    start = dist[0]
    edges = torch.quantile(start.flatten(), torch.linspace(0, 1, 6, dtype=start.dtype))
    fifths = [(start >= lo) & (start <= hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    cut = lambda t, sel: 100 * (1 - dist[t][sel].mean() / start[sel].mean())  # noqa: E731
    lines = [f"{run_dir} N={n} ({'still' if still else 'moving'} leader): cut {cut(steps, start >= 0):.1f}%"]
    shown = zip(edges[:-1], edges[1:], fifths, strict=True)
    lines.append(
        "  by starting distance: " + " | ".join(f"{lo:.1f}-{hi:.1f}: {cut(steps, s):.1f}%" for lo, hi, s in shown)
    )
    for t in SHOWN:
        move = pos[t] - pos[t - 1]
        moved = move.norm(dim=-1) > 1e-9
        cos = (move * ways[t - 1]).sum(-1) / move.norm(dim=-1).clamp_min(1e-12)  # the way is a unit vector
        parts = []
        for name, sel in (("nearest", fifths[0]), ("farthest", fifths[-1])):
            parts.append(f"{name} fifth cut {cut(t, sel):.1f}%, moved {moved[sel].double().mean():.2f}, "
                         f"cos {cos[sel & moved].mean():.2f}")  # fmt: skip
        line = f"  t={t}: " + "; ".join(parts)
        if t in predicted:
            line += "; predicted direction's cos by fifth " + " / ".join(
                f"{predicted[t][s].mean():.2f}" for s in fifths
            )
        lines.append(line)
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("n", type=int, help="followers")
    parser.add_argument("--still", action="store_true", help="the leader stands, as in training")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("\n".join(report(args.run_dir, args.n, args.still)))
