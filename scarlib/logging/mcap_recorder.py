"""Record swarm episodes as MCAP files that Foxglove opens, and read them back.

Each file holds two channels:

- ``/swarm``: ``foxglove.SceneUpdate`` (JSON schema, JSON messages), one message per step with one entity per
  environment (id ``env/<b>``) and one sphere per agent; the leader is larger and coloured differently, and
  neighbour links are an optional ``LINE_LIST``.
- ``/metrics``: ``scarlib.Metrics`` (JSON schema, JSON messages), one message per step:
  ``{"step": int, ...}``.

plus a metadata record ``"scarlib"`` (the run's config, seed, ...), ``"scarlib.recording"`` (delta, dt,
expected steps) and, written by ``close()``, the end record ``"scarlib.end"`` (complete or not, and why).

Times are simulation time: ``log_time = publish_time = entity timestamp = step * dt`` seconds, in nanoseconds.

Files survive crashes: data is written in small chunks, each flushed to the OS as soon as it is complete (only
at step boundaries, so a chunk never holds half a step), an open recorder is closed at exit and on SIGINT and
SIGTERM (unless the signal is ignored: then it stays ignored), and :func:`read_recording` reads a truncated
file (e.g. after SIGKILL) up to its last complete chunk. A file that does not hold the whole episode never
reads back as complete (:attr:`Recording.complete`, :attr:`Recording.status`). Importing this module installs
no handler: the first open recorder does, and the last one to close puts the previous ones back.

Example::

    with McapRecorder("episode.mcap", {"seed": "0"}, delta=0.1) as rec:
        for t in range(100):
            rec.add_step(t, positions[t], leader_mask, metrics={"reward": 1.0})
    rec = read_recording("episode.mcap")   # rec.positions: [T, B, N, 2] float32
"""

from __future__ import annotations

import atexit
import functools
import json
import math
import os
import re
import signal
import sys
import threading
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = [
    "McapRecorder",
    "Recording",
    "read_recording",
    "recording_summary",
    "SCENE_UPDATE_SCHEMA",
    "METRICS_SCHEMA",
    "SWARM_TOPIC",
    "METRICS_TOPIC",
]

SWARM_TOPIC = "/swarm"
METRICS_TOPIC = "/metrics"
METADATA_NAME = "scarlib"
RECORDING_INFO_NAME = "scarlib.recording"
#: Metadata record written by ``close()``: ``{"complete": "true"|"false", "steps": ..., "reason": ...}``.
END_RECORD_NAME = "scarlib.end"
#: ``"scarlib.recording"`` key saying that the file ends with an end record (files made before it do not).
END_RECORD_KEY = "end_record"
FRAME_ID = "world"

# ----------------------------------------------------------------------------------------------------
# JSON schemas (a faithful subset of foxglove's published jsonschema for SceneUpdate)
# ----------------------------------------------------------------------------------------------------


