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


def _reference_idx(pos: torch.Tensor, k: int) -> torch.Tensor:
    """The k nearest other devices ``[B, N, k]`` by a stable full sort (ties by lower index) of squared distances
    computed here, over every pair: independent of the chunked brute force and of the grid."""
    diff = pos[:, None, :, :] - pos[:, :, None, :]  # [B, i, j, 2] = pos_j - pos_i
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
    d2.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    return torch.sort(d2, dim=-1, stable=True).indices[..., :k]


def _check_against_reference(pos: torch.Tensor, k: int, symmetric: bool, topo) -> None:
    """``topo`` (from ``knn``) holds the reference neighbours, nearest first, with their true vectors."""
    b, n, _ = pos.shape
    ref = _reference_idx(pos, k)
    if symmetric:  # the reference edge set closed under reversal, as a dense adjacency
        want = torch.zeros(b, n, n, dtype=torch.bool).scatter_(2, ref, True)
        want = want | want.transpose(1, 2)
        got = torch.zeros(b, n, n, dtype=torch.bool)
        env, row, _ = torch.nonzero(topo.mask, as_tuple=True)
        got[env, row, topo.idx[topo.mask]] = True
        assert torch.equal(got, want)
        assert topo.idx.shape[-1] == int(want.sum(-1).max()), "K is the maximum degree"
        assert int(topo.mask.sum()) == int(want.sum()), "no edge twice"
    else:
        assert topo.mask.all() and torch.equal(topo.idx, ref)
    vec = torch.gather(pos, 1, topo.idx.reshape(b, -1, 1).expand(-1, -1, 2)).view(b, n, -1, 2) - pos[:, :, None]
    assert torch.allclose(topo.vec[topo.mask], vec[topo.mask])
    assert torch.allclose(topo.dist[topo.mask], vec.norm(dim=-1)[topo.mask])
    assert (topo.dist.masked_fill(~topo.mask, float("inf")).diff(dim=-1).nan_to_num(0.0) >= 0).all(), "nearest first"


@pytest.mark.parametrize("kind", ["uniform", "integer", "duplicates", "clustered", "line"])
@pytest.mark.parametrize("n", [200, 600, pytest.param(3000, marks=pytest.mark.slow)])
@pytest.mark.parametrize("symmetric", [False, True])
def test_grid_equals_bruteforce(kind: str, n: int, symmetric: bool) -> None:
    """The brute force against an independent full sort (n <= 600), the grid and ``auto`` against the brute
    force. Below ``GRID_MIN_N`` (n=200) ``auto`` is the brute force and the grid declines every layout, so
    there the reference is what checks; from n=600 on the grid runs on every layout but the clustered one."""
    b = 3 if n <= 200 else 2
    pos = _layout(kind, b, n, seed=n + len(kind))
    grid_ran = T._grid_knn_idx(pos, 5, None) is not None
    assert grid_ran == (n >= 600 and kind != "clustered"), "the grid itself is compared, not its fallback"
    for k in (1, 5, 8):
        brute = knn(pos, k=k, symmetric=symmetric, method="brute")
        if n <= 600:
            _check_against_reference(pos, k, symmetric, brute)
        _same(brute, knn(pos, k=k, symmetric=symmetric, method="grid"))
        _same(brute, knn(pos, k=k, symmetric=symmetric, method="kdtree"))
        if k == 5:  # the dispatch: brute below GRID_MIN_N, the kd-tree (scipy is installed here) from it on
            _same(brute, knn(pos, k=k, symmetric=symmetric))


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
    with pytest.raises(ValueError, match=r"method='octree' is not valid; allowed values: \['auto', 'brute'"):
        knn(torch.rand(1, 10, 2), k=3, method="octree")


def test_kdtree_uses_its_fast_path_and_falls_back_on_ties(monkeypatch) -> None:
    """On a spread layout the tree settles almost every row; on an integer lattice (ties everywhere) the rows it
    cannot prove fall back to the brute force, and both equal the brute force."""
    from scarlib.aggregate import kdtree

    calls = []
    real = T._brute_rows

    def spy(positions, rows, k, chunk_elements):
        calls.append(rows.numel())
        return real(positions, rows, k, chunk_elements)

    spread, lattice = _layout("uniform", 2, 5000, seed=1), _layout("integer", 2, 1000, seed=2)
    assert torch.equal(kdtree.kdtree_knn_idx(spread, 5, spy), T._brute_knn_idx(spread, 5, None))
    assert sum(calls) < 0.01 * 2 * 5000
    calls.clear()
    assert torch.equal(kdtree.kdtree_knn_idx(lattice, 5, spy), T._brute_knn_idx(lattice, 5, None))
    assert sum(calls) > 0.5 * 2 * 1000
