"""Neighbourhood topologies: who each device can talk to, per environment in a batch.

A :class:`Topology` holds, for every device of every environment, a fixed number ``K`` of neighbour slots
sorted by distance ascending (ties broken by the lower device index), with a validity mask.

:func:`knn` picks its search by size, with identical results either way:

* ``N < GRID_MIN_N``: brute force, row-chunked (memory ``B * chunk * N``), a single ``topk`` per chunk; when
  the ``k+1`` smallest distances of a row are not all distinct, the exact (distance, index) rule is applied.
* ``N >= GRID_MIN_N``, on CPU with scipy installed: scipy's kd-tree proposes each device's nearest, and the
  brute force's arithmetic and rules confirm them (:mod:`scarlib.aggregate.kdtree`).
* ``N >= GRID_MIN_N`` otherwise: a uniform grid (cell list). Devices are bucketed into square cells holding about
  ``GRID_CELL_OCCUPANCY`` devices; each device's candidates are the devices of its 3x3 cells (three contiguous
  runs of the cell-sorted order). A row is accepted only when it is provably exact: its ``k`` nearest
  candidates have distinct distances, the next candidate is strictly farther, and the ``k``-th is closer than
  any device outside the 3x3 block can be. Every other row is recomputed by the brute force. Memory and time
  grow as ``N`` for spread-out layouts.

Open populations: ``knn(..., alive=mask)`` and ``radius(..., alive=mask)`` build the topology of the alive devices
only (a dead device is no one's neighbour and has none; ``knn`` picks the ``k`` nearest *alive* others, in every
search), and :meth:`Topology.masked` removes the dead devices from a topology already built, without replacing
them. Why both: ``masked`` is what the engine applies to whatever topology it is given (so a dead device is never
seen), ``alive=`` is what a world that knows who is alive uses to keep each device's ``k`` slots filled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from scarlib.aggregate import kdtree

__all__ = ["Topology", "knn", "radius"]

#: Upper bound on the number of pairwise distances held at once by the chunked search (elements).
CHUNK_ELEMENTS = 1 << 22
#: From this many devices per environment on, ``knn`` uses the grid search (``method="auto"``).
GRID_MIN_N = 400
#: ``knn(method=...)``: how the neighbours are found (the same result for every one).
METHODS = ("auto", "brute", "grid", "kdtree")
#: Mean number of devices per grid cell the cell side is chosen for.
GRID_CELL_OCCUPANCY = 4.0
#: Upper bound on the number of candidate distances held at once by the grid search (elements).
GRID_ELEMENTS = 1 << 23


@dataclass
class Topology:
    """Per-environment neighbour lists, sorted by distance ascending (ties by lower index), self excluded.

    Example:
        >>> t = knn(torch.rand(2, 10, 2), k=3)
        >>> t.idx.shape, t.mask.shape, t.vec.shape, t.dist.shape  # [B,N,K], [B,N,K], [B,N,K,2], [B,N,K]
        (torch.Size([2, 10, 3]), torch.Size([2, 10, 3]), torch.Size([2, 10, 3, 2]), torch.Size([2, 10, 3]))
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

    def masked(self, alive: Tensor) -> Topology:
        """This topology without the dead devices (``alive`` bool ``[B, N]``): a slot stays valid only when both
        its device and its neighbour are alive; the valid slots keep their order and move to the front, K is
        unchanged. Dead neighbours are not replaced (``knn(..., alive=alive)`` picks the nearest alive ones).

        Example:
            >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [3, 0]]])     # 0 - 1 - 2 - 3
            >>> t = radius(pos, 1.5).masked(torch.tensor([[True, True, False, True]]))
            >>> t.idx.tolist(), t.mask.tolist()                              # 2 is gone: 1 and 3 lose a neighbour
            ([[[1, 0], [0, 1], [2, 2], [3, 3]]], [[[True, False], [True, False], [False, False], [False, False]]])
        """
        b, n, k = self.idx.shape
        if alive.shape != (b, n):
            raise ValueError(f"alive must be [B={b}, N={n}], got {tuple(alive.shape)}")
        alive = alive.to(self.idx.device).bool()
        nb_alive = alive.reshape(-1).index_select(0, self.flat_idx).view(b, n, k)
        mask = self.mask & nb_alive & alive[:, :, None]
        order = (~mask).to(torch.uint8).argsort(dim=2, stable=True)  # valid slots first, in their order
        mask = mask.gather(2, order)
        own = torch.arange(n, device=self.idx.device).view(1, n, 1)
        idx = torch.where(mask, self.idx.gather(2, order), own)
        vec = torch.where(mask[..., None], self.vec.gather(2, order[..., None].expand(b, n, k, 2)), 0.0)
        dist = torch.where(mask, self.dist.gather(2, order), 0.0)
        return Topology(idx=idx, mask=mask, vec=vec, dist=dist)

    def to(self, device: torch.device | str) -> Topology:
        """Move to ``device``."""
        return Topology(self.idx.to(device), self.mask.to(device), self.vec.to(device), self.dist.to(device))