def _obj(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": properties}


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _time(description: str, *, duration: bool = False) -> dict[str, Any]:
    sec: dict[str, Any] = {"type": "integer"} if duration else {"type": "integer", "minimum": 0}
    return {
        "type": "object",
        "title": "duration" if duration else "time",
        "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
        "description": description,
    }


def _vector3(description: str) -> dict[str, Any]:
    return _obj("foxglove.Vector3", description, {k: _num(f"{k} coordinate length") for k in "xyz"})


def _color(description: str) -> dict[str, Any]:
    names = {"r": "Red", "g": "Green", "b": "Blue", "a": "Alpha"}
    return _obj(
        "foxglove.Color", description, {k: _num(f"{v} value between 0 and 1") for k, v in names.items()}
    )


def _pose(description: str) -> dict[str, Any]:
    quat = _obj(
        "foxglove.Quaternion",
        "Quaternion denoting orientation in 3D space",
        {k: _num(f"{k} value") for k in "xyzw"},
    )
    return _obj(
        "foxglove.Pose",
        description,
        {"position": _vector3("Point denoting position in 3D space"), "orientation": quat},
    )


def _scene_update_schema() -> dict[str, Any]:
    sphere = _obj(
        "foxglove.SpherePrimitive",
        "A primitive representing a sphere or ellipsoid",
        {
            "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
            "size": _vector3("Size (diameter) of the sphere along each axis"),
            "color": _color("Color of the sphere"),
        },
    )
    point3 = _obj(
        "foxglove.Point3",
        "A point representing a position in 3D space",
        {k: _num(f"{k} coordinate position") for k in "xyz"},
    )
    line = _obj(
        "foxglove.LinePrimitive",
        "A primitive representing a series of points connected by lines",
        {
            "type": {
                "title": "foxglove.LineType",
                "description": "Drawing primitive to use for lines",
                "oneOf": [
                    {
                        "title": "LINE_STRIP",
                        "const": 0,
                        "description": "Connected line segments: 0-1, 1-2, ..., (n-1)-n",
                    },
                    {
                        "title": "LINE_LOOP",
                        "const": 1,
                        "description": "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0",
                    },
                    {
                        "title": "LINE_LIST",
                        "const": 2,
                        "description": "Individual line segments: 0-1, 2-3, 4-5, ...",
                    },
                ],
            },
            "pose": _pose("Origin of lines relative to reference frame"),
            "thickness": _num("Line thickness"),
            "scale_invariant": {
                "type": "boolean",
                "description": "Indicates whether `thickness` is a fixed size in screen pixels (true), or "
                "specified "
                "in world coordinates and scales with distance from the camera (false)",
            },
            "points": {"type": "array", "items": point3, "description": "Points along the line"},
            "color": _color(
                "Solid color to use for the whole line. One of `color` or `colors` must be provided."
            ),
            "colors": {
                "type": "array",
                "items": _color("A color in RGBA format"),
                "description": "Per-point colors (if specified, must have the same length as `points`). "
                "One of `color` or `colors` must be provided.",
            },
            "indices": {
                "type": "array",
                "items": {"type": "integer", "minimum": 0},
                "description": "Indices into the `points` and `colors` attribute arrays, which can be "
                "used to avoid "
                "duplicating attribute data.",
            },
        },
    )
    key_value = _obj(
        "foxglove.KeyValuePair",
        "A key with its associated value",
        {
            "key": {"type": "string", "description": "Key"},
            "value": {"type": "string", "description": "Value"},
        },
    )
    entity = _obj(
        "foxglove.SceneEntity",
        "A visual element in a 3D scene. An entity may be composed of multiple primitives which all "
        "share the "
        "same frame of reference.",
        {
            "timestamp": _time("Timestamp of the entity"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "id": {
                "type": "string",
                "description": "Identifier for the entity. A entity will replace any prior "
                "entity on the same topic with the same `id`.",
            },
            "lifetime": _time(
                "Length of time (relative to `timestamp`) after which the entity should be "
                "automatically removed. Zero value indicates the entity should remain visible until "
                "it is replaced or deleted.",
                duration=True,
            ),
            "frame_locked": {
                "type": "boolean",
                "description": "Whether the entity should keep its location in "
                "the fixed frame (false) or follow the frame specified in `frame_id` as it moves "
                "relative to the fixed frame (true)",
            },
            "metadata": {
                "type": "array",
                "items": key_value,
                "description": "Additional user-provided metadata "
                "associated with the entity. Keys must be unique.",
            },
            "spheres": {"type": "array", "items": sphere, "description": "Sphere primitives"},
            "lines": {"type": "array", "items": line, "description": "Line primitives"},
        },
    )
    deletion = _obj(
        "foxglove.SceneEntityDeletion",
        "Command to remove previously published entities",
        {
            "timestamp": _time(
                "Timestamp of the deletion. Only matching entities earlier than this timestamp will "
                "be deleted."
            ),
            "type": {
                "title": "foxglove.SceneEntityDeletionType",
                "description": "Type of deletion action to perform",
                "oneOf": [
                    {
                        "title": "MATCHING_ID",
                        "const": 0,
                        "description": "Delete the existing entity on the same topic that has the provided "
                        "`id`",
                    },
                    {
                        "title": "ALL",
                        "const": 1,
                        "description": "Delete all existing entities on the same topic",
                    },
                ],
            },
            "id": {
                "type": "string",
                "description": "Identifier which must match if `type` is `MATCHING_ID`.",
            },
        },
    )
    return {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "$comment": "Subset of https://github.com/foxglove/schemas (jsonschema/SceneUpdate.json)",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": deletion, "description": "Scene entities to delete"},
            "entities": {"type": "array", "items": entity, "description": "Scene entities to add or replace"},
        },
    }


SCENE_UPDATE_SCHEMA: dict[str, Any] = _scene_update_schema()
METRICS_SCHEMA: dict[str, Any] = {
    "title": "scarlib.Metrics",
    "description": "Scalar metrics of one environment step (null for non-finite values)",
    "type": "object",
    "properties": {"step": {"type": "integer", "minimum": 0, "description": "Environment step"}},
    "additionalProperties": {"type": ["number", "null"]},
    "required": ["step"],
}

_AGENT_COLOR = {"r": 0.12, "g": 0.47, "b": 0.71, "a": 0.9}
_LEADER_COLOR = {"r": 0.89, "g": 0.10, "b": 0.11, "a": 1.0}
_LINK_COLOR = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.6}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY}

