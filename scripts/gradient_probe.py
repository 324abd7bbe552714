"""Does a learned gradient track the way to the leader? ``python scripts/gradient_probe.py CHECKPOINT...``.

Each CHECKPOINT is a DQN/VDN checkpoint (``checkpoints/iter_*.pt``) of a ``model.gradients`` run on
``observation=leader_local`` (others are refused), whose last observation number is the "I see the leader" flag. On
the newest 2,000 frames of its replay buffer it computes each agent's hop count to the nearest flagged agent over
the frame's own neighbour graph (exact: :func:`scarlib.algorithms.comm.relax` with unit links, no temperature) and
prints, per channel, the median learned distance d at flagged agents and at 1, 3 and 6 hops, and the correlation of
``log1p(d)`` with the hops. A learned leader gradient grows with the hops (correlation near 1); a channel that stays
flat carries something else.
"""

from __future__ import annotations

import sys

import torch

from scarlib.algorithms.comm import relax
from scarlib.runs.checkpoint import load_checkpoint


def probe(path: str, frames: int = 2000) -> list[str]:
    """The report lines of one checkpoint (see the module docstring)."""
    state = load_checkpoint(path)
    model, observation = state["config"]["model"], state["config"]["observation"]["name"]
    memory, gradients = int(model.get("memory", 0)), int(model.get("gradients", 0))
    if not gradients:
        return [f"{path}: model.gradients is 0, no learned gradient to probe"]
    if observation != "leader_local":  # the flag is leader_local's last number; elsewhere it is something else
        return [f"{path}: observation={observation}; the probe reads observation=leader_local's flag only"]
    stored = state["algorithm"]["buffer"]["frames"]
    capacity = int(stored.batch_size[0])
    newest = int(state["frames"]) % capacity  # DQN and VDN store every frame collected, in a ring
    size = min(frames, capacity)
    rows = stored[torch.arange(newest - size, newest) % capacity]
    agents = rows["agents"]
    flag = agents["observation"][..., -1:]
    neighbours = agents["neighbours"]
    sources = torch.where(flag > 0.5, 0.0, 1e9)
    links = torch.ones(*neighbours.shape, 1)
    hops = relax(torch.full_like(sources, 1e9), sources, links, neighbours, rounds=int(neighbours.shape[1]))[0][..., 0]
    carried = rows["next", "agents", "memory"][..., memory : memory + gradients]
    distance = 1 / carried.clamp(1e-6, 1) - 1
    known = hops < 1e8
    lines = [f"{path}: iteration {state['iteration']}, {size} frames, hops up to {int(hops[known].max())}"]
    for c in range(gradients):
        d = distance[..., c]
        groups = [d[flag[..., 0] > 0.5]] + [d[hops == h] for h in (1, 3, 6)]
        medians = [float(g.median()) if g.numel() else float("nan") for g in groups]
        corr = float(torch.corrcoef(torch.stack([torch.log1p(d[known]), hops[known]]))[0, 1])
        shown = " / ".join(f"{m:.3g}" for m in medians)
        lines.append(f"  channel {c}: median d at 0 / 1 / 3 / 6 hops {shown}; corr(log1p d, hops) {corr:.2f}")
    return lines


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print("\n".join(probe(arg)))
