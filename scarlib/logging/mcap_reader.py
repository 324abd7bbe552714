"""Read back the MCAP recordings of :mod:`scarlib.logging.mcap_recorder`, complete or truncated.

Sequential (non-seeking) reading in file order, so a file cut short (a killed writer) reads up to its last
complete chunk. Messages are decoded with the schema each file carries (protobuf from its FileDescriptorSet,
``/metrics`` as JSON; no regular expressions). Only recordings of format :data:`FORMAT_VERSION` are read; a
file of another version (e.g. the JSON ``foxglove.SceneUpdate`` files of recorders before end records) is refused
with one line naming both versions (:class:`RecordingFormatError`): re-record it.

Example::

    rec = read_recording("outputs/run/recordings/eval_0.mcap")
    rec.positions.shape, rec.complete, rec.status   # (T, B, N, 2), True, "complete"
"""

from __future__ import annotations

import functools
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

__all__ = [
    "FORMAT_VERSION",
    "Recording",
    "RecordingFormatError",
    "read_recording",
    "recording_summary",
    "message_class",
]

SWARM_TOPIC, POINTS_TOPIC, METRICS_TOPIC = "/swarm", "/swarm/points", "/metrics"
METADATA_NAME, RECORDING_INFO_NAME = "scarlib", "scarlib.recording"
END_RECORD_NAME = "scarlib.end"  #: written by close(): {"complete": "true"|"false", "steps": ..., "reason": ...}
END_RECORD_KEY = "end_record"  #: "scarlib.recording" key saying that the file ends with an end record
FORMAT_KEY = "format"  #: "scarlib.recording" key naming the file's format version
#: the format written: protobuf PointCloud on /swarm/points (3: with an optional ``alive`` field), JSON /metrics, an
#: end record
FORMAT_VERSION = "3"
#: the formats read: 2 is 3 without the ``alive`` field
READ_VERSIONS = ("2", "3")
_NUMPY_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}  # PackedElementField


class RecordingFormatError(ValueError):
    """A recording of a format version this reader does not read (the message names both versions)."""


def _format_version(info: dict[str, str] | None) -> str:
    """The file's format version: its ``scarlib.recording`` record's ``format`` key; a file without one is of the
    first format (the JSON-scene recorders)."""
    return info[FORMAT_KEY] if info is not None and FORMAT_KEY in info else "1"


@dataclass
class Recording:
    """An episode read back from an MCAP recording.

    Attributes:
        positions: ``[T, B, N, 2]`` float32.
        leader: ``[T, B, N]`` bool, or None when no leader was recorded.
        alive: ``[T, B, N]`` bool, or None when no alive mask was recorded (a closed population: all alive).
        metrics: one dict per step (``{"step": int, ...}``), in step order.
        metadata: the ``"scarlib"`` metadata record (run config, seed, ...).
        steps: ``[T]`` int64 step indices.
        complete: True only for a whole episode: footer present and an end record saying it is complete.
        status: why, in words (``"complete"``, ``"truncated: ..."``, ``"incomplete: interrupted by SIGINT"``).
        info: the ``"scarlib.recording"`` record (``delta``, ``dt``, ``links``) as strings.
    """

    positions: np.ndarray
    leader: np.ndarray | None
    metrics: list[dict[str, Any]]
    metadata: dict[str, str]
    steps: np.ndarray
    complete: bool = True
    alive: np.ndarray | None = None
    info: dict[str, str] = field(default_factory=dict)
    status: str = "complete"

    @property
    def delta(self) -> float | None:
        """The collision distance the recording was made with, if it was given."""
        value = self.info.get("delta", "")
        return float(value) if value else None


class _StrictFile(io.BufferedReader):
    """A file whose short read (a truncated file) raises ``EndOfFile``, which ``mcap`` alone does not."""

    def read(self, n: int | None = -1) -> bytes:
        data = super().read(n)
        if n is not None and n > 0 and len(data) < n:
            raise EndOfFile()
        return data


@functools.lru_cache(maxsize=8)
def message_class(name: str, data: bytes) -> Any:
    """The protobuf message class of a ``protobuf`` schema record (a FileDescriptorSet) found in a file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _decode_points(cloud: Any) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A ``foxglove.PointCloud`` -> (positions [B, N, 2] float32, leader [B, N] or None, alive [B, N] or None)."""
    fields = {f.name: f for f in cloud.fields}
    dtype = np.dtype(
        {
            "names": list(fields),
            "formats": [_NUMPY_TYPES[f.type] for f in fields.values()],
            "offsets": [f.offset for f in fields.values()],
            "itemsize": cloud.point_stride,
        }
    )
    points = np.frombuffer(cloud.data, dtype)
    env = points["env"].astype(np.int64) if "env" in fields else np.zeros(len(points), np.int64)
    points, b = points[np.argsort(env, kind="stable")], int(env.max()) + 1 if len(env) else 1
    pos = np.stack([points["x"], points["y"]], -1).astype(np.float32).reshape(b, -1, 2)
    lead = points["leader"].astype(bool).reshape(b, -1) if "leader" in fields else None
    return pos, lead, points["alive"].astype(bool).reshape(b, -1) if "alive" in fields else None