# ----------------------------------------------------------------------------------------------------
# Crash safety: close open recorders at exit and on SIGINT / SIGTERM
#
# Nothing is installed at import. The first open recorder registers an atexit hook and, from the main
# thread, a handler for SIGINT / SIGTERM -- except for a signal whose disposition is SIG_IGN (e.g. SIGINT in a
# background job: the process must go on ignoring it) or was set outside Python. When the last open recorder
# closes, the previous handlers are put back (if ours is still the one installed) and the atexit hook is
# removed. A recorder closed by a signal or at exit writes a valid file (footer, summary) that reads back as
# *incomplete* (its end record says why).
# ----------------------------------------------------------------------------------------------------

_OPEN: weakref.WeakSet[McapRecorder] = weakref.WeakSet()
_PREVIOUS_HANDLERS: dict[int, Any] = {}
_PENDING_SIGNALS: list[int] = []
_LOCK = threading.RLock()
_HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_ATEXIT_REGISTERED = False


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def _close_all(reason: str = "the process exited before close()") -> None:
    for rec in list(_OPEN):
        rec._close(interrupted=True, reason=reason)


def _chain(signum: int, frame: Any) -> None:
    """Close every open recorder, then behave as the handler that was installed before ours."""
    previous = _PREVIOUS_HANDLERS.get(signum, signal.SIG_DFL)
    _close_all(f"interrupted by {_signal_name(signum)}")  # the last close puts the previous handlers back
    if callable(previous):
        previous(signum, frame)
    elif previous == signal.SIG_IGN:  # pragma: no cover - never installed over SIG_IGN
        return
    else:  # SIG_DFL: die of the same signal, as without us
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def _on_signal(signum: int, frame: Any) -> None:
    if any(rec._busy for rec in list(_OPEN)):
        # A recorder is in the middle of add_step: let it finish its step (the writer is not re-entrant).
        _PENDING_SIGNALS.append(signum)
        return
    _chain(signum, frame)


def _run_pending_signals() -> None:
    while _PENDING_SIGNALS:
        _chain(_PENDING_SIGNALS.pop(0), None)


def _install_handlers() -> None:
    """Called when a recorder opens: the atexit hook, and our handler where that is allowed (see above)."""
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
    """Called when no recorder is open any more: put back what was installed before ours."""
    global _ATEXIT_REGISTERED
    if _ATEXIT_REGISTERED:
        atexit.unregister(_close_all)
        _ATEXIT_REGISTERED = False
    if threading.current_thread() is not threading.main_thread():
        return  # ours stays; with no recorder open it only passes signals on to the previous handler
    for signum, previous in list(_PREVIOUS_HANDLERS.items()):
        if signal.getsignal(signum) is _on_signal:
            try:
                signal.signal(signum, previous)
            except (ValueError, OSError):  # pragma: no cover
                continue
        del _PREVIOUS_HANDLERS[signum]


# ----------------------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------------------


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _time_ns(step: int, dt: float) -> int:
    return int(round(step * dt * 1e9))


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


_SPHERES_MARK = "@@spheres@@"
# 9 significant digits round-trip float32 exactly.
_SPHERE = (
    '{"pose":{"position":{"x":%.9g,"y":%.9g,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}},'
    '"size":%s,"color":%s}'
)


