"""Record swarm episodes as MCAP files on Foxglove's maintained schemas (``foxglove-sdk`` encodes and writes).

- ``/swarm/points``: ``foxglove.PointCloud``, each step's agents as 16-byte points ``x, y, z`` float32 (z = 0),
  ``leader`` uint8 (only with a leader mask), ``alive`` uint8 (only with an alive mask: an open population; format
  3), ``env`` uint16: compact at any N, what :func:`read_recording` reads.
- ``/swarm``: ``foxglove.SceneUpdate`` of the first ``scene_max_agents // N`` environments (entity ``env/<b>``,
  a sphere of diameter δ per agent, leaders 2δ in red, dead devices δ/2 in grey, links as a ``LINE_LIST``); ~4 µs
  a sphere, so kept small.
- ``/metrics``: ``scarlib.Metrics`` (JSON schema, JSON): ``{"step": int, ...}``, null for non-finite values.

Metadata ``"scarlib"`` (run config, seed, ...), ``"scarlib.recording"`` (delta, dt, expected steps) and, from
``close()``, ``"scarlib.end"`` (complete or not, and why). ``log_time = publish_time = stamp = step * dt``.

Crash safety: chunks close at step boundaries and go to the OS at once: a killed run's file reads back to its
last chunk. A step's point cloud is written last, so an exception that interrupts ``add_step`` (Ctrl-C; SIGTERM
under the command-line entry points' signal policy, :func:`scarlib.process.terminate_as_interrupt`) leaves
no partial step: the reader keys steps on it. ``with`` and ``close()`` in a ``finally`` then end the file as
incomplete; recorders still open at interpreter exit are closed so by an atexit hook, registered while any is
open. The recorder installs no signal handlers (a process-wide policy belongs to the entry points).

Example::

    with McapRecorder("episode.mcap", {"seed": "0"}, delta=0.1) as rec:
        for t in range(100):
            rec.add_step(t, positions[t], leader_mask, metrics={"reward": 1.0})
    rec = read_recording("episode.mcap")   # rec.positions: [T, B, N, 2] float32
"""

from __future__ import annotations

import atexit
import json
import math
import os
import sys
import threading
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import foxglove  # imported before any recorder registers its exit hook: ours runs before the SDK's shutdown
import numpy as np
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from . import mcap_reader as _reader
from .mcap_reader import METRICS_TOPIC, POINTS_TOPIC, SWARM_TOPIC, Recording, read_recording, recording_summary

__all__ = [
    "McapRecorder",
    "Recording",
    "StepEncoder",
    "read_recording",
    "recording_summary",
    "METRICS_SCHEMA",
    "SWARM_TOPIC",
    "POINTS_TOPIC",
    "METRICS_TOPIC",
]

FRAME_ID = "world"
METRICS_SCHEMA: dict[str, Any] = {
    "title": "scarlib.Metrics",
    "type": "object",
    "required": ["step"],
    "description": "Scalar metrics of one environment step (null for non-finite values)",
    "properties": {"step": {"type": "integer", "minimum": 0, "description": "Environment step"}},
    "additionalProperties": {"type": ["number", "null"]},
}
_POINT = np.dtype(
    {
        "names": ["x", "y", "z", "leader", "alive", "env"],
        "formats": ["<f4", "<f4", "<f4", "u1", "u1", "<u2"],
        "offsets": [0, 4, 8, 12, 13, 14],
        "itemsize": 16,
    }
)
_T = fm.PackedElementFieldNumericType
assert _POINT.fields is not None  # a structured dtype
_KINDS = (("x", _T.Float32), ("y", _T.Float32), ("z", _T.Float32), ("leader", _T.Uint8), ("alive", _T.Uint8))
_FIELDS = {
    (lead, alive): [
        fm.PackedElementField(name=n, offset=_POINT.fields[n][1], type=t)
        for n, t in (*_KINDS, ("env", _T.Uint16))
        if (lead or n != "leader") and (alive or n != "alive")
    ]
    for lead in (True, False)
    for alive in (True, False)
}
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_AGENT, _LEADER = fm.Color(r=0.12, g=0.47, b=0.71, a=0.9), fm.Color(r=0.89, g=0.10, b=0.11, a=1.0)
_LINK = fm.Color(r=0.5, g=0.5, b=0.5, a=0.6)
_DEAD = fm.Color(r=0.6, g=0.6, b=0.6, a=0.5)


