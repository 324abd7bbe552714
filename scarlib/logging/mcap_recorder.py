"""Record swarm episodes as MCAP files on Foxglove's maintained schemas (``foxglove-sdk`` encodes and writes).

Channels, each with its schema in the file:

- ``/swarm/points``: ``foxglove.PointCloud`` (protobuf), one per step, every agent of every environment as a
  16-byte point: ``x, y, z`` float32 (z = 0), ``leader`` uint8 (a field only when a leader mask was given),
  ``env`` uint16. Compact at any N; this is what :func:`read_recording` reads.
- ``/swarm``: ``foxglove.SceneUpdate`` (protobuf) of the first ``scene_max_agents // N`` environments (none
  when N is larger): an entity per environment (``env/<b>``), a sphere of diameter δ per agent (leaders 2δ,
  red), neighbour links as a ``LINE_LIST``. Spheres cost ~4 µs each, so this view is kept small.
- ``/metrics``: ``scarlib.Metrics`` (JSON schema, JSON): ``{"step": int, ...}`` (null for non-finite values).

plus metadata records ``"scarlib"`` (run config, seed, ...), ``"scarlib.recording"`` (delta, dt, expected
steps) and, written by ``close()``, ``"scarlib.end"`` (complete or not, and why). Times are simulation time:
``log_time = publish_time = message timestamp = step * dt`` seconds, in nanoseconds.

Crash safety: chunks close only at step boundaries and go to the OS at once, so a SIGKILLed run's file reads
back to its last chunk; open recorders are closed at exit and on SIGINT / SIGTERM (an ignored signal stays
ignored). Such a file, or one short of its steps, never reads back as complete. Importing this module installs
no handler: the first open recorder does, and the last one to close puts the previous ones back.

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
import signal
import sys
import threading
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import foxglove  # imported before any recorder registers its exit hook: ours runs before the SDK's shutdown
import numpy as np
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from scarlib.logging.mcap_reader import (
    END_RECORD_KEY,
    END_RECORD_NAME,
    METADATA_NAME,
    METRICS_TOPIC,
    POINTS_TOPIC,
    RECORDING_INFO_NAME,
    SWARM_TOPIC,
    Recording,
    read_recording,
    recording_summary,
)

__all__ = ["McapRecorder", "Recording", "StepEncoder", "read_recording", "recording_summary", "METRICS_SCHEMA",
           "SWARM_TOPIC", "POINTS_TOPIC", "METRICS_TOPIC"]

FRAME_ID = "world"
METRICS_SCHEMA: dict[str, Any] = {
    "title": "scarlib.Metrics", "type": "object", "required": ["step"],
    "description": "Scalar metrics of one environment step (null for non-finite values)",
    "properties": {"step": {"type": "integer", "minimum": 0, "description": "Environment step"}},
    "additionalProperties": {"type": ["number", "null"]},
}
_SCHEMAS = {  # topic -> (schema, message encoding): the SDK's own schemas for foxglove types
    POINTS_TOPIC: (fm.PointCloud.get_schema(), "protobuf"),
    SWARM_TOPIC: (fm.SceneUpdate.get_schema(), "protobuf"),
    METRICS_TOPIC: (foxglove.Schema(name="scarlib.Metrics", encoding="jsonschema",
                                    data=json.dumps(METRICS_SCHEMA).encode()), "json"),
}
_POINT = np.dtype({"names": ["x", "y", "z", "leader", "env"], "formats": ["<f4", "<f4", "<f4", "u1", "<u2"],
                   "offsets": [0, 4, 8, 12, 14], "itemsize": 16})
_T = fm.PackedElementFieldNumericType
_TYPES = {"x": _T.Float32, "y": _T.Float32, "z": _T.Float32, "leader": _T.Uint8, "env": _T.Uint16}
_FIELDS, _FIELDS_NO_LEADER = ([fm.PackedElementField(name=n, offset=_POINT.fields[n][1], type=t)
                               for n, t in _TYPES.items() if leader or n != "leader"] for leader in (True, False))
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_AGENT, _LEADER = fm.Color(r=0.12, g=0.47, b=0.71, a=0.9), fm.Color(r=0.89, g=0.10, b=0.11, a=1.0)
_LINK = fm.Color(r=0.5, g=0.5, b=0.5, a=0.6)


def open_channel(topic: str, context: foxglove.Context) -> foxglove.Channel:
    """A channel of ``topic`` with its schema, in ``context`` (a file's or a live server's)."""
    schema, encoding = _SCHEMAS[topic]
    return foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=context)


def _to_numpy(x: Any) -> np.ndarray:
    return np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x)  # torch without importing it


class StepEncoder:
    """One step of all environments -> ``(log_time_ns, [(topic, bytes), ...])``; shared by file and live view."""

    def __init__(self, delta: float | None = None, *, links: bool = False, dt: float = 1.0,
                 scene_max_agents: int = 200) -> None:
        self.size, self.links, self.dt, self.scene_max_agents = delta, links, float(dt), int(scene_max_agents)

    def encode(self, step: int, positions: Any, leader_mask: Any = None, metrics: Mapping[str, Any] | None = None,
               neighbours: tuple[Any, Any] | None = None) -> tuple[int, list[tuple[str, bytes]]]:
        pos = _to_numpy(positions).astype(np.float32, copy=False)
        pos = pos[None] if pos.ndim == 2 else pos
        if pos.ndim != 3 or pos.shape[-1] != 2 or pos.shape[0] > 65536:
            raise ValueError(f"positions must be [B, N, 2] with B <= 65536, got {tuple(pos.shape)}")
        b, n = pos.shape[:2]
        lead = None if leader_mask is None else _to_numpy(leader_mask).astype(bool).reshape(b, n)
        if self.size is None:  # default agent size: 1/40 of the first frame's extent
            finite = pos[np.isfinite(pos).all(-1)]
            extent = float(np.ptp(finite, axis=0).max()) if finite.size else 0.0
            self.size = extent / 40.0 if extent > 0 else 0.1
        ns = int(round(step * self.dt * 1e9))
        stamp = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        points = np.zeros(b * n, _POINT)
        points["x"], points["y"] = pos[..., 0].ravel(), pos[..., 1].ravel()
        points["env"] = np.repeat(np.arange(b), n)
        if lead is not None:
            points["leader"] = lead.ravel()
        cloud = fm.PointCloud(timestamp=stamp, frame_id=FRAME_ID, pose=_ORIGIN, point_stride=_POINT.itemsize,
                              fields=_FIELDS if lead is not None else _FIELDS_NO_LEADER,
                              data=points.tobytes())
        out = [(POINTS_TOPIC, cloud.encode())]
        envs = min(b, self.scene_max_agents // max(n, 1))
        if envs:
            nbrs = None
            if neighbours is not None and self.links:
                nbrs = [_to_numpy(a).reshape(b, n, -1)[:envs] for a in neighbours]
            out.append((SWARM_TOPIC, self._scene(stamp, pos[:envs], None if lead is None else lead[:envs], nbrs)))
        values = {"step": int(step), **{str(k): _finite(v) for k, v in (metrics or {}).items()}}
        out.append((METRICS_TOPIC, json.dumps(values, separators=(",", ":"), allow_nan=False).encode()))
        return ns, out

    def _scene(self, stamp: fm.Timestamp, pos: np.ndarray, lead: np.ndarray | None,
               nbrs: list[np.ndarray] | None) -> bytes:
        s = float(self.size or 0.1)
        small, big = fm.Vector3(x=s, y=s, z=s), fm.Vector3(x=2 * s, y=2 * s, z=2 * s)
        entities = []
        for b in range(pos.shape[0]):
            is_lead = lead[b] if lead is not None else np.zeros(pos.shape[1], bool)
            ok = np.isfinite(pos[b]).all(-1)  # non-finite agents are left out of the scene (kept in the cloud)
            spheres = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0), orientation=_IDENTITY),
                                          size=big if ld else small, color=_LEADER if ld else _AGENT)
                       for (x, y), ld in zip(pos[b][ok].tolist(), is_lead[ok].tolist(), strict=True)]
            meta = [fm.KeyValuePair(key="n_agents", value=str(pos.shape[1]))]
            if lead is not None:
                meta.append(fm.KeyValuePair(key="leaders", value=json.dumps(np.flatnonzero(lead[b]).tolist())))
            lines = []
            if nbrs is not None:
                i, j = np.nonzero(nbrs[1][b].astype(bool))
                k = nbrs[0][b][i, j].astype(np.int64)
                keep = (k >= 0) & (k < len(ok))
                i, k = i[keep], k[keep]
                i, k = i[ok[i] & ok[k]], k[ok[i] & ok[k]]
                ends = np.stack([pos[b][i], pos[b][k]], axis=1).reshape(-1, 2).tolist()
                lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_ORIGIN, thickness=s / 5,
                                              points=[fm.Point3(x=x, y=y, z=0.0) for x, y in ends], color=_LINK))
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id=f"env/{b}",
                                           lifetime=fm.Duration(0, 0), metadata=meta, spheres=spheres, lines=lines))
        return fm.SceneUpdate(entities=entities).encode()


def _finite(value: Any) -> float | None:
    v = float(value.item() if hasattr(value, "item") else value)
    return v if math.isfinite(v) else None


# -- crash safety -------------------------------------------------------------------------------------------
# Nothing is installed at import. The first open recorder registers an atexit hook and, from the main thread,
# a handler for SIGINT / SIGTERM, except for a signal set to SIG_IGN (e.g. SIGINT in a background job: it must
# stay ignored) or set outside Python. When the last open recorder closes, the previous handlers are put back
# (if ours is still installed) and the hook is removed. A recorder closed by a signal or at exit writes a valid
# file (footer, summary) that reads back as *incomplete* (its end record says why).

_OPEN: weakref.WeakSet[McapRecorder] = weakref.WeakSet()
_PREVIOUS_HANDLERS: dict[int, Any] = {}
_PENDING_SIGNALS: list[int] = []
_LOCK = threading.RLock()
_HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_ATEXIT_REGISTERED = False


def _close_all(reason: str = "the process exited before close()") -> None:
    for rec in list(_OPEN):
        rec._close(interrupted=True, reason=reason)


def _chain(signum: int, frame: Any) -> None:
    """Close every open recorder, then behave as the handler that was installed before ours."""
    previous = _PREVIOUS_HANDLERS.get(signum, signal.SIG_DFL)
    _close_all(f"interrupted by {signal.Signals(signum).name}")  # the last close puts the previous handlers back
    if callable(previous):
        previous(signum, frame)
    elif previous != signal.SIG_IGN:  # SIG_DFL: die of the same signal, as without us
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def _on_signal(signum: int, frame: Any) -> None:
    if any(rec._busy for rec in list(_OPEN)):  # mid-step: let it finish (the writer is not re-entrant)
        _PENDING_SIGNALS.append(signum)
    else:
        _chain(signum, frame)


def _run_pending_signals() -> None:
    while _PENDING_SIGNALS:
        _chain(_PENDING_SIGNALS.pop(0), None)


def _install_handlers() -> None:
    global _ATEXIT_REGISTERED
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_all)
        _ATEXIT_REGISTERED = True
    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be installed from the main thread; atexit still applies
    for signum in _HANDLED_SIGNALS:
        current = signal.getsignal(signum)
        if current is _on_signal or current == signal.SIG_IGN or current is None:
            continue  # ours already; ignored on purpose; or set outside Python (we could not restore it)
        try:
            signal.signal(signum, _on_signal)
        except (ValueError, OSError):  # pragma: no cover - exotic embedders
            continue
        _PREVIOUS_HANDLERS[signum] = current


def _restore_handlers() -> None:
    global _ATEXIT_REGISTERED
    if _ATEXIT_REGISTERED:
        atexit.unregister(_close_all)
        _ATEXIT_REGISTERED = False
    if threading.current_thread() is not threading.main_thread():
        return  # ours stays; with no recorder open it only passes signals on to the previous handler
    for signum, previous in list(_PREVIOUS_HANDLERS.items()):
        if signal.getsignal(signum) is _on_signal:
            signal.signal(signum, previous)
        del _PREVIOUS_HANDLERS[signum]


# -- writer -------------------------------------------------------------------------------------------------


class McapRecorder:
    """Write swarm episodes to an MCAP file (channels in the module docstring).

    Args:
        path: output ``.mcap`` file (parent directories are created; an existing file is replaced).
        metadata: run description, the ``"scarlib"`` metadata record (values converted to str).
        delta: collision distance δ: scene spheres have diameter δ (leaders 2δ). Default: 1/40 of the first
            frame's extent.
        links: draw neighbour links in the scene when ``add_step`` gets ``neighbours``.
        chunk_size: bytes (uncompressed) after which the current chunk is closed and flushed to the OS, at a
            step boundary.
        dt: simulation seconds per step, for timestamps.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        expected_steps: ``add_step`` calls that make the whole episode (e.g. ``steps + 1`` with the spawn
            layout); a file closed with another count reads back incomplete. None: any number.
        scene_max_agents: the ``/swarm`` scene holds the first ``scene_max_agents // N`` environments (0: none).
        live: a :class:`~scarlib.logging.live.LiveView` that gets the same messages while they are written.

    A file reads back as complete only when it has its footer *and* an end record saying so, which ``close()``
    writes only when called normally: not from a signal or exit handler, not while an exception propagates,
    and with ``expected_steps`` reached. ``close(complete=False)`` marks it incomplete on purpose.
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, Any] | None = None, *, delta: float | None = None,
                 links: bool = False, chunk_size: int = 64 * 1024, dt: float = 1.0, compression: str = "zstd",
                 expected_steps: int | None = None, scene_max_agents: int = 200, live: Any = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.expected_steps = None if expected_steps is None else int(expected_steps)
        self.delta, self.chunk_size, self.live = None if delta is None else float(delta), int(chunk_size), live
        self.encoder = StepEncoder(self.delta, links=links, dt=dt, scene_max_agents=scene_max_agents)
        self.steps_written = self._pending_bytes = 0
        self._busy = self._closed = self._interrupted = False
        self._file: IO[bytes] = open(self.path, "wb")  # ours, to fsync it at close
        self._context = foxglove.Context()  # this file's channels only
        options = MCAPWriteOptions(compression={"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4,
                                                "none": None}[compression],
                                   compression_level=1, compression_threads=0,  # fast zstd, in this thread
                                   chunk_size=None, profile="",  # chunks are closed by us, at step boundaries
                                   disable_seeking=True)  # a chunk goes out whole: no placeholder header on disk
        self._writer = foxglove.open_mcap(self._file, context=self._context, writer_options=options)
        self._channels: dict[str, foxglove.Channel] = {}
        self._writer.write_metadata(METADATA_NAME, {str(k): str(v) for k, v in (metadata or {}).items()})
        self._writer.write_metadata(RECORDING_INFO_NAME, {
            "delta": "" if delta is None else repr(self.delta), "dt": repr(float(dt)), "links": str(links),
            END_RECORD_KEY: "true", "expected_steps": "" if expected_steps is None else str(self.expected_steps)})
        self._writer.flush()  # header + metadata on disk (schemas and channels go with the first chunk)
        with _LOCK:
            _OPEN.add(self)
        _install_handlers()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is not None:
            self.close(complete=False, reason=f"the with block raised {exc_type.__name__}")
        else:
            self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def add_step(self, step: int, positions: Any, leader_mask: Any = None, metrics: Mapping[str, float] | None = None,
                 neighbours: tuple[Any, Any] | None = None) -> None:
        """Record one step of all environments: ``positions [B, N, 2]`` (or ``[N, 2]``), torch or numpy;
        ``leader_mask [B, N]`` bool or None; ``metrics`` scalars; ``neighbours = (idx, mask) [B, N, K]``."""
        if self._closed:
            if self._interrupted:
                return  # closed by a signal / exit handler while the caller was still running
            raise RuntimeError(f"McapRecorder({self.path}) is closed")
        ns, messages = self.encoder.encode(step, positions, leader_mask, metrics, neighbours)
        self._busy = True
        try:
            for topic, data in messages:
                if topic not in self._channels:
                    self._channels[topic] = open_channel(topic, self._context)
                self._channels[topic].log(data, log_time=ns)
                self._pending_bytes += len(data)
            self.steps_written += 1
            if self._pending_bytes >= self.chunk_size:
                self.flush()
        finally:
            self._busy = False
        if self.live is not None:
            self.live.publish(messages)
        _run_pending_signals()

    def flush(self) -> None:
        """Close the current chunk (if it holds messages) and push everything to the OS."""
        if self._closed:
            return
        busy, self._busy = self._busy, True
        try:
            self._writer.flush()
            self._pending_bytes = 0
        finally:
            self._busy = busy
        if not busy:
            _run_pending_signals()

    def close(self, complete: bool | None = None, reason: str = "") -> None:
        """Write the end record, summary and footer, and close the file. Idempotent.

        ``complete=None``: complete unless an exception is propagating (``close()`` in the ``finally`` block of
        a failed rollout) or ``expected_steps`` was not reached. ``reason``: why not, kept in the end record.
        """
        if complete is None:
            error = sys.exc_info()[0]
            complete, reason = (True, reason) if error is None else (False, f"closed while {error.__name__} was raised")
        elif not complete:
            reason = reason or "closed as incomplete by the writer"
        if complete and self.expected_steps is not None and self.steps_written != self.expected_steps:
            complete, reason = False, f"{self.steps_written} of {self.expected_steps} steps written"
        self._close(interrupted=False, complete=complete, reason=reason)

    def _close(self, interrupted: bool, complete: bool = False, reason: str = "") -> None:
        with _LOCK:
            if self._closed:
                return
            self._closed, self._interrupted = True, interrupted
            _OPEN.discard(self)
            last = not _OPEN
        try:
            if not self._busy:  # never from inside add_step (the writer is not re-entrant)
                self._writer.flush()  # the pending chunk goes before the end record
                end = {"complete": str(bool(complete)).lower(), "steps": str(self.steps_written)}
                self._writer.write_metadata(END_RECORD_NAME, end if complete else {**end, "reason": reason or "?"})
            self._writer.close()
            for channel in self._channels.values():
                channel.close()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
            if last:
                _restore_handlers()

    def __del__(self) -> None:  # best effort if the user forgot close()
        try:
            if not self._closed:
                self._close(interrupted=True, reason="never closed (garbage-collected)")
        except Exception:  # never raise from a finalizer
            pass
