"""The scalable neighbour search (grid / cell list) equals the brute force exactly, ties included."""

from __future__ import annotations

import pytest
import torch

from scarlib.aggregate import knn
from scarlib.aggregate import topology as T


def _layout(kind: str, b: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if kind == "uniform":
        return torch.rand(b, n, 2, generator=g) * (n**0.5)
    if kind == "integer":  # many equal distances
        side = int(n**0.5) + 1
        return torch.randint(0, side, (b, n, 2), generator=g).float()
    if kind == "duplicates":  # whole groups on the same spot
        base = torch.rand(b, n // 4 + 1, 2, generator=g) * (n**0.5)
        pick = torch.randint(0, base.shape[1], (b, n), generator=g)
        return torch.gather(base, 1, pick[..., None].expand(b, n, 2))
    if kind == "clustered":  # dense clumps far apart, plus a line
        centres = torch.rand(b, 5, 2, generator=g) * 1000
        pick = torch.randint(0, 5, (b, n), generator=g)
        pos = torch.gather(centres, 1, pick[..., None].expand(b, n, 2)) + torch.randn(b, n, 2, generator=g)
        pos[:, : n // 10, 1] = 0.0
        return pos
    if kind == "line":
        return torch.stack([torch.rand(b, n, generator=g), torch.zeros(b, n)], -1)
    raise ValueError(kind)


def _same(a, b) -> None:
    assert a.idx.shape == b.idx.shape
    assert torch.equal(a.idx, b.idx)
    assert torch.equal(a.mask, b.mask)
    assert torch.equal(a.dist, b.dist)
    assert torch.equal(a.vec, b.vec)


@pytest.mark.parametrize("kind", ["uniform", "integer", "duplicates", "clustered", "line"])
@pytest.mark.parametrize("n", [200, 3000])
@pytest.mark.parametrize("symmetric", [False, True])
def test_grid_equals_bruteforce(kind: str, n: int, symmetric: bool) -> None:
    b = 3 if n <= 500 else 2
    pos = _layout(kind, b, n, seed=n + len(kind))
    for k in (1, 5, 8):
        brute = knn(pos, k=k, symmetric=symmetric, method="brute")
        grid = knn(pos, k=k, symmetric=symmetric, method="grid")
        auto = knn(pos, k=k, symmetric=symmetric)
        _same(brute, grid)
        _same(brute, auto)


def test_grid_uses_its_fast_path_on_spread_layouts(monkeypatch) -> None:
    """On a uniform layout most rows are settled by the grid, not by the brute-force fallback."""
    calls = []
    real = T._brute_rows

    def spy(positions, rows, k, chunk_elements):
        calls.append(rows.numel())
        return real(positions, rows, k, chunk_elements)

    monkeypatch.setattr(T, "_brute_rows", spy)
    pos = _layout("uniform", 2, 5000, seed=1)
    idx = T._grid_knn_idx(pos, 5, None)
    assert idx is not None
    assert sum(calls) < 0.2 * pos.shape[0] * pos.shape[1]
    assert torch.equal(idx, T._brute_knn_idx(pos, 5, None))


def test_small_n_fast_path_with_ties_matches_reference() -> None:
    """The topk fast path and the exact tie rule agree with a stable full sort (ties by lower index)."""
    g = torch.Generator().manual_seed(3)
    for pos in (torch.randint(0, 4, (4, 30, 2), generator=g).float(), torch.rand(4, 30, 2, generator=g)):
        d2 = T._candidate_distances(pos, 0, 30)
        ref = torch.sort(d2, dim=-1, stable=True).indices[..., :5]
        assert torch.equal(T._exact_smallest(d2, 5), ref)
        assert torch.equal(knn(pos, k=5).idx, ref)


def test_knn_rejects_unknown_method() -> None:
    with pytest.raises(ValueError, match="method"):
        knn(torch.rand(1, 10, 2), k=3, method="kdtree")