@functools.lru_cache(maxsize=16)
def _sphere_template(n: int) -> str:
    return "[" + ",".join([_SPHERE] * n) + "]"


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _scalar(value: Any) -> float | None:
    v = float(value.item() if hasattr(value, "item") else value)
    return v if math.isfinite(v) else None


class McapRecorder:
    """Write swarm episodes to an MCAP file (``foxglove.SceneUpdate`` on ``/swarm`` + ``/metrics``).

    Args:
        path: output ``.mcap`` file (parent directories are created).
        metadata: run description stored as the ``"scarlib"`` metadata record (values are converted to str).
        delta: collision distance δ; agents are drawn as spheres of diameter δ (leader 2δ). Default: 1/40 of
            the first frame's extent.
        links: draw neighbour links (a ``LINE_LIST`` per env) when ``add_step`` gets ``neighbours``.
        chunk_size: bytes (uncompressed) after which the current chunk is closed and flushed to the OS. Chunks
            are only closed at step boundaries.
        dt: simulation seconds per step, for timestamps.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        expected_steps: how many ``add_step`` calls make the whole episode (e.g. ``steps + 1`` with the spawn
            layout); a file closed with fewer (or more) is marked incomplete. None: any number.

    A file reads back as complete (:attr:`Recording.complete`) only when it has its footer *and* an end
    record saying so, which ``close()`` writes only when it is called normally: not from a signal or exit
    handler, not while an exception propagates (``close()`` in a ``finally`` block, or the ``with`` block
    raised), and with ``expected_steps`` reached. ``close(complete=False)`` marks it incomplete on purpose.

    Example::

        with McapRecorder(run_dir / "recordings" / "eval_0.mcap", {"seed": "3"}, delta=0.1) as rec:
            rec.add_step(0, positions, leader_mask, metrics={"reward_mean": 0.5})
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
    ) -> None:
        self.path = Path(path)
        self.expected_steps = None if expected_steps is None else int(expected_steps)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.delta = None if delta is None else float(delta)
        self.links = links
        self.chunk_size = int(chunk_size)
        self.dt = float(dt)
        self.steps_written = 0
        self._size: float | None = self.delta
        self._pending_bytes = 0
        self._busy = False
        self._closed = False
        self._interrupted = False
        self._file: IO[bytes] = open(self.path, "wb")  # closed in close()
        # The library's own chunking is disabled in practice (huge chunk size): we close chunks ourselves, at
        # step boundaries, and flush the file right after each one.
        self._writer = Writer(
            self._file,
            chunk_size=2**62,
            compression={
                "zstd": CompressionType.ZSTD,
                "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE,
            }[compression],
        )
        self._writer.start(profile="", library="scarlib")
        self._writer.add_metadata(METADATA_NAME, {str(k): str(v) for k, v in (metadata or {}).items()})
        info = {
            "delta": "" if delta is None else repr(self.delta),
            "dt": repr(self.dt),
            "links": str(links),
            END_RECORD_KEY: "true",
            "expected_steps": "" if expected_steps is None else str(self.expected_steps),
        }
        self._writer.add_metadata(RECORDING_INFO_NAME, info)
        scene_schema = self._writer.register_schema(
            "foxglove.SceneUpdate", "jsonschema", json.dumps(SCENE_UPDATE_SCHEMA).encode()
        )
        metrics_schema = self._writer.register_schema(
            "scarlib.Metrics", "jsonschema", json.dumps(METRICS_SCHEMA).encode()
        )
        self._swarm = self._writer.register_channel(SWARM_TOPIC, "json", scene_schema)
        self._metrics = self._writer.register_channel(METRICS_TOPIC, "json", metrics_schema)
        self._file.flush()  # header + metadata on disk (schemas/channels go with the first chunk)
        with _LOCK:
            _OPEN.add(self)
        _install_handlers()

    # -- context manager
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

    # -- writing
    def add_step(
        self,
        step: int,
        positions: Any,
        leader_mask: Any = None,
        metrics: Mapping[str, float] | None = None,
        neighbours: tuple[Any, Any] | None = None,
    ) -> None:
        """Record one step of all environments.

        Args:
            step: step index (time = ``step * dt``).
            positions: ``[B, N, 2]`` (or ``[N, 2]`` for one env) agent positions, torch or numpy.
            leader_mask: ``[B, N]`` bool, or None.
            metrics: scalars for ``/metrics`` (non-finite values are written as null).
            neighbours: ``(idx [B, N, K] long, mask [B, N, K] bool)``, drawn as links when ``links=True``.
        """
        if self._closed:
            if self._interrupted:
                return  # closed by a signal / exit handler while the caller was still running
            raise RuntimeError(f"McapRecorder({self.path}) is closed")
        pos = _to_numpy(positions).astype(np.float32, copy=False)
        if pos.ndim == 2:
            pos = pos[None]
        if pos.ndim != 3 or pos.shape[-1] != 2:
            raise ValueError(f"positions must be [B, N, 2], got {tuple(pos.shape)}")
        leader = None
        if leader_mask is not None:
            leader = _to_numpy(leader_mask).astype(bool).reshape(pos.shape[:2])
        nbrs = None
        if neighbours is not None and self.links:
            idx, mask = (_to_numpy(a) for a in neighbours)
            nbrs = (
                idx.reshape(*pos.shape[:2], -1).astype(np.int64),
                mask.reshape(*pos.shape[:2], -1).astype(bool),
            )
        if self._size is None:
            finite = pos[np.isfinite(pos).all(-1)]
            extent = float(np.ptp(finite, axis=0).max()) if finite.size else 0.0
            self._size = extent / 40.0 if extent > 0 else 0.1

        ns = _time_ns(step, self.dt)
        scene = self._scene(ns, pos, leader, nbrs)
        values: dict[str, Any] = {"step": int(step)}
        for k, v in (metrics or {}).items():
            values[str(k)] = _scalar(v)
        metrics_data = json.dumps(values, separators=(",", ":"), allow_nan=False).encode()

        self._busy = True
        try:
            self._writer.add_message(
                self._swarm, log_time=ns, data=scene, publish_time=ns, sequence=int(step)
            )
            self._writer.add_message(
                self._metrics, log_time=ns, data=metrics_data, publish_time=ns, sequence=int(step)
            )
            self.steps_written += 1
            self._pending_bytes += len(scene) + len(metrics_data)
            if self._pending_bytes >= self.chunk_size:
                self.flush()
        finally:
            self._busy = False
        _run_pending_signals()

    def flush(self) -> None:
        """Close the current chunk (if it holds messages) and push everything to the OS."""
        if self._closed:
            return
        busy, self._busy = self._busy, True
        try:
            self._writer.flush()  # finalizes the chunk, writes it and its message indexes, flushes the stream
            self._pending_bytes = 0
        finally:
            self._busy = busy
        if not busy:
            _run_pending_signals()

    def _scene(
        self, ns: int, pos: np.ndarray, leader: np.ndarray | None, nbrs: tuple[np.ndarray, np.ndarray] | None
    ) -> bytes:
        """The SceneUpdate of one step as JSON bytes (spheres formatted in bulk: this is the hot path)."""
        size = float(self._size or 0.1)
        agent_size = _dumps({"x": size, "y": size, "z": size})
        leader_size = _dumps({"x": 2 * size, "y": 2 * size, "z": 2 * size})
        agent_color, leader_color = _dumps(_AGENT_COLOR), _dumps(_LEADER_COLOR)
        stamp = _stamp(ns)
        entities = []
        for b in range(pos.shape[0]):
            n = pos.shape[1]
            is_leader = leader[b].tolist() if leader is not None else [False] * n
            sizes = [leader_size if lead else agent_size for lead in is_leader]
            colors = [leader_color if lead else agent_color for lead in is_leader]
            if np.isfinite(pos[b]).all():
                values: list[Any] = [None] * (4 * n)
                values[0::4] = pos[b, :, 0].tolist()
                values[1::4] = pos[b, :, 1].tolist()
                values[2::4] = sizes
                values[3::4] = colors
                spheres = _sphere_template(n) % tuple(values)
            else:  # non-finite coordinates are written as null
                xy = [[v if math.isfinite(v) else None for v in row] for row in pos[b].tolist()]
                spheres = _dumps(
                    [
                        {
                            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _IDENTITY},
                            "size": json.loads(sz),
                            "color": json.loads(c),
                        }
                        for (x, y), sz, c in zip(xy, sizes, colors, strict=True)
                    ]
                )
            meta = [{"key": "n_agents", "value": str(n)}]
            if leader is not None:
                meta.append({"key": "leaders", "value": _dumps(np.flatnonzero(leader[b]).tolist())})
            lines = []
            if nbrs is not None:
                lines.append(self._links(pos[b], nbrs[0][b], nbrs[1][b], size))
            entity = {
                "timestamp": stamp,
                "frame_id": FRAME_ID,
                "id": f"env/{b}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": meta,
                "spheres": _SPHERES_MARK,
                "lines": lines,
            }
            entities.append(_dumps(entity).replace(f'"{_SPHERES_MARK}"', spheres, 1))
        return ('{"deletions":[],"entities":[' + ",".join(entities) + "]}").encode()

    @staticmethod
    def _links(pos: np.ndarray, idx: np.ndarray, mask: np.ndarray, size: float) -> dict[str, Any]:
        n = pos.shape[0]
        ok = np.isfinite(pos).all(-1)
        points = []
        for i, j in zip(*np.nonzero(mask), strict=True):
            k = int(idx[i, j])
            if not (0 <= k < n and ok[i] and ok[k]):
                continue
            points.append({"x": float(pos[i, 0]), "y": float(pos[i, 1]), "z": 0.0})
            points.append({"x": float(pos[k, 0]), "y": float(pos[k, 1]), "z": 0.0})
        return {
            "type": 2,
            "pose": _ORIGIN_POSE,
            "thickness": size / 5,
            "scale_invariant": False,
            "points": points,
            "color": _LINK_COLOR,
        }

    # -- closing
    def close(self, complete: bool | None = None, reason: str = "") -> None:
        """Write the end record, the summary and the footer, and close the file. Idempotent.

        ``complete=None``: the episode is complete unless an exception is propagating (``close()`` called
        from a ``finally`` block of a failed rollout) or ``expected_steps`` was not reached. ``reason``: why
        it is incomplete, kept in the end record.
        """
        if complete is None:
            if sys.exc_info()[0] is not None:
                complete, reason = False, f"closed while {sys.exc_info()[0].__name__} was raised"
            else:
                complete = True
        elif not complete:
            reason = reason or "closed as incomplete by the writer"
        if complete and self.expected_steps is not None and self.steps_written != self.expected_steps:
            complete = False
            reason = f"{self.steps_written} of {self.expected_steps} steps written"
        self._close(interrupted=False, complete=complete, reason=reason)

    def _close(self, interrupted: bool, complete: bool = False, reason: str = "") -> None:
        with _LOCK:
            if self._closed:
                return
            self._closed = True
            self._interrupted = interrupted
            _OPEN.discard(self)
            last = not _OPEN
        try:
            if not self._busy:  # never from inside add_step (the writer is not re-entrant)
                self._writer.flush()  # the pending chunk goes before the end record
                end = {"complete": str(bool(complete)).lower(), "steps": str(self.steps_written)}
                if not complete:
                    end["reason"] = reason or "interrupted"
                self._writer.add_metadata(END_RECORD_NAME, end)
            self._writer.finish()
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


# ----------------------------------------------------------------------------------------------------
# Reader
# ----------------------------------------------------------------------------------------------------


@dataclass
class Recording:
    """An episode read back from an MCAP recording.

    Attributes:
        positions: ``[T, B, N, 2]`` float32.
        leader: ``[T, B, N]`` bool, or None when no leader was recorded.
        metrics: one dict per step (``{"step": int, ...}``), in step order.
        metadata: the ``"scarlib"`` metadata record (run config, seed, ...).
        steps: ``[T]`` int64 step indices.
        complete: True only for a whole episode: the file has its footer (it was closed) and its end record
            says the episode is complete. False for a file cut short (process killed before ``close()``), closed
            by a signal or exit handler, closed while an exception was raised, or short of its expected steps.
        status: why, in words (``"complete"``, ``"truncated: ..."``, ``"incomplete: interrupted by SIGINT"``).
        info: the ``"scarlib.recording"`` record (``delta``, ``dt``, ``links``) as strings.
    """

    positions: np.ndarray
    leader: np.ndarray | None
    metrics: list[dict[str, Any]]
    metadata: dict[str, str]
    steps: np.ndarray
    complete: bool = True
    info: dict[str, str] = field(default_factory=dict)
    status: str = "complete"

    @property
    def delta(self) -> float | None:
        """The collision distance the recording was made with, if it was given."""
        value = self.info.get("delta", "")
        return float(value) if value else None


class _StrictStream:
    """File wrapper that turns a short read (truncated file) into ``EndOfFile``; not seekable on purpose."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n > 0 and len(data) < n:
            raise EndOfFile()
        return data

    def seekable(self) -> bool:
        return False


