"""Live view: a loopback WebSocket client (stdlib only, 127.0.0.1, bounded by timeouts) sees the channels and data."""

from __future__ import annotations

import base64
import json
import logging
import os
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from scarlib.logging.live import LiveView
from scarlib.logging.mcap_reader import message_class
from scarlib.logging.mcap_recorder import McapRecorder

TOPICS = {"/swarm/points": "foxglove.PointCloud", "/swarm": "foxglove.SceneUpdate", "/metrics": "scarlib.Metrics"}


class Client:
    """The least of a WebSocket client that the Foxglove protocol needs (RFC 6455 frames, no fragments)."""

    def __init__(self, port: int, timeout: float = 5.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
            ).encode()
        )
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self._recv()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _recv(self) -> bytes:
        data = self.sock.recv(1 << 16)
        if not data:
            raise ConnectionError("closed by the server")
        return data

    def frame(self) -> tuple[int, bytes]:
        """``(opcode, payload)`` of the next frame (server frames are not masked); a timeout loses nothing."""
        while True:
            if len(self.buf) >= 2:
                n = self.buf[1] & 0x7F
                head = {126: 4, 127: 10}.get(n, 2)
                if len(self.buf) >= head:
                    if head > 2:
                        (n,) = struct.unpack(">H" if head == 4 else ">Q", self.buf[2:head])
                    if len(self.buf) >= head + n:
                        op, payload, self.buf = self.buf[0] & 0x0F, self.buf[head : head + n], self.buf[head + n :]
                        return op, payload
            self.buf += self._recv()

    def send_json(self, obj: dict) -> None:
        payload, mask = json.dumps(obj).encode(), os.urandom(4)
        assert len(payload) < 126
        masked = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
        self.sock.sendall(bytes([0x81, 0x80 | len(payload)]) + mask + masked)

    def close(self) -> None:
        try:
            self.sock.sendall(bytes([0x88, 0x80]) + os.urandom(4))  # a close frame with no payload
        finally:
            self.sock.close()


def _subscribe(client: Client) -> dict[int, dict]:
    """Read serverInfo + advertise, subscribe to every channel: ``{subscription id: channel}``."""
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + 10
    while set(channels) != set(TOPICS):
        assert time.monotonic() < deadline, channels
        op, payload = client.frame()
        if op == 1:
            msg = json.loads(payload)
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
    assert {t: c["schemaName"] for t, c in channels.items()} == TOPICS
    subs = {i: c for i, c in enumerate(channels.values(), start=1)}
    client.send_json({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]})
    return subs


def _receive(client: Client, subs: dict[int, dict], publish, topics: set[str], limit_s: float = 15) -> dict[str, bytes]:
    """Call ``publish()`` until a message of each of ``topics`` arrived (bounded); ``{topic: payload}``."""
    got: dict[str, bytes] = {}
    client.sock.settimeout(0.2)
    deadline = time.monotonic() + limit_s
    while not topics <= set(got):
        assert time.monotonic() < deadline, f"no message on {topics - set(got)} within {limit_s} s"
        publish()
        try:
            while True:
                op, payload = client.frame()
                if op == 2 and payload[0] == 1:  # MessageData: op, subscription id u32, log time u64, data
                    (sub,) = struct.unpack_from("<I", payload, 1)
                    got.setdefault(subs[sub]["topic"], payload[13:])
        except TimeoutError:
            pass
    return got


def test_live_view_serves_channels_and_messages() -> None:
    pos = np.random.default_rng(0).uniform(-3, 3, size=(2, 9, 2)).astype(np.float32)
    lead = np.zeros((2, 9), bool)
    lead[1, 4] = True
    with LiveView(port=0, delta=0.2) as live:
        assert live.port > 0 and live.url == f"ws://127.0.0.1:{live.port}"
        client = Client(live.port)
        try:
            subs = _subscribe(client)
            got = _receive(client, subs, lambda: live.add_step(3, pos, lead, {"reward": 0.5}), set(TOPICS))
        finally:
            client.close()
    schema = next(c for c in subs.values() if c["topic"] == "/swarm/points")
    cloud = message_class(schema["schemaName"], base64.b64decode(schema["schema"])).FromString(got["/swarm/points"])
    points = np.frombuffer(
        cloud.data,
        np.dtype(
            {
                "names": ["x", "y", "leader"],
                "formats": ["<f4", "<f4", "u1"],
                "offsets": [0, 4, 12],
                "itemsize": cloud.point_stride,
            }
        ),
    )
    np.testing.assert_array_equal(np.stack([points["x"], points["y"]], -1), pos.reshape(-1, 2))
    np.testing.assert_array_equal(points["leader"].astype(bool), lead.ravel())
    assert json.loads(got["/metrics"]) == {"step": 3, "reward": 0.5}