# ------------------------------------------------------------------------------------------------------------
# pairwise distances, chunked by rows


def _chunk_rows(b: int, n: int, chunk_elements: int | None) -> int:
    budget = CHUNK_ELEMENTS if chunk_elements is None else chunk_elements
    return max(1, min(n, budget // max(1, b * n)))


def _candidate_distances(positions: Tensor, start: int, stop: int, dead: Tensor | None = None) -> Tensor:
    """Squared distances ``[B, stop-start, N]`` from rows ``start:stop`` to all devices; +inf on self (and on the
    ``dead [B, N]`` devices)."""
    x, y = positions[..., 0], positions[..., 1]
    d2 = x[:, None, :] - x[:, start:stop, None]
    dy = y[:, None, :] - y[:, start:stop, None]
    d2.mul_(d2).add_(dy.mul_(dy))
    rows = torch.arange(start, stop, device=positions.device)
    d2[:, rows - start, rows] = float("inf")
    if dead is not None:
        d2.masked_fill_(dead[:, None, :], float("inf"))
    return d2


def _exact_smallest(d2: Tensor, k: int) -> Tensor:
    """Indices ``[B, C, k]`` of the k smallest entries per row, sorted by (value, index) exactly."""
    if k < d2.shape[-1]:
        # fast path: when the k+1 smallest values of every row are distinct, topk's answer is the only one
        vals, idx = torch.topk(d2, k + 1, dim=-1, largest=False, sorted=True)
        if bool((vals[..., 1:] > vals[..., :-1]).all()):
            return idx[..., :k]
    return _exact_smallest_ties(d2, k)


def _exact_smallest_ties(d2: Tensor, k: int) -> Tensor:
    """:func:`_exact_smallest` for rows with ties: the lowest indices win among equal values."""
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


def _brute_knn_idx(positions: Tensor, k: int, chunk_elements: int | None, dead: Tensor | None = None) -> Tensor:
    """Exact ``[B, N, k]`` neighbour indices (``k <= N-1``) by the row-chunked brute force (``dead`` devices
    last, at +inf)."""
    b, n, _ = positions.shape
    rows = _chunk_rows(b, n, chunk_elements)
    parts = [
        _exact_smallest(_candidate_distances(positions, start, min(n, start + rows), dead), k)
        for start in range(0, n, rows)
    ]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def _brute_rows(
    positions: Tensor, rows: Tensor, k: int, chunk_elements: int | None, dead: Tensor | None = None
) -> Tensor:
    """Exact neighbour indices ``[R, k]`` of the flat devices ``rows`` (``env * N + i``), brute force (``dead
    [B, N]`` devices last, at +inf)."""
    b, n, _ = positions.shape
    x, y = positions[..., 0], positions[..., 1]
    budget = CHUNK_ELEMENTS if chunk_elements is None else chunk_elements
    step = max(1, budget // n)
    out = []
    for start in range(0, rows.numel(), step):
        r = rows[start : start + step]
        env, i = r // n, r % n
        d2 = x[env] - x[env, i, None]  # same arithmetic as _candidate_distances, so the same bits
        dy = y[env] - y[env, i, None]
        d2.mul_(d2).add_(dy.mul_(dy))
        d2[torch.arange(r.numel(), device=r.device), i] = float("inf")
        if dead is not None:
            d2.masked_fill_(dead[env], float("inf"))
        out.append(_exact_smallest(d2[None], k)[0])
    return torch.cat(out) if out else torch.zeros(0, k, dtype=torch.long, device=positions.device)


def _grid_runs(positions: Tensor) -> tuple[Tensor, ...] | None:
    """The uniform grid of :func:`_grid_knn_idx`: devices in cell order, each device's three runs of candidate
    cells (start, length), the widest run, and the squared distance within which a neighbour is surely inside
    its 3x3 block; ``None`` when the layout is too degenerate or clustered for the grid to pay."""
    b, n, _ = positions.shape
    dev, dt = positions.device, positions.dtype
    p = b * n
    flat = positions.reshape(p, 2)
    lo, hi = positions.amin(1), positions.amax(1)  # [B, 2]
    ext = hi - lo
    area = ext[:, 0] * ext[:, 1]
    side = torch.maximum((area * (GRID_CELL_OCCUPANCY / n)).sqrt(), ext.amax(1) * (GRID_CELL_OCCUPANCY / n))
    tiny = torch.finfo(dt).tiny ** 0.5
    side = side.clamp_min(tiny)
    gx = (ext[:, 0] / side).floor().long().add_(1)
    gy = (ext[:, 1] / side).floor().long().add_(1)
    ncell = gx * gy
    off = torch.cumsum(ncell, 0) - ncell
    total = int(ncell.sum())
    if total > 8 * p + 64:  # degenerate extents (huge coordinates, NaN): not worth it
        return None
    env = torch.arange(b, device=dev).repeat_interleave(n)
    rel = (positions - lo[:, None, :]) / side[:, None, None]
    c = rel.floor().long().reshape(p, 2)
    cx = torch.minimum(c[:, 0].clamp_min(0), gx[env] - 1)
    cy = torch.minimum(c[:, 1].clamp_min(0), gy[env] - 1)
    gxe, gye, offe = gx[env], gy[env], off[env]
    cell = offe + cy * gxe + cx
    order = torch.argsort(cell)
    counts = torch.bincount(cell, minlength=total)
    starts = torch.cumsum(counts, 0) - counts
    # three runs of cells per device: rows cy-1, cy, cy+1, columns cx-1..cx+1 (contiguous in cell order)
    rows3 = cy[:, None] + torch.arange(-1, 2, device=dev)  # [P, 3]
    row_ok = (rows3 >= 0) & (rows3 < gye[:, None])
    base = offe[:, None] + rows3.clamp(min=0) * gxe[:, None]
    c0 = (base + (cx - 1).clamp_min(0)[:, None]).clamp(max=total - 1)
    c1 = (base + torch.minimum(cx + 1, gxe - 1)[:, None]).clamp(max=total - 1)
    run_start = starts[c0]
    run_len = torch.where(row_ok, starts[c1] + counts[c1] - run_start, 0)
    width = int(run_len.max())
    if width == 0 or 12 * width > n:  # clustered: the 3x3 blocks hold a good part of the env anyway
        return None
    x, y = flat[:, 0], flat[:, 1]
    s = side[env]
    # a device outside the 3x3 block is at least r_safe away (less a margin for rounding)
    r_safe = torch.stack(
        [
            x - (lo[env, 0] + (cx - 1) * s),
            (lo[env, 0] + (cx + 2) * s) - x,
            y - (lo[env, 1] + (cy - 1) * s),
            (lo[env, 1] + (cy + 2) * s) - y,
        ],
        -1,
    ).amin(-1)
    scale = torch.maximum(lo.abs().amax(1), hi.abs().amax(1))[env]
    r_safe = r_safe - 1e-3 * s - 64 * torch.finfo(dt).eps * scale
    r2 = torch.where(r_safe > 0, r_safe.clamp_min(0).square(), -1.0)
    return order, run_start, run_len, torch.tensor(width), r2, x, y


def _grid_knn_idx(positions: Tensor, k: int, chunk_elements: int | None, dead: Tensor | None = None) -> Tensor | None:
    """Exact ``[B, N, k]`` neighbour indices by a uniform grid, or ``None`` when the layout is too clustered
    for the grid to pay (the caller then uses the brute force). ``dead`` devices are no candidates: a row whose
    block holds fewer than ``k + 1`` alive ones fails the exactness check and goes to the brute force."""
    runs = _grid_runs(positions)
    if runs is None:
        return None
    order, run_start, run_len, w, r2, x, y = runs
    b, n, _ = positions.shape
    p, dev, width = b * n, positions.device, int(w)
    dead_flat = None if dead is None else dead.reshape(-1)
    slot = torch.arange(width, device=dev)
    kk = min(k + 1, 3 * width)
    step = max(1, GRID_ELEMENTS // (3 * width))
    idx_parts, ok_parts = [], []
    for start in range(0, p, step):
        stop = min(p, start + step)
        rs, rl = run_start[start:stop], run_len[start:stop]
        m = stop - start
        cand = order[(rs[:, :, None] + slot).clamp_(max=p - 1)].reshape(m, 3 * width)
        invalid = (slot >= rl[:, :, None]).reshape(m, 3 * width)
        invalid |= cand == torch.arange(start, stop, device=dev)[:, None]
        if dead_flat is not None:
            invalid |= dead_flat[cand]
        d2 = x[cand] - x[start:stop, None]  # same arithmetic as _candidate_distances, so the same bits
        dy = y[cand] - y[start:stop, None]
        d2.mul_(d2).add_(dy.mul_(dy))
        d2.masked_fill_(invalid, float("inf"))
        vals, sel = torch.topk(d2, kk, dim=-1, largest=False, sorted=True)
        # provably exact: distinct k nearest, a strictly farther (k+1)-th, the k-th nearer than the block edge
        if kk > k:
            ok = (vals[:, 1:] > vals[:, :-1]).all(-1) & (vals[:, k - 1] < r2[start:stop])
        else:
            ok = torch.zeros(m, dtype=torch.bool, device=dev)
        idx_parts.append(cand.gather(1, sel[:, :k]) % n)
        ok_parts.append(ok)
    idx = idx_parts[0] if len(idx_parts) == 1 else torch.cat(idx_parts)
    ok = ok_parts[0] if len(ok_parts) == 1 else torch.cat(ok_parts)
    bad = torch.nonzero(~ok).view(-1)
    if bad.numel():
        idx[bad] = _brute_rows(positions, bad, k, chunk_elements, *(() if dead is None else (dead,)))
    return idx.view(b, n, k)


def _finish(positions: Tensor, idx: Tensor, mask: Tensor) -> Topology:
    b, n, k = idx.shape
    own = torch.arange(n, device=positions.device).view(1, n, 1).expand(b, n, k)
    idx = torch.where(mask, idx, own)
    flat = (idx + torch.arange(b, device=idx.device).view(b, 1, 1) * n).reshape(-1)
    nb = positions.reshape(b * n, 2).index_select(0, flat).view(b, n, k, 2)
    vec = torch.where(mask[..., None], nb - positions[:, :, None, :], 0.0)
    dist = (vec[..., 0] * vec[..., 0] + vec[..., 1] * vec[..., 1]).sqrt()
    return Topology(idx=idx, mask=mask, vec=vec, dist=dist)


def _from_edges(positions: Tensor, env: Tensor, src: Tensor, dst: Tensor, d2: Tensor, k: int | None) -> Topology:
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
    positions: Tensor,
    k: int = 5,
    symmetric: bool = False,
    chunk_elements: int | None = None,
    method: str = "auto",
    alive: Tensor | None = None,
) -> Topology:
    """Each device's ``k`` nearest other devices (directed), per environment; masked padding when N-1 < k.

    With ``alive`` (bool ``[B, N]``) only alive devices count: each alive device gets its ``k`` nearest *alive*
    others (masked padding when fewer are alive), a dead device has none; the same result as ``knn`` on the
    alive devices alone, for every ``method``.

    With ``symmetric=True`` the edge set is closed under reversal (i hears j if either is among the other's k
    nearest) and K grows to the maximum degree. ``chunk_elements`` bounds the brute force's memory (default:
    automatic). ``method``: ``"auto"`` (from ``GRID_MIN_N`` devices on: scipy's kd-tree on CPU when scipy is
    installed, else the grid), ``"brute"``, ``"grid"`` or ``"kdtree"``; all give identical results.

    Example:
        >>> pos = torch.rand(4, 100, 2)
        >>> topo = knn(pos, k=5)                 # topo.idx[b, i] = the 5 nearest to device i of env b
        >>> topo_u = knn(pos, k=5, symmetric=True)
        >>> line = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [3, 0]]])
        >>> knn(line, k=1, alive=torch.tensor([[True, False, True, True]])).idx[0, :, 0].tolist()  # 1 is dead
        [2, 1, 3, 2]
    """
    if positions.dim() != 3 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be [B, N, 2], got {tuple(positions.shape)}")
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not valid; allowed values: {list(METHODS)}")
    if method == "kdtree" and not kdtree.available():
        raise ValueError("method='kdtree' needs scipy (pip install scipy); allowed without it: auto, brute, grid")
    b, n, _ = positions.shape
    ke = min(k, n - 1)
    dev = positions.device
    if alive is not None and alive.shape != (b, n):
        raise ValueError(f"alive must be [B={b}, N={n}], got {tuple(alive.shape)}")
    dead = None if alive is None else ~alive.to(dev).bool()
    idx: Tensor | None
    if ke <= 0:
        idx = torch.zeros(b, n, 0, dtype=torch.long, device=dev)
    else:
        idx = None
        large = method == "auto" and n >= GRID_MIN_N
        if method == "kdtree" or (large and dev.type == "cpu" and kdtree.available()):
            idx = kdtree.kdtree_knn_idx(positions, ke, _brute_rows, chunk_elements, dead)
        elif method == "grid" or large:
            idx = _grid_knn_idx(positions, ke, chunk_elements, dead)
        if idx is None:
            idx = _brute_knn_idx(positions, ke, chunk_elements, dead)
    mask = torch.ones(b, n, ke, dtype=torch.bool, device=dev)
    if ke < k:  # fewer devices than slots: pad with masked slots
        idx = torch.cat([idx, torch.zeros(b, n, k - ke, dtype=torch.long, device=dev)], dim=2)
        mask = torch.cat([mask, torch.zeros(b, n, k - ke, dtype=torch.bool, device=dev)], dim=2)
    if dead is not None:  # too few alive others: the +inf picks (dead devices, or itself) that filled slots go
        mask = mask & (idx != torch.arange(n, device=dev).view(1, n, 1))
    topo = _finish(positions, idx, mask)
    if dead is not None:
        topo = topo.masked(~dead)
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
    positions: Tensor,
    r: float,
    max_neighbors: int | None = None,
    chunk_elements: int | None = None,
    alive: Tensor | None = None,
) -> Topology:
    """All other devices within range ``r`` (inclusive), nearest first; K = ``max_neighbors`` or the max
    degree.

    With ``max_neighbors`` smaller than a device's degree, its nearest ``max_neighbors`` are kept. With ``alive``
    (bool ``[B, N]``) only alive devices are linked (K: the alive devices' max degree).

    Example:
        >>> pos = torch.rand(2, 50, 2)
        >>> topo = radius(pos, 0.2)
        >>> bool((topo.dist[topo.mask] <= 0.2).all())
        True
    """
    b, n, _ = positions.shape
    rows = _chunk_rows(b, n, chunk_elements)
    if alive is not None and alive.shape != (b, n):
        raise ValueError(f"alive must be [B={b}, N={n}], got {tuple(alive.shape)}")
    alive = None if alive is None else alive.to(positions.device).bool()
    envs, srcs, dsts, d2s = [], [], [], []
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        d2 = _candidate_distances(positions, start, stop)
        near = d2.sqrt() <= r
        if alive is not None:
            near &= alive[:, None, :] & alive[:, start:stop, None]
        e, i, j = torch.nonzero(near, as_tuple=True)
        envs.append(e)
        srcs.append(i + start)
        dsts.append(j)
        d2s.append(d2[e, i, j])
    return _from_edges(positions, torch.cat(envs), torch.cat(srcs), torch.cat(dsts), torch.cat(d2s), max_neighbors)