def _iter_records(path: str | Path):
    """Yield ``(record, None)`` for every complete record, then ``(None, complete)``."""
    with open(path, "rb") as f:
        reader = StreamReader(_StrictStream(f))  # type: ignore[arg-type]
        complete = False
        try:
            for record in reader.records:
                yield record, None
            complete = True  # the footer and the closing magic were read
        except EndOfFile:
            pass
        yield None, complete


def _completeness(footer: bool, info: dict[str, str], end: dict[str, str] | None, steps: int) -> tuple[bool, str]:
    """``(complete, status)`` of a recording from what was read (see :attr:`Recording.complete`)."""
    if not footer:
        return False, f"truncated: no footer (the writer did not close it), {steps} complete step(s) read"
    if info.get(END_RECORD_KEY) != "true":  # written before end records existed: the footer is all we have
        return True, "complete (footer present; older recording without an end record)"
    if end is None:
        return False, "incomplete: no end record"
    if end.get("complete") != "true":
        return False, f"incomplete: {end.get('reason', 'marked incomplete')}"
    expected = info.get("expected_steps", "")
    if expected and int(expected) != steps:
        return False, f"incomplete: {steps} of {expected} steps read"
    return True, "complete"


def _positions_of(entity: dict[str, Any]) -> list[tuple[float, float]]:
    out = []
    for s in entity.get("spheres", []):
        p = s["pose"]["position"]
        out.append((math.nan if p["x"] is None else p["x"], math.nan if p["y"] is None else p["y"]))
    return out


