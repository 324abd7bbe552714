"""k-nearest neighbours by scipy's kd-tree, with the brute force's exact answer (``knn(method="kdtree")``).

Why: at N >= 1,000 a kd-tree query (C++, no padding) is several times faster than the uniform grid, whose
candidate blocks are padded to the densest block of the whole batch. The tree only *proposes* candidates: their
squared distances are recomputed here with the brute force's arithmetic (the same float32 bits), sorted by
(distance, index), and a row is kept only when that is provably the exact answer: its k nearest distinct and a
strictly farther (k+1)-th, with a margin above the tree's own float64 rounding. Every other row (ties, clumps of
coincident devices) is recomputed by the brute force, so the result equals ``method="brute"`` bit for bit,
ties to the lower index.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["available", "kdtree_knn_idx"]


def available() -> bool:
    """Whether scipy (``scipy.spatial.cKDTree``) can be imported."""
    try:
        from scipy.spatial import cKDTree  # noqa: F401
    except ImportError:
        return False
    return True


def kdtree_knn_idx(
    positions: Tensor, k: int, brute_rows, chunk_elements: int | None = None, dead: Tensor | None = None
) -> Tensor:
    """Exact ``[B, N, k]`` neighbour indices (``1 <= k <= N-1``); ``brute_rows(positions, rows, k, chunk,
    dead)`` recomputes the flat rows (``env * N + i``) the tree cannot settle.

    With ``dead [B, N]`` each environment's tree holds its alive devices only, so the neighbours found are the
    nearest alive ones; the rows of dead devices are left as they come (their device's own index: the caller
    masks them), and an environment with too few alive devices for the tree goes to the brute force.

    Example::

        from scarlib.aggregate.topology import _brute_rows
        idx = kdtree_knn_idx(torch.rand(2, 1000, 2), 5, _brute_rows)    # == knn(..., method="brute").idx
    """
    import numpy as np
    from scipy.spatial import cKDTree

    b, n, _ = positions.shape
    kk = min(k + 1, n - 1)  # one more than asked: the exactness check needs the next distance
    pts = positions.detach().cpu().numpy().astype(np.float64)  # numpy, not torch: no OpenMP pool woken here
    cand = np.empty((b, n, kk + 1), dtype=np.int64)
    workers = max(1, torch.get_num_threads())
    dead_np = None if dead is None else dead.detach().cpu().numpy()
    forced = np.zeros((b, n), dtype=bool)  # rows sent to the brute force whatever the tree says
    for e in range(b):  # one tree per environment (a loop over environments, not agents)
        if dead_np is None:
            _, cand[e] = cKDTree(pts[e]).query(pts[e], k=kk + 1, workers=workers)
            continue
        keep = np.flatnonzero(~dead_np[e])
        cand[e] = np.arange(n)[:, None]
        if keep.size < kk + 1:
            forced[e, keep] = True
        elif keep.size:
            _, sub = cKDTree(pts[e, keep]).query(pts[e, keep], k=kk + 1, workers=workers)
            cand[e, keep] = keep[sub]
    cand_t = torch.from_numpy(cand).to(positions.device)
    rows = torch.arange(n, device=positions.device).view(1, n)
    env = torch.arange(b, device=positions.device).view(b, 1, 1)
    flat = positions.reshape(b * n, 2)
    x, y = flat[:, 0], flat[:, 1]
    idx = cand_t[..., 1:]  # the tree's order: itself first, then by float64 distance
    glob, me = env * n + idx, (env * n + rows.unsqueeze(-1))
    vals = x[glob] - x[me]  # the brute force's arithmetic: the same float32 bits
    dy = y[glob] - y[me]
    vals.mul_(vals).add_(dy.mul_(dy))
    # kept only when provably the brute force's answer: the tree put the device itself first, and its own
    # distances strictly increase (no tie to break by index) with the (k+1)-th clear of the k-th by far more
    # than float64-vs-float32 rounding; every other row is recomputed by the brute force
    ok = (cand_t[..., 0] == rows) & (vals[..., 1:] > vals[..., :-1]).all(-1)
    if kk > k:
        # float32 d2 of float32 coordinates is off the exact (float64) one by < ~4·eps·|coord|·d + eps·d²
        eps, coord = torch.finfo(positions.dtype).eps, positions.abs().amax(dim=(1, 2)).view(b, 1)
        far = vals[..., k]
        ok &= far - vals[..., k - 1] > 32 * eps * (coord * far.sqrt() + far)
    if dead is not None:
        ok = (ok | dead.to(ok.device)) & ~torch.from_numpy(forced).to(ok.device)
    out = idx[..., :k].reshape(b * n, k).clone()
    bad = torch.nonzero(~ok.reshape(-1)).view(-1)
    if bad.numel():
        out[bad] = brute_rows(positions, bad, k, chunk_elements, *(() if dead is None else (dead,)))
    return out.view(b, n, k)
