"""Neighbourhood topologies: who each device can talk to, per environment in a batch.

A :class:`Topology` holds, for every device of every environment, a fixed number ``K`` of neighbour slots
sorted by distance ascending (ties broken by the lower device index), with a validity mask. The search is
done row-chunked, so memory grows as ``B * chunk * N`` rather than ``B * N * N``; the chunk size is chosen
automatically from the problem size, and a single chunk is the plain brute force. A grid/cell-list search can
later replace :func:`_candidate_distances` behind the same public functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["Topology", "knn", "radius"]

#: Upper bound on the number of pairwise distances held at once by the chunked search (elements).
CHUNK_ELEMENTS = 1 << 22


@dataclass
class Topology:
    """Per-environment neighbour lists, sorted by distance ascending (ties by lower index), self excluded.

    Example:
        >>> t = knn(torch.rand(2, 10, 2), k=3)
        >>> t.idx.shape, t.mask.shape, t.vec.shape, t.dist.shape  # [B,N,K], [B,N,K], [B,N,K,2], [B,N,K]
    """

    idx: Tensor  #: long [B, N, K] neighbour device index (a valid index, e.g. self, where masked)
    mask: Tensor  #: bool [B, N, K] slot validity
    vec: Tensor  #: [B, N, K, 2] neighbour position minus own position (0 where masked)
    dist: Tensor  #: [B, N, K] Euclidean range to the neighbour (0 where masked)
    _flat_idx: Tensor | None = field(default=None, init=False, repr=False, compare=False)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def num_envs(self) -> int:
        """Number of environments B."""
        return self.idx.shape[0]

    @property
    def n(self) -> int:
        """Number of devices per environment N."""
        return self.idx.shape[1]

    @property
    def k(self) -> int:
        """Number of neighbour slots K."""
        return self.idx.shape[2]

    @property
    def flat_idx(self) -> Tensor:
        """Neighbour indices into a ``[B*N, ...]`` flattened field, shape ``[B*N*K]`` (computed once)."""
        if self._flat_idx is None:
            b, n, _ = self.idx.shape
            offset = torch.arange(b, device=self.idx.device).mul_(n).view(b, 1, 1)
            self._flat_idx = (self.idx + offset).reshape(-1)
        return self._flat_idx

    def to(self, device: torch.device | str) -> Topology:
        """Move to ``device``."""
        return Topology(self.idx.to(device), self.mask.to(device), self.vec.to(device), self.dist.to(device))


# ------------------------------------------------------------------------------------------------------------
# pairwise distances, chunked by rows


def _chunk_rows(b: int, n: int, chunk_elements: int | None) -> int:
    budget = CHUNK_ELEMENTS if chunk_elements is None else chunk_elements
    return max(1, min(n, budget // max(1, b * n)))


def _candidate_distances(positions: Tensor, start: int, stop: int) -> Tensor:
    """Squared distances ``[B, stop-start, N]`` from rows ``start:stop`` to all devices; +inf on self."""
    x, y = positions[..., 0], positions[..., 1]
    d2 = x[:, None, :] - x[:, start:stop, None]
    dy = y[:, None, :] - y[:, start:stop, None]
    d2.mul_(d2).add_(dy.mul_(dy))
    rows = torch.arange(start, stop, device=positions.device)
    d2[:, rows - start, rows] = float("inf")
    return d2


def _exact_smallest(d2: Tensor, k: int) -> Tensor:
    """Indices ``[B, C, k]`` of the k smallest entries per row, sorted by (value, index) exactly."""
    vals, idx = torch.topk(d2, k, dim=-1, largest=False, sorted=True)
    kth = vals[..., -1:]
    eq_total = (d2 == kth).sum(-1)
    eq_taken = (vals == kth).sum(-1)
    if bool((eq_total != eq_taken).any()):  # a tie at the boundary: choose the lowest indices among the tied
        lt = d2 < kth
        eq = d2 == kth
        need = k - lt.sum(-1, keepdim=True)
        sel = lt | (eq & (eq.cumsum(-1) <= need))
        idx = torch.nonzero(sel)[:, -1].view(d2.shape[0], d2.shape[1], k)
    else:
        idx = idx.sort(dim=-1).values
    # sort by value, ties by index: idx is index-sorted, so a stable sort by value does it
    order = d2.gather(-1, idx).sort(dim=-1, stable=True).indices
    return idx.gather(-1, order)


def _finish(positions: Tensor, idx: Tensor, mask: Tensor) -> Topology:
    b, n, k = idx.shape
    own = torch.arange(n, device=positions.device).view(1, n, 1).expand(b, n, k)
    idx = torch.where(mask, idx, own)
    flat = (idx + torch.arange(b, device=idx.device).view(b, 1, 1) * n).reshape(-1)
    nb = positions.reshape(b * n, 2).index_select(0, flat).view(b, n, k, 2)
    vec = torch.where(mask[..., None], nb - positions[:, :, None, :], 0.0)
    dist = (vec[..., 0] * vec[..., 0] + vec[..., 1] * vec[..., 1]).sqrt()
    return Topology(idx=idx, mask=mask, vec=vec, dist=dist)


def _from_edges(
    positions: Tensor, env: Tensor, src: Tensor, dst: Tensor, d2: Tensor, k: int | None
) -> Topology:
    """Build a padded topology from directed edges ``src -> dst`` (dst heard by src), deduplicated."""
    b, n, _ = positions.shape
    key = (env * n + src) * n + dst
    key, first = _unique_first(key)
    d2 = d2[first]
    row, dst = key // n, key % n
    # order: by row, then distance, then neighbour index (key is already sorted by (row, dst))
    order = d2.sort(stable=True).indices
    order = order[row[order].sort(stable=True).indices]
    row, dst = row[order], dst[order]
    counts = torch.bincount(row, minlength=b * n)
    kk = max(1, int(counts.max())) if k is None else k
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(row.numel(), device=row.device) - starts[row]
    keep = rank < kk
    idx = torch.zeros(b * n, kk, dtype=torch.long, device=positions.device)
    mask = torch.zeros(b * n, kk, dtype=torch.bool, device=positions.device)
    idx[row[keep], rank[keep]] = dst[keep]
    mask[row[keep], rank[keep]] = True
    return _finish(positions, idx.view(b, n, kk), mask.view(b, n, kk))


def _unique_first(key: Tensor) -> tuple[Tensor, Tensor]:
    """Sorted unique keys and, for each, the position of one occurrence in the input."""
    sorted_key, perm = key.sort(stable=True)
    new = torch.ones_like(sorted_key, dtype=torch.bool)
    new[1:] = sorted_key[1:] != sorted_key[:-1]
    return sorted_key[new], perm[new]


# ------------------------------------------------------------------------------------------------------------
# public constructors


def knn(
    positions: Tensor, k: int = 5, symmetric: bool = False, chunk_elements: int | None = None
) -> Topology:
    """Each device's ``k`` nearest other devices (directed), per environment; masked padding when N-1 < k.

    With ``symmetric=True`` the edge set is closed under reversal (i hears j if either is among the other's k
    nearest) and K grows to the maximum degree. ``chunk_elements`` bounds memory (default: automatic).

    Example:
        >>> pos = torch.rand(4, 100, 2)
        >>> topo = knn(pos, k=5)                 # topo.idx[b, i] = the 5 nearest to device i of env b
        >>> topo_u = knn(pos, k=5, symmetric=True)
    """
    if positions.dim() != 3 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be [B, N, 2], got {tuple(positions.shape)}")
    b, n, _ = positions.shape
    ke = min(k, n - 1)
    rows = _chunk_rows(b, n, chunk_elements)
    parts = []
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        if ke > 0:
            parts.append(_exact_smallest(_candidate_distances(positions, start, stop), ke))
    dev = positions.device
    idx = torch.cat(parts, dim=1) if parts else torch.zeros(b, n, 0, dtype=torch.long, device=dev)
    mask = torch.ones(b, n, ke, dtype=torch.bool, device=dev)
    if ke < k:  # fewer devices than slots: pad with masked slots
        idx = torch.cat([idx, torch.zeros(b, n, k - ke, dtype=torch.long, device=dev)], dim=2)
        mask = torch.cat([mask, torch.zeros(b, n, k - ke, dtype=torch.bool, device=dev)], dim=2)
    topo = _finish(positions, idx, mask)
    if not symmetric:
        return topo
    env = torch.arange(b, device=dev).view(b, 1, 1).expand(b, n, k)[topo.mask]
    src = torch.arange(n, device=dev).view(1, n, 1).expand(b, n, k)[topo.mask]
    dst = topo.idx[topo.mask]
    # recompute squared distances from coordinates so forward and reverse edges agree bit-for-bit
    d2 = _pair_d2(positions, env, src, dst)
    return _from_edges(
        positions,
        torch.cat([env, env]),
        torch.cat([src, dst]),
        torch.cat([dst, src]),
        torch.cat([d2, d2]),
        None,
    )


def _pair_d2(positions: Tensor, env: Tensor, a: Tensor, b: Tensor) -> Tensor:
    diff = positions[env, b] - positions[env, a]
    return diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]


def radius(
    positions: Tensor, r: float, max_neighbors: int | None = None, chunk_elements: int | None = None
) -> Topology:
    """All other devices within range ``r`` (inclusive), nearest first; K = ``max_neighbors`` or the max
    degree.

    With ``max_neighbors`` smaller than a device's degree, its nearest ``max_neighbors`` are kept.

    Example:
        >>> pos = torch.rand(2, 50, 2)
        >>> topo = radius(pos, 0.2)
        >>> topo.dist[topo.mask].max() <= 0.2
    """
    b, n, _ = positions.shape
    rows = _chunk_rows(b, n, chunk_elements)
    envs, srcs, dsts, d2s = [], [], [], []
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        d2 = _candidate_distances(positions, start, stop)
        e, i, j = torch.nonzero(d2.sqrt() <= r, as_tuple=True)
        envs.append(e)
        srcs.append(i + start)
        dsts.append(j)
        d2s.append(d2[e, i, j])
    return _from_edges(
        positions, torch.cat(envs), torch.cat(srcs), torch.cat(dsts), torch.cat(d2s), max_neighbors
    )
