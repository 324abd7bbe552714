"""Render swarm snapshots (PNG) and episodes (GIF) with matplotlib's Agg canvas (no display, no pyplot state).

Example::

    render_png(positions[-1], "last.png", delta=0.1, leader=leader)   # positions: [N, 2]
    render_gif(positions, "episode.gif", delta=0.1, fps=10)           # positions: [T, N, 2]
    render_recording("recordings/eval_0.mcap", "renders/")            # {"gif", "first", "last"}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import imageio.v3 as iio
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

__all__ = ["render_png", "render_gif", "render_recording"]

AGENT_COLOR = "#1f77b4"
LEADER_COLOR = "#d62728"
FIGSIZE = (5.0, 5.0)
DPI = 100


def _np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _limits(positions: np.ndarray, delta: float | None) -> tuple[float, float, float, float]:
    """Square axis limits covering every (finite) position of ``positions [..., 2]``, with a margin."""
    pts = positions.reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(-1)]
    if len(pts) == 0:
        return -1.0, 1.0, -1.0, 1.0
    lo, hi = pts.min(0), pts.max(0)
    centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
    half = half * 1.08 + (delta or 0.0) + 1e-6
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def _new_figure() -> tuple[Figure, Any]:
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    return fig, ax


def _draw(
    ax: Any,
    pos: np.ndarray,
    limits: tuple[float, float, float, float],
    *,
    delta: float | None,
    leader: np.ndarray | None,
    title: str | None,
    neighbours: tuple[Any, Any] | None = None,
) -> None:
    ax.cla()
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.25)
    lead = np.zeros(len(pos), dtype=bool) if leader is None else _np(leader).astype(bool).reshape(len(pos))
    if neighbours is not None:
        idx, mask = (_np(a) for a in neighbours)
        i, j = np.nonzero(mask.reshape(len(pos), -1))
        k = idx.reshape(len(pos), -1)[i, j]
        ok = (k >= 0) & (k < len(pos))
        segments = np.stack([pos[i[ok]], pos[k[ok]]], axis=1)
        ax.add_collection(
            LineCollection(
                segments,  # type: ignore[arg-type]  # stubs reject (M, 2, 2) arrays
                colors="0.6",
                linewidths=0.6,
                alpha=0.7,
                zorder=1,
            )
        )
    if delta:
        finite = pos[np.isfinite(pos).all(-1)]
        circles = [Circle((float(x), float(y)), radius=delta / 2) for x, y in finite]
        ax.add_collection(PatchCollection(circles, facecolor=AGENT_COLOR, edgecolor=AGENT_COLOR, alpha=0.15, zorder=2))
    ax.scatter(pos[~lead, 0], pos[~lead, 1], s=12, c=AGENT_COLOR, zorder=3, label="agent")
    if lead.any():
        ax.scatter(pos[lead, 0], pos[lead, 1], s=160, c=LEADER_COLOR, marker="*", zorder=4, label="leader")
    if title:
        ax.set_title(title)


def _frame(fig: Figure) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(cast(FigureCanvasAgg, fig.canvas).buffer_rgba())[..., :3].copy()  # _new_figure's canvas


def render_png(
    positions: Any,
    path: str | Path,
    *,
    delta: float | None = None,
    leader: Any = None,
    title: str | None = None,
    neighbours: tuple[Any, Any] | None = None,
) -> Path:
    """Draw one snapshot of ``positions [N, 2]`` to a PNG (500x500 px).

    Agents are dots, with their collision disc (radius δ/2) when ``delta`` is given; leaders (``leader [N]``
    bool) are red stars; ``neighbours = (idx [N, K], mask [N, K])`` draws links.

    Example::

        render_png(env_positions[0], "snap.png", delta=0.1, title="step 0")
    """
    pos = _np(positions).astype(np.float64).reshape(-1, 2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = _new_figure()
    _draw(ax, pos, _limits(pos, delta), delta=delta, leader=leader, title=title, neighbours=neighbours)
    fig.savefig(path, format="png")
    return path


def render_gif(
    positions: Any,
    path: str | Path,
    *,
    delta: float | None = None,
    leader: Any = None,
    fps: float = 10,
    every: int = 1,
    title: str | None = None,
) -> Path:
    """Animate ``positions [T, N, 2]`` as a looping GIF (one frame every ``every`` steps, fixed axes).

    ``leader`` is ``[T, N]`` or ``[N]`` bool. The title shows the step counter (after ``title`` if given).

    Example::

        render_gif(rec.positions[:, 0], "episode.gif", delta=0.1, leader=rec.leader[:, 0], every=2)
    """
    pos = _np(positions).astype(np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must be [T, N, 2], got {pos.shape}")
    lead = None if leader is None else _np(leader).astype(bool)
    if lead is not None and lead.ndim == 1:
        lead = np.broadcast_to(lead, pos.shape[:2])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    limits = _limits(pos, delta)
    fig, ax = _new_figure()
    frames = []
    steps = range(0, len(pos), max(1, int(every)))
    for t in steps:
        label = f"step {t}/{len(pos) - 1}"
        _draw(
            ax,
            pos[t],
            limits,
            delta=delta,
            leader=None if lead is None else lead[t],
            title=f"{title} — {label}" if title else label,
        )
        frames.append(_frame(fig))
    if not frames:
        raise ValueError("no frames to render")
    iio.imwrite(path, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def render_recording(mcap_path: str | Path, out_dir: str | Path, env: int = 0, every: int = 1) -> dict[str, Path]:
    """Render environment ``env`` of an MCAP recording: ``{"gif", "first", "last"}`` paths in ``out_dir``.

    Works on truncated recordings (whatever steps are complete). The collision radius comes from the
    recording's ``delta``.

    Example::

        render_recording("outputs/run/recordings/eval_0.mcap", "outputs/run/renders")
    """
    from .mcap_reader import read_recording

    rec = read_recording(mcap_path)
    if len(rec.steps) == 0:
        raise ValueError(f"{mcap_path}: no complete steps recorded")
    pos = rec.positions[:, env]
    lead = None if rec.leader is None else rec.leader[:, env]
    out = Path(out_dir)
    stem = f"{Path(mcap_path).stem}_env{env}"
    steps = rec.steps
    name = rec.metadata.get("task") or Path(mcap_path).stem
    limits_delta = rec.delta
    gif = render_gif(pos, out / f"{stem}.gif", delta=limits_delta, leader=lead, every=every, title=name)
    first = render_png(
        pos[0],
        out / f"{stem}_first.png",
        delta=limits_delta,
        leader=None if lead is None else lead[0],
        title=f"{name} — step {int(steps[0])}",
    )
    last = render_png(
        pos[-1],
        out / f"{stem}_last.png",
        delta=limits_delta,
        leader=None if lead is None else lead[-1],
        title=f"{name} — step {int(steps[-1])}",
    )
    return {"gif": gif, "first": first, "last": last}
