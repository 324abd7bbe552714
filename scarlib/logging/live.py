"""Serve the recording channels live to the Foxglove app over a WebSocket (``foxglove-sdk``'s server).

A :class:`LiveView` listens on ``127.0.0.1:<port>`` and advertises the recorder's channels (``/swarm/points``,
``/swarm``, ``/metrics``, same schemas and messages). In the Foxglove app: *Open connection* -> *Foxglove
WebSocket* -> ``ws://127.0.0.1:<port>``. Messages carry the wall-clock time they were sent as log time (an
episode's own timestamps stay inside them), so episodes that restart at step 0 never move the app's clock back.

The view can never hold up training or shutdown: sending never waits on a client, a client that does not read
is dropped once its unsent data pass a bound, at most ``max_clients`` are served, and :meth:`LiveView.close`
returns within seconds whatever the clients do (each dropped or refused client costs one log line).

Example::

    with LiveView(port=8765) as live:                                   # port=0: any free port (live.port)
        with McapRecorder("ep.mcap", delta=0.1, live=live) as rec:       # the file and the app get each step
            rec.add_step(0, positions, leader_mask)
        live.add_step(1, positions)                                      # or without a file
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import foxglove

from scarlib.logging.mcap_recorder import METRICS_TOPIC, POINTS_TOPIC, SWARM_TOPIC, StepEncoder, open_channel

__all__ = ["LiveView"]

log = logging.getLogger(__name__)

#: The SDK's per-client lines (they name the relay's loopback socket) and its per-message socket errors once a
#: client is gone, up to ~850 a client: the front below logs one line per client instead.
_SDK_LOGGERS = (
    "foxglove.websocket.server",
    "foxglove.websocket.connected_client",
    "foxglove.websocket.connected_client.poller",
)
_SDK_CLIENT_LINES = (
    "Error sending message to client",
    "Error receiving from client",
    "Registered client",
    "Unregistered client",
    "Connection closed by client",
    "Started server on",
)
_REFUSED = b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"


class _QuietSocketErrors(logging.Filter):
    """Drop the SDK's per-client records (:data:`_SDK_CLIENT_LINES`); the server's other lines pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(_SDK_CLIENT_LINES)


_QUIET = _QuietSocketErrors()


class _Link:
    """One app connection: the client socket, its socket to the SDK server, and the bytes each way not yet sent."""

    def __init__(self, client: socket.socket, upstream: socket.socket, peer: str) -> None:
        self.client, self.upstream, self.peer = client, upstream, peer
        self.out: dict[socket.socket, bytearray] = {client: bytearray(), upstream: bytearray()}

    def other(self, sock: socket.socket) -> socket.socket:
        return self.upstream if sock is self.client else self.client


class _Front(threading.Thread):
    """Accepts the app's connections on the public port and relays them to the SDK server (one daemon thread).

    It never blocks on a client: sockets are non-blocking, a client whose unsent bytes pass ``buffer_bytes`` is
    dropped, connections past ``max_clients`` get HTTP 503, and :meth:`stop` closes every socket.
    """

    def __init__(self, listener: socket.socket, upstream_port: int, max_clients: int, buffer_bytes: int) -> None:
        super().__init__(name="scarlib-live-front", daemon=True)
        self.listener, self.upstream_port = listener, upstream_port
        self.max_clients, self.buffer_bytes = max_clients, buffer_bytes
        self.sel = selectors.DefaultSelector()
        self.wake_r, self.wake_w = socket.socketpair()
        self.links: dict[socket.socket, _Link] = {}
        self._stopping = False
        listener.setblocking(False)
        self.sel.register(listener, selectors.EVENT_READ, "accept")
        self.sel.register(self.wake_r, selectors.EVENT_READ, "wake")

    def clients(self) -> int:
        """How many clients are connected now."""
        return len(self.links) // 2

    def stop(self, timeout: float) -> None:
        """Close every socket (the thread's own exit) and wait at most ``timeout`` s."""
        self._stopping = True
        try:
            self.wake_w.send(b"x")
        except OSError:
            pass
        self.join(timeout)

    def run(self) -> None:
        try:
            while not self._stopping:
                for key, mask in self.sel.select(timeout=1.0):
                    if key.data == "accept":
                        self._accept()
                    elif key.data != "wake":
                        self._serve(key.fileobj, mask)  # type: ignore[arg-type]
        except Exception:  # never take the trainer down; the view just ends
            log.exception("live view: relay stopped")
        finally:
            for link in {id(v): v for v in self.links.values()}.values():
                self._drop(link, None)
            for sock in (self.listener, self.wake_r, self.wake_w):
                sock.close()
            self.sel.close()

    def _accept(self) -> None:
        try:
            client, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        peer = f"{addr[0]}:{addr[1]}"
        client.setblocking(False)
        if self.clients() >= self.max_clients:
            try:
                client.send(_REFUSED)
            except OSError:
                pass
            client.close()
            log.warning("live view: refused %s, already %d clients (max_clients)", peer, self.max_clients)
            return
        try:
            upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=2.0)
        except OSError as err:
            client.close()
            log.warning("live view: dropped %s, the server did not answer (%s)", peer, err)
            return
        upstream.setblocking(False)
        link = _Link(client, upstream, peer)
        for sock in (client, upstream):
            self.links[sock] = link
            self.sel.register(sock, selectors.EVENT_READ)
        log.info("live view: client %s connected (%d of at most %d)", peer, self.clients(), self.max_clients)

    def _serve(self, sock: socket.socket, mask: int) -> None:
        link = self.links.get(sock)
        if link is None:
            return
        try:
            if mask & selectors.EVENT_WRITE:
                buf = link.out[sock]
                del buf[: sock.send(buf)]
            if mask & selectors.EVENT_READ:
                data = sock.recv(1 << 16)
                if not data:  # the other side still gets what it was sent (e.g. the server's HTTP 400)
                    try:
                        link.other(sock).send(link.out[link.other(sock)])
                    except OSError:
                        pass
                    return self._drop(link, "disconnected" if sock is link.client else "closed by the server")
                target = link.other(sock)
                link.out[target] += data
                if len(link.out[target]) > self.buffer_bytes:
                    who = "client reads too slowly" if target is link.client else "server reads too slowly"
                    return self._drop(link, f"dropped, {who} ({len(link.out[target]) >> 10} KiB unsent)")
                self._want(link, target)
            self._want(link, sock)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as err:
            self._drop(link, f"dropped ({err.strerror or err})")

    def _want(self, link: _Link, sock: socket.socket) -> None:
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if link.out[sock] else 0)
        if self.sel.get_key(sock).events != events:
            self.sel.modify(sock, events)

    def _drop(self, link: _Link, why: str | None) -> None:
        """Close both sockets of ``link``; one log line (``why``) unless the view is closing."""
        for sock in (link.client, link.upstream):
            if self.links.pop(sock, None) is not None:
                self.sel.unregister(sock)
            sock.close()
        if why is not None:
            log.info("live view: client %s %s", link.peer, why)