def _completeness(footer: bool, info: dict[str, str], end: dict[str, str] | None, steps: int) -> tuple[bool, str]:
    if not footer:
        return False, f"truncated: no footer (the writer did not close it), {steps} complete step(s) read"
    if end is None:
        return False, "incomplete: no end record"
    if end.get("complete") != "true":
        return False, f"incomplete: {end.get('reason', 'marked incomplete')}"
    if info.get("expected_steps") and int(info["expected_steps"]) != steps:
        return False, f"incomplete: {steps} of {info['expected_steps']} steps read"
    return True, "complete"


def _scan(path: str | Path, decode: bool) -> dict[str, Any]:
    """Everything :func:`read_recording` and :func:`recording_summary` need, in one sequential pass.

    Raises :class:`RecordingFormatError` for a file of another format version (checked before any message is
    decoded: the recorder writes its ``scarlib.recording`` record first).
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, Schema | None]] = {}
    out: dict[str, Any] = {
        "topics": {},
        "metadata": {},
        "frames": {},
        "metrics": {},
        "footer": False,
        "times": [],
    }
    with _StrictFile(io.FileIO(path)) as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = channels.setdefault(record.id, (record.topic, schemas.get(record.schema_id)))[1]
                    out["topics"].setdefault(
                        record.topic,
                        {
                            "schema": schema.name if schema else "",
                            "schema_encoding": schema.encoding if schema else "",
                            "message_encoding": record.message_encoding,
                            "messages": 0,
                        },
                    )
                elif isinstance(record, Metadata):
                    out["metadata"][record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    if not out["times"]:
                        _check_format(path, out["metadata"].get(RECORDING_INFO_NAME))
                    _add_message(out, record, *channels[record.channel_id], decode)
            out["footer"] = True
        except (EndOfFile, RecordLengthLimitExceeded):  # cut short, or a chunk whose length was never written
            pass
    if out["footer"] or RECORDING_INFO_NAME in out["metadata"]:  # not a file cut before its first record
        _check_format(path, out["metadata"].get(RECORDING_INFO_NAME))
    info = out["metadata"].get(RECORDING_INFO_NAME, {})
    out["complete"], out["status"] = _completeness(
        out["footer"], info, out["metadata"].get(END_RECORD_NAME), len(out["frames"])
    )
    return out


def _check_format(path: str | Path, info: dict[str, str] | None) -> None:
    version = _format_version(info)
    if version not in READ_VERSIONS:
        raise RecordingFormatError(
            f"{path}: recording format version {version}, this scarlib reads format versions "
            f"{', '.join(READ_VERSIONS)} only"
            " (re-record the episode, or read it with the scarlib release that wrote it)"
        )


def _add_message(out: dict[str, Any], record: Message, topic: str, schema: Schema | None, decode: bool) -> None:
    out["topics"][topic]["messages"] += 1
    out["times"].append(record.log_time)
    if topic == POINTS_TOPIC and schema is not None:
        out["frames"][record.log_time] = (
            _decode_points(message_class(schema.name, schema.data).FromString(record.data)) if decode else None
        )
    elif topic == METRICS_TOPIC and decode:
        out["metrics"][record.log_time] = json.loads(record.data)


def read_recording(path: str | Path) -> Recording:
    """Read a recording written by :class:`McapRecorder`, complete or truncated (non-seeking, in file order).

    Raises :class:`RecordingFormatError` (one line, both versions) for a file of another format version.

    Example::

        rec = read_recording("outputs/run/recordings/eval_0.mcap")
        rec.positions.shape   # (T, B, N, 2)
    """
    scan = _scan(path, decode=True)
    info = scan["metadata"].get(RECORDING_INFO_NAME, {})
    frames, found = scan["frames"], scan["metrics"]
    metrics = {int(m["step"]): m for t, m in found.items() if t in frames}
    dt_ns = float(info.get("dt") or 1.0) * 1e9  # a frame's step is that of the /metrics message of its time
    frames = {int(found[t]["step"]) if t in found else round(t / dt_ns): f for t, f in frames.items()}
    steps = np.asarray(sorted(frames), dtype=np.int64)
    positions = np.stack([frames[s][0] for s in steps]) if len(steps) else np.zeros((0, 0, 0, 2), np.float32)
    leader = None
    if any(frames[s][1] is not None for s in steps):
        leader = np.stack(
            [frames[s][1] if frames[s][1] is not None else np.zeros(frames[s][0].shape[:2], bool) for s in steps]
        )
    alive = None
    if any(frames[s][2] is not None for s in steps):
        alive = np.stack(
            [frames[s][2] if frames[s][2] is not None else np.ones(frames[s][0].shape[:2], bool) for s in steps]
        )
    return Recording(
        positions=positions,
        leader=leader,
        alive=alive,
        metrics=[metrics[s] for s in sorted(metrics)],
        metadata=scan["metadata"].get(METADATA_NAME, {}),
        steps=steps,
        complete=scan["complete"],
        info=info,
        status=scan["status"],
    )


def recording_summary(path: str | Path) -> dict[str, Any]:
    """Topics (schema name and encodings, message counts), metadata names, times and completeness of a file.

    Example::

        recording_summary("eval_0.mcap")["topics"]["/swarm/points"]["messages"]   # -> T
    """
    scan = _scan(path, decode=False)
    times = scan["times"]
    return {
        "topics": scan["topics"],
        "message_count": len(times),
        "metadata": list(scan["metadata"]),
        "start_time_ns": min(times, default=None),
        "end_time_ns": max(times, default=None),
        "footer": scan["footer"],
        "complete": scan["complete"],
        "status": scan["status"],
    }