def open_channel(topic: str, context: foxglove.Context) -> foxglove.Channel:
    """A channel of ``topic`` with its schema (the SDK's own for foxglove types), in a file's or server's context."""
    if topic == METRICS_TOPIC:  # a dict schema: JSON encoding, named by its title
        return foxglove.Channel(topic, schema=METRICS_SCHEMA, context=context)
    kinds: dict[str, type[fm.PointCloud] | type[fm.SceneUpdate]] = {
        POINTS_TOPIC: fm.PointCloud,
        SWARM_TOPIC: fm.SceneUpdate,
    }
    schema = kinds[topic].get_schema()
    return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=context)


def _to_numpy(x: Any) -> np.ndarray:
    return np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x)  # torch without importing it


def _finite(value: Any) -> float | None:
    return v if math.isfinite(v := float(value.item() if hasattr(value, "item") else value)) else None


class StepEncoder:
    """One step of all environments -> ``(log_time_ns, [(topic, bytes), ...])``; shared by file and live view."""

    def __init__(
        self, delta: float | None = None, *, links: bool = False, dt: float = 1.0, scene_max_agents: int = 200
    ) -> None:
        self.size, self.links, self.dt, self.scene_max_agents = delta, links, float(dt), int(scene_max_agents)

    def encode(
        self,
        step: int,
        positions: Any,
        leader_mask: Any = None,
        metrics: Mapping[str, Any] | None = None,
        neighbours: tuple[Any, Any] | None = None,
        alive: Any = None,
    ) -> tuple[int, list[tuple[str, bytes]]]:
        pos = _to_numpy(positions).astype(np.float32, copy=False)
        pos = pos[None] if pos.ndim == 2 else pos
        if pos.ndim != 3 or pos.shape[-1] != 2 or pos.shape[0] > 65536:
            raise ValueError(f"positions must be [B, N, 2] with B <= 65536, got {tuple(pos.shape)}")
        b, n = pos.shape[:2]
        lead = None if leader_mask is None else _to_numpy(leader_mask).astype(bool).reshape(b, n)
        live = None if alive is None else _to_numpy(alive).astype(bool).reshape(b, n)
        if self.size is None:  # default agent size: 1/40 of the first frame's extent
            finite = pos[np.isfinite(pos).all(-1)]
            self.size = (float(np.ptp(finite, axis=0).max()) / 40.0 if finite.size else 0.0) or 0.1
        ns = int(round(step * self.dt * 1e9))
        stamp = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        points = np.zeros(b * n, _POINT)
        points["x"], points["y"], points["env"] = pos[..., 0].ravel(), pos[..., 1].ravel(), np.repeat(np.arange(b), n)
        if lead is not None:
            points["leader"] = lead.ravel()
        if live is not None:
            points["alive"] = live.ravel()
        cloud = fm.PointCloud(
            timestamp=stamp,
            frame_id=FRAME_ID,
            pose=_ORIGIN,
            point_stride=_POINT.itemsize,
            fields=_FIELDS[lead is not None, live is not None],
            data=points.tobytes(),
        )
        out = []
        envs = min(b, self.scene_max_agents // max(n, 1))
        if envs:
            nbrs = [_to_numpy(a).reshape(b, n, -1) for a in neighbours] if neighbours and self.links else None
            out.append((SWARM_TOPIC, self._scene(stamp, pos[:envs], lead, nbrs, live)))
        values = {"step": int(step), **{str(k): _finite(v) for k, v in (metrics or {}).items()}}
        out.append((METRICS_TOPIC, json.dumps(values, separators=(",", ":"), allow_nan=False).encode()))
        out.append((POINTS_TOPIC, cloud.encode()))  # last: a step exists for the reader once its points are written
        return ns, out

    def _scene(
        self,
        stamp: fm.Timestamp,
        pos: np.ndarray,
        lead: np.ndarray | None,
        nbrs: list[np.ndarray] | None,
        live: np.ndarray | None = None,
    ) -> bytes:
        s = float(self.size or 0.1)
        sizes = {"agent": fm.Vector3(x=s, y=s, z=s), "leader": fm.Vector3(x=2 * s, y=2 * s, z=2 * s)}
        sizes["dead"] = fm.Vector3(x=s / 2, y=s / 2, z=s / 2)
        colors = {"agent": _AGENT, "leader": _LEADER, "dead": _DEAD}
        entities = []
        for b, xy in enumerate(pos):
            is_lead = lead[b] if lead is not None else np.zeros(len(xy), bool)
            is_dead = ~live[b] if live is not None else np.zeros(len(xy), bool)
            kind = np.where(is_dead, "dead", np.where(is_lead, "leader", "agent"))
            ok = np.isfinite(xy).all(-1)  # non-finite agents are left out of the scene (kept in the cloud)
            spheres = [
                fm.SpherePrimitive(
                    pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0), orientation=_IDENTITY),
                    size=sizes[kd],
                    color=colors[kd],
                )
                for (x, y), kd in zip(xy[ok].tolist(), kind[ok].tolist(), strict=True)
            ]
            meta = [fm.KeyValuePair(key="n_agents", value=str(len(xy)))]
            if live is not None:
                meta.append(fm.KeyValuePair(key="dead", value=json.dumps(np.flatnonzero(is_dead).tolist())))
            if lead is not None:
                meta.append(fm.KeyValuePair(key="leaders", value=json.dumps(np.flatnonzero(lead[b]).tolist())))
            lines = []
            if nbrs is not None:
                i, j = np.nonzero(nbrs[1][b].astype(bool))
                k = nbrs[0][b][i, j].astype(np.int64)
                keep = (k >= 0) & (k < len(ok)) & ok[i] & ok[np.clip(k, 0, len(ok) - 1)]  # no link to a NaN agent
                ends = np.stack([xy[i[keep]], xy[k[keep]]], axis=1).reshape(-1, 2).tolist()
                lines.append(
                    fm.LinePrimitive(
                        type=fm.LinePrimitiveLineType.LineList,
                        pose=_ORIGIN,
                        thickness=s / 5,
                        points=[fm.Point3(x=x, y=y, z=0.0) for x, y in ends],
                        color=_LINK,
                    )
                )
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id=FRAME_ID,
                    id=f"env/{b}",
                    lifetime=fm.Duration(0, 0),
                    metadata=meta,
                    spheres=spheres,
                    lines=lines,
                )
            )
        return fm.SceneUpdate(entities=entities).encode()