def _decode_scene_json(data: bytes) -> tuple[np.ndarray, np.ndarray, bool]:
    entities = sorted(json.loads(data)["entities"], key=lambda e: int(e["id"].split("/")[1]))
    pos = np.asarray([_positions_of(e) for e in entities], dtype=np.float64).reshape(len(entities), -1, 2)
    lead = np.zeros(pos.shape[:2], dtype=bool)
    has_leader = False
    for b, e in enumerate(entities):
        meta = {kv["key"]: kv["value"] for kv in e.get("metadata", [])}
        if "leaders" in meta:
            has_leader = True
            lead[b, json.loads(meta["leaders"])] = True
    return pos.astype(np.float32), lead, has_leader


_RE_ID = re.compile(rb'"id":"env/(\d+)"')
_RE_N = re.compile(rb'"key":"n_agents","value":"(\d+)"')
_RE_LEADERS = re.compile(rb'"key":"leaders","value":"(\[[^"]*\])"')
_RE_SPHERE = re.compile(
    rb'\{"pose":\{"position":\{"x":([^,}]+),"y":([^,}]+),"z":[^}]*\},"orientation":\{[^}]*\}\},"size"'
)


def _decode_scene(data: bytes) -> tuple[np.ndarray, np.ndarray, bool]:
    """Decode one ``/swarm`` message: (positions [B, N, 2] float32, leader [B, N], has_leader).

    Messages written by :class:`McapRecorder` are parsed with a validated regular-expression fast path (full
    JSON parsing of every sphere is ~10x slower); anything else falls back to ``json``.
    """
    ids = [int(i) for i in _RE_ID.findall(data)]
    counts = {int(n) for n in _RE_N.findall(data)}
    leaders = _RE_LEADERS.findall(data)
    xy = _RE_SPHERE.findall(data)
    if ids == list(range(len(ids))) and len(counts) == 1 and len(leaders) in (0, len(ids)):
        n = counts.pop()
        if len(xy) == n * len(ids):
            try:
                pos = np.asarray(xy, dtype=np.float64).reshape(len(ids), n, 2).astype(np.float32)
            except ValueError:  # null coordinates
                return _decode_scene_json(data)
            lead = np.zeros((len(ids), n), dtype=bool)
            for b, value in enumerate(leaders):
                lead[b, json.loads(value)] = True
            return pos, lead, bool(leaders)
    return _decode_scene_json(data)