def test_recorder_sends_the_recorded_messages_live(tmp_path: Path) -> None:
    pos = np.random.default_rng(1).uniform(-3, 3, size=(1, 5, 2)).astype(np.float32)
    with LiveView(port=0) as live:
        client = Client(live.port)
        try:
            subs = _subscribe(client)
            steps = iter(range(10_000))
            with McapRecorder(tmp_path / "ep.mcap", delta=0.3, live=live) as rec:
                got = _receive(client, subs, lambda: rec.add_step(next(steps), pos), {"/swarm/points", "/swarm"})
        finally:
            client.close()
    with open(tmp_path / "ep.mcap", "rb") as f:
        recorded = {(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages()}
    assert ("/swarm/points", got["/swarm/points"]) in recorded and ("/swarm", got["/swarm"]) in recorded


def test_port_in_use_is_refused_and_close_is_idempotent() -> None:
    with LiveView(port=0) as first:
        with pytest.raises(RuntimeError, match="cannot listen"):
            LiveView(port=first.port)
    first.close()
    first.add_step(0, np.zeros((1, 3, 2)))  # closed: nothing sent, no error


# --- issue 35: the live view never blocks training or shutdown ------------------------------------------------


def _stuck_client(port: int) -> Client:
    """A client that handshakes, subscribes to every channel and then never reads (a tiny receive buffer)."""
    client = Client(port)
    client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    _subscribe(client)
    return client


def _drive(live: LiveView, steps: int, limit_s: float = 30.0) -> float:
    """Send ``steps`` frames of 400 agents; the seconds it took (asserted under ``limit_s``: sends never wait)."""
    pos = np.random.default_rng(2).uniform(-3, 3, size=(4, 100, 2)).astype(np.float32)
    t0 = time.monotonic()
    for step in range(steps):
        live.add_step(step, pos, None, {"reward": 0.5})
        assert time.monotonic() - t0 < limit_s, f"sending blocked: {step} steps in {limit_s} s"
    return time.monotonic() - t0


def _bounded_close(live: LiveView, limit_s: float) -> float:
    """Run ``live.close()`` in a daemon thread; its duration, failing (not hanging) past ``limit_s``."""
    closer = threading.Thread(target=live.close, daemon=True)
    t0 = time.monotonic()
    closer.start()
    closer.join(limit_s)
    assert not closer.is_alive(), f"LiveView.close() still blocked after {limit_s} s"
    return time.monotonic() - t0


def _close_all(clients: list[Client]) -> None:
    for client in clients:
        client.sock.close()


@pytest.mark.parametrize("n_clients", [1, 30])
def test_close_returns_with_clients_that_never_read(n_clients: int) -> None:
    # ~3000 frames x ~6 KB = ~18 MB per client: far past what the kernel's socket buffers can hold for a
    # client that never reads, so today's server stop() waited on it for ever.
    kwargs: dict[str, Any] = {"max_clients": n_clients} if n_clients > 8 else {}  # 1: today's signature too
    live = LiveView(port=0, delta=0.2, **kwargs)
    clients = [_stuck_client(live.port) for _ in range(n_clients)]
    try:
        _drive(live, 3000)
        assert _bounded_close(live, 5.0) < 5.0
    finally:
        _close_all(clients)


def test_slow_client_is_dropped_with_one_line_and_memory_stays_bounded(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    with LiveView(port=0, delta=0.2, max_clients=4, client_buffer_bytes=256 << 10) as live:
        clients = [_stuck_client(live.port) for _ in range(4)]
        try:
            deadline = time.monotonic() + 20
            while live.clients:  # each stuck client passes its 256 KiB bound and is dropped
                assert time.monotonic() < deadline, f"{live.clients} stuck clients still served"
                _drive(live, 50)
        finally:
            _close_all(clients)
    drops = [r for r in caplog.records if "reads too slowly" in r.getMessage()]
    assert len(drops) == 4 and len({r.getMessage().split()[3] for r in drops}) == 4  # one line, one client each


def test_client_that_leaves_mid_stream_costs_one_line(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    with LiveView(port=0, delta=0.2) as live:
        client = _stuck_client(live.port)
        port = client.sock.getsockname()[1]
        _drive(live, 100)
        client.sock.close()  # gone without a close frame, with data unread: the server's writes fail
        _drive(live, 1500)
        time.sleep(0.5)
    lines = [r for r in caplog.records if r.levelno >= logging.WARNING or f":{port} " in r.getMessage() + " "]
    assert not [r for r in caplog.records if "Broken pipe" in r.getMessage()]
    dropped = [r for r in lines if f":{port} " in r.getMessage() and "connected" not in r.getMessage()]
    assert len(dropped) == 1, [r.getMessage() for r in lines]


def test_clients_past_max_clients_are_refused_with_one_line(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    with LiveView(port=0, max_clients=2) as live:
        first, second = Client(live.port), Client(live.port)
        try:
            with pytest.raises(AssertionError, match="503"):
                Client(live.port)
            assert live.clients == 2
        finally:
            first.close()
            second.close()
        deadline = time.monotonic() + 5
        while live.clients:  # the freed slots serve again
            assert time.monotonic() < deadline
            time.sleep(0.05)
        Client(live.port).close()
    assert len([r for r in caplog.records if "refused" in r.getMessage()]) == 1


def test_only_the_sdk_subprotocol_is_accepted() -> None:
    with LiveView(port=0) as live, socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                "Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"
            ).encode()
        )
        assert sock.recv(4096).startswith(b"HTTP/1.1 400")