# -- crash safety: an exit hook from the first recorder opened to the last closed ------------------------------

_OPEN: weakref.WeakSet[McapRecorder] = weakref.WeakSet()
_LOCK = threading.RLock()


def _close_all() -> None:
    for rec in list(_OPEN):
        rec._close(complete=False, reason="the process exited before close()")


class McapRecorder:
    """Write swarm episodes to an MCAP file (channels in the module docstring).

    Args:
        path: output ``.mcap`` file (parent directories are created; an existing file is replaced).
        metadata: run description, the ``"scarlib"`` metadata record (values converted to str).
        delta: collision distance δ, the spheres' diameter; default 1/40 of the first frame's extent.
        links: draw neighbour links in the scene when ``add_step`` gets ``neighbours``.
        chunk_size: uncompressed bytes after which the chunk is closed and flushed, at a step boundary.
        dt: simulation seconds per step, for timestamps.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        expected_steps: ``add_step`` calls of a whole episode (``steps + 1`` with the spawn layout), or None.
        scene_max_agents: the ``/swarm`` scene holds the first ``scene_max_agents // N`` environments.
        live: a :class:`~scarlib.logging.live.LiveView` that gets the same messages.

    A file reads back complete only with its footer and an end record saying so: from a normal ``close()``
    (no exit hook, no exception propagating, not ``complete=False``) with ``expected_steps`` reached.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        delta: float | None = None,
        links: bool = False,
        chunk_size: int = 64 * 1024,
        dt: float = 1.0,
        compression: str = "zstd",
        expected_steps: int | None = None,
        scene_max_agents: int = 200,
        live: Any = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.delta = None if delta is None else float(delta)
        self.expected_steps = None if expected_steps is None else int(expected_steps)
        self.chunk_size, self.live = int(chunk_size), live
        self.encoder = StepEncoder(self.delta, links=links, dt=dt, scene_max_agents=scene_max_agents)
        self.steps_written = self._pending_bytes = 0
        self.closed = False
        self._channels: dict[str, foxglove.Channel] = {}
        self._context = foxglove.Context()  # this file's channels only
        self._file = open(self.path, "wb")  # ours, to fsync it at close
        options = MCAPWriteOptions(
            compression={"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[compression],
            compression_level=1,
            compression_threads=0,  # fast zstd, in this thread
            chunk_size=None,
            profile="",  # chunks are closed by us, at step boundaries
            disable_seeking=True,
        )  # a chunk goes out whole: no placeholder header on disk
        self._writer = foxglove.open_mcap(self._file, context=self._context, writer_options=options)
        self._writer.write_metadata(_reader.METADATA_NAME, {str(k): str(v) for k, v in (metadata or {}).items()})
        info = {
            "delta": "" if delta is None else repr(self.delta),
            "dt": repr(float(dt)),
            "links": str(links),
            "expected_steps": "" if expected_steps is None else str(self.expected_steps),
        }
        self._writer.write_metadata(
            _reader.RECORDING_INFO_NAME,
            {**info, _reader.END_RECORD_KEY: "true", _reader.FORMAT_KEY: _reader.FORMAT_VERSION},
        )
        self._writer.flush()  # header + metadata on disk (schemas and channels go with the first chunk)
        with _LOCK:
            _OPEN.add(self)
            atexit.unregister(_close_all)  # registered once
            atexit.register(_close_all)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        reason = "" if exc_type is None else f"the with block raised {exc_type.__name__}"
        self.close(None if exc_type is None else False, reason)

    def add_step(
        self,
        step: int,
        positions: Any,
        leader_mask: Any = None,
        metrics: Mapping[str, float] | None = None,
        neighbours: tuple[Any, Any] | None = None,
        alive: Any = None,
    ) -> None:
        """Record one step of all environments: ``positions [B, N, 2]`` (or ``[N, 2]``), torch or numpy;
        ``leader_mask [B, N]`` bool or None; ``metrics`` scalars; ``neighbours = (idx, mask) [B, N, K]``;
        ``alive [B, N]`` bool or None (an open population: dead devices are recorded as such)."""
        if self.closed:
            raise RuntimeError(f"McapRecorder({self.path}) is closed")
        ns, messages = self.encoder.encode(step, positions, leader_mask, metrics, neighbours, alive)
        for topic, data in messages:
            if topic not in self._channels:  # opened on first use: no /swarm channel for large swarms
                self._channels[topic] = open_channel(topic, self._context)
            self._channels[topic].log(data, log_time=ns)
            self._pending_bytes += len(data)
        self.steps_written += 1
        if self._pending_bytes >= self.chunk_size:
            self.flush()
        if self.live is not None:
            self.live.publish(messages)

    def flush(self) -> None:
        """Close the current chunk (if it holds messages) and push everything to the OS."""
        if not self.closed:
            self._writer.flush()
            self._pending_bytes = 0

    def close(self, complete: bool | None = None, reason: str = "") -> None:
        """Write the end record (``complete=None``: complete unless an exception is propagating, as in a failed
        rollout's ``finally``, or ``expected_steps`` was not reached; ``reason``: why not), summary and footer."""
        if complete is None:
            error = sys.exc_info()[0]
            complete, reason = (True, reason) if error is None else (False, f"closed while {error.__name__} was raised")
        elif not complete:
            reason = reason or "closed as incomplete by the writer"
        if complete and self.expected_steps is not None and self.steps_written != self.expected_steps:
            complete, reason = False, f"{self.steps_written} of {self.expected_steps} steps written"
        self._close(complete=complete, reason=reason)

    def _close(self, complete: bool, reason: str = "") -> None:
        with _LOCK:
            if self.closed:
                return
            self.closed = True
            _OPEN.discard(self)
            last = not _OPEN
        try:
            self._writer.flush()  # the pending chunk goes before the end record
            end = {"complete": str(bool(complete)).lower(), "steps": str(self.steps_written)}
            self._writer.write_metadata(_reader.END_RECORD_NAME, end if complete else {**end, "reason": reason})
            self._writer.close()
            for channel in self._channels.values():
                channel.close()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
            if last:
                atexit.unregister(_close_all)

    def __del__(self) -> None:  # best effort if the user forgot close()
        try:
            if not self.closed:
                self._close(complete=False, reason="never closed (garbage-collected)")
        except Exception:  # never raise from a finalizer
            pass
