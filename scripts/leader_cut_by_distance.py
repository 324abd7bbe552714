"""Where a follow-the-leader policy gains or loses: ``python scripts/leader_cut_by_distance.py RUN_DIR N [--still]``.

Rolls out the run's greedy policy at N followers on 16 evaluation layouts (``env_seed`` 0, 100 steps, the leader
moving as in ``scarlib-eval``; ``--still``: standing, as in training) and prints

- the leader-distance cut of the followers in each fifth of the starting distances to the leader (nearest first);
- at a few steps, for the nearest and the farthest fifth: the share of followers that moved, and the mean cosine
  between each one's step and the way to the leader (1: straight at it; 0: no knowledge of where it is).

A learned relay that loses the way hop after hop shows low cosines far away; one that misleads the agents near the
leader shows them near it.
"""

from __future__ import annotations

import argparse

import torch

from scarlib.algorithms.base import memory_size
from scarlib.config.build import build_env
from scarlib.evaluate.args import load_run
from scarlib.evaluate.rollout import rollout


class _Positions:
    """A rollout recorder that keeps every step's positions and the leader mask."""

    def __init__(self) -> None:
        self.positions: list[torch.Tensor] = []
        self.leader: torch.Tensor | None = None

    def add_step(self, step, positions, leader_mask=None, metrics=None, **_) -> None:
        self.positions.append(positions.clone())
        self.leader = leader_mask


def report(run_dir: str, n: int, still: bool, seeds: int = 16, steps: int = 100) -> list[str]:
    """The report lines (module docstring)."""
    cfg, algorithm, _ = load_run(run_dir)
    probe = build_env(cfg.task, cfg.observation, 1, seed=0)
    overrides = {**probe.task.evaluation_overrides(), **({"leader_moves": False} if still else {})}
    env = build_env(cfg.task, cfg.observation, seeds, seed=0, memory=memory_size(cfg.model), n_agents=n, **overrides)
    rec = _Positions()
    rollout(algorithm.policy_for(n), env, steps, rec)
    assert rec.leader is not None, "the task marks no leader"
    pos = torch.stack(rec.positions).double()  # [T + 1, B, D, 2]
    leader = rec.leader.bool()
    lead = (pos * leader[None, ..., None]).sum(-2) / leader.sum(-1, keepdim=True)[None]  # [T + 1, B, 2]
    followers = ~leader
    dist = (pos - lead[:, :, None]).norm(dim=-1)  # [T + 1, B, D]
    start = dist[0][followers]
    edges = torch.quantile(start, torch.linspace(0, 1, 6, dtype=start.dtype))
    fifths = [(start >= lo) & (start <= hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    cut = lambda t, sel: 100 * (1 - dist[t][followers][sel].mean() / start[sel].mean())  # noqa: E731
    lines = [f"{run_dir} N={n} ({'still' if still else 'moving'} leader): cut {cut(steps, start >= 0):.1f}%"]
    lines.append(
        "  by starting distance: "
        + " | ".join(
            f"{lo:.1f}-{hi:.1f}: {cut(steps, sel):.1f}%"
            for lo, hi, sel in zip(edges[:-1], edges[1:], fifths, strict=True)
        )
    )
    for t in (5, 10, 25, 50, steps):
        move = (pos[t] - pos[t - 1])[followers]
        way = (lead[t - 1][:, None] - pos[t - 1])[followers]
        moved = move.norm(dim=-1) > 1e-9
        cos = (move * way).sum(-1) / (move.norm(dim=-1) * way.norm(dim=-1)).clamp_min(1e-12)
        parts = []
        for name, sel in (("nearest", fifths[0]), ("farthest", fifths[-1])):
            parts.append(f"{name} fifth cut {cut(t, sel):.1f}%, moved {moved[sel].double().mean():.2f}, "
                         f"cos {cos[sel & moved].mean():.2f}")  # fmt: skip
        lines.append(f"  t={t}: " + "; ".join(parts))
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("n", type=int, help="followers")
    parser.add_argument("--still", action="store_true", help="the leader stands, as in training")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("\n".join(report(args.run_dir, args.n, args.still)))