class LiveView:
    """A Foxglove WebSocket server for the swarm channels; a context manager (``close()`` stops it).

    Only the ``foxglove.sdk.v1`` WebSocket subprotocol is accepted (the current Foxglove app and Lichtblick speak
    it); a client offering only ``foxglove.websocket.v1`` gets HTTP 400.

    Args:
        port: TCP port (0: a free one; the bound port is :attr:`port`).
        host: interface to listen on; the default keeps it on this machine.
        delta, links, scene_max_agents: drawing of :meth:`add_step` frames, as :class:`McapRecorder`.
        fps: at most this many steps a second (``add_step`` / ``publish`` wait), so a fast rollout can be
            watched; None: no pacing.
        max_clients: at most this many apps connected at once; one more gets HTTP 503 (and one log line).
        client_buffer_bytes: a client's unsent data past this are dropped with the client (one log line),
            so a client that never reads costs at most this much memory and never slows the sender.
        close_timeout: :meth:`close` gives the server at most this many seconds to stop, then moves on.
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
        max_clients: int = 8,
        client_buffer_bytes: int = 4 << 20,
        close_timeout: float = 3.0,
    ) -> None:
        if max_clients < 1 or client_buffer_bytes < 1:
            raise ValueError(f"live view: max_clients and client_buffer_bytes must be >= 1 ({max_clients=})")
        for name_ in _SDK_LOGGERS:
            logging.getLogger(name_).addFilter(_QUIET)  # idempotent: a logger holds a filter once
        try:
            listener = socket.create_server((host, int(port)))
        except OSError as err:
            raise RuntimeError(
                f"live view: cannot listen on {host}:{port} ({err}); choose another port (0 = any free port)"
            ) from err
        self._context = foxglove.Context()  # only the live channels: recordings have their own contexts
        self._channels = {t: open_channel(t, self._context) for t in (POINTS_TOPIC, SWARM_TOPIC, METRICS_TOPIC)}
        try:  # the SDK server is reached only through the front, on a loopback port of its own
            self._server = foxglove.start_server(
                name=name, host="127.0.0.1", port=0, context=self._context, message_backlog_size=256
            )
        except Exception as err:
            listener.close()
            raise RuntimeError(f"live view: cannot start the Foxglove server ({err})") from err
        self._front = _Front(listener, int(self._server.port), int(max_clients), int(client_buffer_bytes))
        self._front.start()
        self.host, self.port = host, int(listener.getsockname()[1])
        log.info("live view: serving %s (at most %d clients)", self.url, max_clients)
        self.max_clients, self.close_timeout = int(max_clients), float(close_timeout)
        self.encoder = StepEncoder(delta, links=links, scene_max_agents=scene_max_agents)
        self._period, self._last = (1.0 / fps if fps else 0.0), 0.0
        self._closed = False

    @property
    def url(self) -> str:
        """What to open in the Foxglove app (Open connection -> Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """How many clients are connected now."""
        return self._front.clients()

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
        alive: Any = None,
    ) -> None:
        """Encode and send one step (the :meth:`McapRecorder.add_step` arguments), with no file."""
        self.publish(self.encoder.encode(step, positions, leader_mask, metrics, neighbours, alive)[1])

    def close(self) -> None:
        """Stop the server (idempotent); returns within about ``2 * close_timeout`` s whatever clients do.

        The clients' sockets are closed first; the SDK's ``stop()`` then runs in a daemon thread, and if it has
        not returned by ``close_timeout`` one line is logged and the process goes on (signals stay honoured:
        the main thread only waits on a lock with a timeout).
        """
        if self._closed:
            return
        self._closed = True
        self._front.stop(self.close_timeout)
        for channel in self._channels.values():
            channel.close()
        stopper = threading.Thread(target=self._server.stop, name="scarlib-live-stop", daemon=True)
        stopper.start()
        stopper.join(self.close_timeout)
        if stopper.is_alive() or self._front.is_alive():
            log.warning(
                "live view: the server did not stop within %.1f s; left to end with the process", self.close_timeout
            )

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