def read_recording(path: str | Path) -> Recording:
    """Read a recording written by :class:`McapRecorder`, complete or truncated (non-seeking, in file order).

    Example::

        rec = read_recording("outputs/run/recordings/eval_0.mcap")
        rec.positions.shape   # (T, B, N, 2)
    """
    channels: dict[int, str] = {}
    metadata: dict[str, str] = {}
    info: dict[str, str] = {}
    frames: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
    metrics: dict[int, dict[str, Any]] = {}
    any_leader = False
    footer = False
    end: dict[str, str] | None = None
    for record, done in _iter_records(path):
        if record is None:
            footer = bool(done)
        elif isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Metadata):
            if record.name == METADATA_NAME:
                metadata = dict(record.metadata)
            elif record.name == RECORDING_INFO_NAME:
                info = dict(record.metadata)
            elif record.name == END_RECORD_NAME:
                end = dict(record.metadata)
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id)
            if topic == METRICS_TOPIC:
                m = json.loads(record.data)
                metrics[int(m["step"])] = m
            elif topic == SWARM_TOPIC:
                step = int(record.sequence)
                pos, lead, has_leader = _decode_scene(record.data)
                any_leader = any_leader or has_leader
                frames[step] = (pos, lead)
    steps = np.asarray(sorted(frames), dtype=np.int64)
    if len(steps):
        positions = np.stack([frames[s][0] for s in steps])
        leader = np.stack([frames[s][1] for s in steps]) if any_leader else None
    else:
        positions = np.zeros((0, 0, 0, 2), dtype=np.float32)
        leader = None
    complete, status = _completeness(footer, info, end, len(steps))
    return Recording(
        positions=positions,
        leader=leader,
        metrics=[metrics[s] for s in sorted(metrics)],
        metadata=metadata,
        steps=steps,
        complete=complete,
        info=info,
        status=status,
    )


