"""Serve the recording channels live to the Foxglove app over a WebSocket (``foxglove-sdk``'s server).

A :class:`LiveView` listens on ``127.0.0.1:<port>`` and advertises the recorder's channels (``/swarm/points``,
``/swarm``, ``/metrics``, same schemas and messages). In the Foxglove app: *Open connection* -> *Foxglove
WebSocket* -> ``ws://127.0.0.1:<port>``. Messages carry the wall-clock time they were sent as log time (an
episode's own timestamps stay inside them), so episodes that restart at step 0 never move the app's clock back.

Example::

    with LiveView(port=8765) as live:                                   # port=0: any free port (live.port)
        with McapRecorder("ep.mcap", delta=0.1, live=live) as rec:       # the file and the app get each step
            rec.add_step(0, positions, leader_mask)
        live.add_step(1, positions)                                      # or without a file
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import foxglove

from scarlib.logging.mcap_recorder import METRICS_TOPIC, POINTS_TOPIC, SWARM_TOPIC, StepEncoder, open_channel

__all__ = ["LiveView"]


class LiveView:
    """A Foxglove WebSocket server for the swarm channels; a context manager (``close()`` stops it).

    Args:
        port: TCP port (0: a free one; the bound port is :attr:`port`).
        host: interface to listen on; the default keeps it on this machine.
        delta, links, scene_max_agents: drawing of :meth:`add_step` frames, as :class:`McapRecorder`.
        fps: at most this many steps a second (``add_step`` / ``publish`` wait), so a fast rollout can be
            watched; None: no pacing.
    """

    def __init__(
        self,
        port: int = 8765,
        *,
        host: str = "127.0.0.1",
        name: str = "scarlib",
        delta: float | None = None,
        links: bool = False,
        scene_max_agents: int = 200,
        fps: float | None = None,
    ) -> None:
        self._context = foxglove.Context()  # only the live channels: recordings have their own contexts
        self._channels = {t: open_channel(t, self._context) for t in (POINTS_TOPIC, SWARM_TOPIC, METRICS_TOPIC)}
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._context)
        except Exception as err:
            raise RuntimeError(
                f"live view: cannot listen on {host}:{port} ({err}); choose another port (0 = any free port)"
            ) from err
        self.host, self.port = host, int(self._server.port)
        self.encoder = StepEncoder(delta, links=links, scene_max_agents=scene_max_agents)
        self._period, self._last = (1.0 / fps if fps else 0.0), 0.0
        self._closed = False

    @property
    def url(self) -> str:
        """What to open in the Foxglove app (Open connection -> Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    def publish(self, messages: Sequence[tuple[str, bytes]]) -> None:
        """Send one step's encoded messages (``[(topic, bytes)]``, as :meth:`StepEncoder.encode` makes them)."""
        if self._closed:
            return
        wait = self._last + self._period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._last = time.monotonic()
        now = time.time_ns()
        for topic, data in messages:
            self._channels[topic].log(data, log_time=now)

    def add_step(
        self,
        step: int,
        positions: Any,
        leader_mask: Any = None,
        metrics: Mapping[str, float] | None = None,
        neighbours: tuple[Any, Any] | None = None,
    ) -> None:
        """Encode and send one step (the :meth:`McapRecorder.add_step` arguments), with no file."""
        self.publish(self.encoder.encode(step, positions, leader_mask, metrics, neighbours)[1])

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if not self._closed:
            self._closed = True
            for channel in self._channels.values():
                channel.close()
            self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
