"""Can a learned gradient learn the hop count when told it? ``python scripts/gradient_fit.py [T|hard] [SEED]``.

A supervised check of ``model.gradients``' parametrisation, apart from RL: one learned gradient channel
(:class:`scarlib.algorithms.comm.CommNet`, 16 relaxations per step, from a reset state) reads a 1/0 flag per agent
and is fitted by Adam (600 steps, lr 0.01) so that ``log1p(d)`` matches ``log1p(hops)``: the exact hop count to
the nearest flagged agent over random 5-nearest-neighbour graphs of 50 agents, 3 of them flagged (16 graphs a
step). Prints the loss and the correlation of ``log1p(d)`` with the hops every 100 steps, then the median d per
hop count on fresh graphs and the learned source values. ``hard``: the exact minimum (no temperature); SEED (0)
seeds the initial weights and the graphs.
"""

from __future__ import annotations

import sys

import torch

from scarlib.algorithms.comm import CommNet, relax, source_value


def graphs(gen: torch.Generator, frames: int = 16, n: int = 50, k: int = 5) -> tuple[torch.Tensor, ...]:
    """Flags ``[F, N, 1]`` (the first 3 agents), the k nearest neighbours, their vectors and the exact hops."""
    pos = torch.rand(frames, n, 2, generator=gen) * 2
    idx = (torch.cdist(pos, pos) + torch.eye(n) * 1e9).topk(k, largest=False).indices
    vec = torch.stack([pos[b][idx[b]] - pos[b][:, None] for b in range(frames)])
    flag = torch.zeros(frames, n, 1)
    flag[:, :3] = 1.0
    src = torch.where(flag > 0.5, 0.0, 1e9)
    hops = relax(torch.full_like(src, 1e9), src, torch.ones(*idx.shape, 1), idx, rounds=n)[0].clamp(max=30)
    return flag, idx, vec, hops


def fit(temperature: float | None, seed: int = 0, steps: int = 600) -> None:
    """Fit and print (module docstring)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = CommNet(1, 1, [8], 1, rounds=1, gradients=1, gradient_rounds=16, gradient_temperature=temperature)
    opt = torch.optim.Adam(net.parameters(), lr=0.01)

    def distance(flag: torch.Tensor, idx: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        _, carried = net(flag, idx, vec, torch.zeros(*flag.shape[:2], 1))
        return 1 / carried - 1

    for step in range(steps + 1):
        flag, idx, vec, hops = graphs(gen)
        d = distance(flag, idx, vec)
        loss = ((torch.log1p(d) - torch.log1p(hops)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0:
            corr = torch.corrcoef(torch.stack([torch.log1p(d).flatten(), hops.flatten()]))[0, 1]
            print(f"step {step}: loss {loss.item():.4f}, corr(log1p d, hops) {corr.item():.3f}")
    with torch.no_grad():
        flag, idx, vec, hops = graphs(gen)
        d = distance(flag, idx, vec)
        medians = [f"{h}: {d[hops == h].median().item():.2f}" for h in range(10) if bool((hops == h).any())]
        print("median d per hop count:", ", ".join(medians))
        own = [source_value(net.source[0](torch.full((1,), v))).item() for v in (1.0, 0.0)]
        print(f"source where flagged {own[0]:.2f}, elsewhere {own[1]:.2f}")


if __name__ == "__main__":
    arg = sys.argv[1] if len(sys.argv) > 1 else "1.0"
    fit(None if arg == "hard" else float(arg), int(sys.argv[2]) if len(sys.argv) > 2 else 0)