def recording_summary(path: str | Path) -> dict[str, Any]:
    """Topics, schema names/encodings and message counts of an MCAP file (read sequentially; works truncated).

    Example::

        recording_summary("eval_0.mcap")["topics"]["/swarm"]["messages"]   # -> T
    """
    schemas: dict[int, Schema] = {}
    topics: dict[str, dict[str, Any]] = {}
    by_channel: dict[int, dict[str, Any]] = {}
    metadata_names: list[str] = []
    chunks_messages = 0
    footer = False
    info: dict[str, str] = {}
    end_record: dict[str, str] | None = None
    swarm_steps: set[int] = set()
    start = end = None
    for record, done in _iter_records(path):
        if record is None:
            footer = bool(done)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = schemas.get(record.schema_id)
            entry = topics.setdefault(
                record.topic,
                {
                    "schema": schema.name if schema else "",
                    "schema_encoding": schema.encoding if schema else "",
                    "message_encoding": record.message_encoding,
                    "messages": 0,
                },
            )
            by_channel[record.id] = entry
        elif isinstance(record, Metadata):
            if record.name not in metadata_names:
                metadata_names.append(record.name)
            if record.name == RECORDING_INFO_NAME:
                info = dict(record.metadata)
            elif record.name == END_RECORD_NAME:
                end_record = dict(record.metadata)
        elif isinstance(record, Message):
            by_channel[record.channel_id]["messages"] += 1
            if by_channel[record.channel_id] is topics.get(SWARM_TOPIC):
                swarm_steps.add(record.sequence)
            chunks_messages += 1
            start = record.log_time if start is None else min(start, record.log_time)
            end = record.log_time if end is None else max(end, record.log_time)
    complete, status = _completeness(footer, info, end_record, len(swarm_steps))
    return {
        "topics": topics,
        "message_count": chunks_messages,
        "metadata": metadata_names,
        "start_time_ns": start,
        "end_time_ns": end,
        "footer": footer,
        "complete": complete,
        "status": status,
    }
