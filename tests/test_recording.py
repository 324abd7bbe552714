"""MCAP recorder: round trip through the mcap library's own reader, truncation, SIGKILL / SIGTERM / SIGINT."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from scarlib.logging.mcap_recorder import McapRecorder, read_recording, recording_summary

REPO = Path(__file__).resolve().parents[1]
B, N, T, DT = 2, 7, 12, 0.1


def _episode(seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[dict[str, float]]]:
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-5, 5, size=(T, B, N, 2)).astype(np.float32)
    leader = np.zeros((T, B, N), dtype=bool)
    leader[:, 0, 0] = True
    leader[:, 1, 3] = True
    leader[T // 2 :, 1, 3], leader[T // 2 :, 1, 5] = False, True  # the leader changes mid-episode
    metrics = [{"reward_mean": float(rng.normal()), "cohesion": float(rng.normal())} for _ in range(T)]
    return positions, leader, metrics


def _write(path: Path, chunk_size: int = 64 * 1024) -> tuple[np.ndarray, np.ndarray, list[dict[str, float]]]:
    positions, leader, metrics = _episode()
    meta = {"config": json.dumps({"task": "flocking", "n_agents": N}), "seed": "3"}
    with McapRecorder(path, meta, delta=0.4, dt=DT, chunk_size=chunk_size) as rec:
        for t in range(T):
            rec.add_step(t, positions[t], leader[t], metrics=metrics[t])
    return positions, leader, metrics


def test_roundtrip_with_mcap_reader(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    positions, leader, metrics = _write(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert set(topics) == {"/swarm", "/metrics"}
        for topic, schema_name in [("/swarm", "foxglove.SceneUpdate"), ("/metrics", "scarlib.Metrics")]:
            ch = topics[topic]
            schema = summary.schemas[ch.schema_id]
            assert (schema.name, schema.encoding, ch.message_encoding) == (schema_name, "jsonschema", "json")
            json.loads(schema.data)  # a JSON schema document
            assert summary.statistics.channel_message_counts[ch.id] == T
        scene_schema = json.loads(summary.schemas[topics["/swarm"].schema_id].data)
        entity = scene_schema["properties"]["entities"]["items"]
        assert entity["title"] == "foxglove.SceneEntity"
        sphere = entity["properties"]["spheres"]["items"]["properties"]
        assert set(sphere) >= {"pose", "size", "color"}

        seen = {"/swarm": [], "/metrics": []}
        for _, channel, message in reader.iter_messages():
            seen[channel.topic].append(message)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}

    assert [m.log_time for m in seen["/swarm"]] == [round(t * DT * 1e9) for t in range(T)]
    for t, message in enumerate(seen["/swarm"]):
        scene = json.loads(message.data)
        assert [e["id"] for e in scene["entities"]] == [f"env/{b}" for b in range(B)]
        for b, e in enumerate(scene["entities"]):
            ts = e["timestamp"]
            assert ts["sec"] * 10**9 + ts["nsec"] == message.log_time
            assert len(e["spheres"]) == N
            xy = np.array([[s["pose"]["position"]["x"], s["pose"]["position"]["y"]] for s in e["spheres"]])
            np.testing.assert_array_equal(xy.astype(np.float32), positions[t, b])
            sizes = np.array([s["size"]["x"] for s in e["spheres"]])
            colors = [tuple(s["color"].values()) for s in e["spheres"]]
            (lead,) = np.flatnonzero(leader[t, b])
            assert sizes[lead] > sizes.max(initial=0, where=~leader[t, b])
            assert sizes[~leader[t, b]].tolist() == [0.4] * (N - 1)  # diameter δ: the collision disc δ/2
            assert all(colors[i] != colors[lead] for i in range(N) if i != lead)
    got_metrics = [json.loads(m.data) for m in seen["/metrics"]]
    assert got_metrics == [{"step": t, **metrics[t]} for t in range(T)]
    assert metadata["scarlib"]["seed"] == "3"
    assert json.loads(metadata["scarlib"]["config"])["task"] == "flocking"


def test_read_recording_roundtrip(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    positions, leader, metrics = _write(path)
    rec = read_recording(path)
    assert rec.positions.dtype == np.float32 and rec.positions.shape == (T, B, N, 2)
    np.testing.assert_array_equal(rec.positions, positions)
    np.testing.assert_array_equal(rec.leader, leader)
    np.testing.assert_array_equal(rec.steps, np.arange(T))
    assert rec.metrics == [{"step": t, **metrics[t]} for t in range(T)]
    assert rec.metadata["seed"] == "3" and rec.complete and rec.delta == pytest.approx(0.4)
    s = recording_summary(path)
    assert s["complete"] and s["topics"]["/swarm"]["schema"] == "foxglove.SceneUpdate"
    assert {k: v["messages"] for k, v in s["topics"].items()} == {"/swarm": T, "/metrics": T}


def test_torch_input_links_and_nonfinite(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    pos = torch.randn(B, N, 2)
    pos[1, 2, 0] = float("nan")
    idx = torch.arange(N).roll(1).expand(B, N).unsqueeze(-1)  # each agent linked to its predecessor
    mask = torch.ones(B, N, 1, dtype=torch.bool)
    with McapRecorder(tmp_path / "t.mcap", links=True) as rec:
        rec.add_step(0, pos, None, {"x": float("inf")}, neighbours=(idx, mask))
    got = read_recording(tmp_path / "t.mcap")
    np.testing.assert_array_equal(got.positions[0], pos.numpy())  # NaN == NaN for assert_array_equal
    assert got.leader is None and got.metrics == [{"step": 0, "x": None}]
    with open(tmp_path / "t.mcap", "rb") as f:
        (_, _, msg), *_ = make_reader(f).iter_messages(topics=["/swarm"])
    lines = [e["lines"] for e in json.loads(msg.data)["entities"]]
    assert lines[0][0]["type"] == 2 and len(lines[0][0]["points"]) == 2 * N
    assert len(lines[1][0]["points"]) == 2 * (N - 2)  # links touching the NaN agent are dropped


def test_truncated_file_reads_complete_prefix(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    positions, _, _ = _write(path, chunk_size=1)  # one chunk per step
    data = path.read_bytes()
    counts = []
    for cut in np.linspace(200, len(data) - 1, 25).astype(int):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        rec = read_recording(part)
        k = len(rec.steps)
        counts.append(k)
        assert not rec.complete
        np.testing.assert_array_equal(rec.steps, np.arange(k))
        np.testing.assert_array_equal(rec.positions.reshape(k, B, N, 2), positions[:k])
        assert len(rec.metrics) == k
    assert counts == sorted(counts) and counts[-1] == T and counts[0] < T


CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from scarlib.logging.mcap_recorder import McapRecorder

    path, chunk_size = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(0)
    rec = McapRecorder(path, {"seed": "0"}, chunk_size=chunk_size)
    for t in range(1000):
        rec.add_step(t, rng.uniform(-5, 5, size=(2, 7, 2)).astype(np.float32), metrics={"t": t})
        print(t, int(rec._pending_bytes == 0), flush=True)
        # stop at step argv[3], or (pending mode) at the first step after it that is not flushed yet
        if t >= int(sys.argv[3]) and (sys.argv[4] == "exact" or rec._pending_bytes > 0):
            print("ready", flush=True)
            while True:
                time.sleep(0.05)
    """
)


def _child_positions(k: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(-5, 5, size=(2, 7, 2)).astype(np.float32) for _ in range(k)])


def _run_child(
    tmp_path: Path, chunk_size: int, stop_at: int, sig: int, mode: str = "exact"
) -> tuple[Path, list[str], int]:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    path = tmp_path / "child.mcap"
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), str(chunk_size), str(stop_at), mode],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line.strip())
        if line.strip() == "ready":
            break
    proc.send_signal(sig)
    rc = proc.wait(timeout=30)
    return path, lines, rc


def test_sigkill_mid_episode_readable_up_to_last_chunk(tmp_path: Path) -> None:
    # ~2 KB per step: a chunk closes (and is flushed) every few steps; the kill comes with steps pending
    path, lines, rc = _run_child(tmp_path, chunk_size=5000, stop_at=8, sig=signal.SIGKILL, mode="pending")
    assert rc == -signal.SIGKILL
    flushed = [int(t) for t, f in (line.split() for line in lines if line != "ready") if f == "1"]
    last = int(lines[-2].split()[0])
    assert len(flushed) >= 2 and flushed[-1] < last  # some steps were still pending at the kill
    rec = read_recording(path)
    k = flushed[-1] + 1
    assert not rec.complete
    np.testing.assert_array_equal(rec.steps, np.arange(k))
    np.testing.assert_array_equal(rec.positions, _child_positions(k))
    assert [m["t"] for m in rec.metrics] == list(range(k))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_closes_file(tmp_path: Path, sig: int) -> None:
    path, _, rc = _run_child(tmp_path, chunk_size=64 * 1024, stop_at=9, sig=sig)
    assert rc != 0  # the previous handler still runs: default SIGTERM kills, SIGINT raises KeyboardInterrupt
    if sig == signal.SIGTERM:
        assert rc == -signal.SIGTERM
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()  # seeking reader: needs the footer and summary section
    assert summary is not None and summary.statistics.message_count == 2 * 10
    rec = read_recording(path)
    # a valid file with every step written so far, but the episode was cut short: never "complete"
    assert not rec.complete and rec.status == f"incomplete: interrupted by {signal.Signals(sig).name}"
    assert not recording_summary(path)["complete"] and recording_summary(path)["footer"]
    np.testing.assert_array_equal(rec.positions, _child_positions(10))


IGNORING_CHILD = textwrap.dedent(
    """
    import signal, sys
    import numpy as np
    from scarlib.logging.mcap_recorder import McapRecorder

    path, steps = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(0)
    rec = McapRecorder(path, {"seed": "0"})
    print(signal.getsignal(signal.SIGINT) == signal.SIG_IGN, flush=True)
    for t in range(steps):
        rec.add_step(t, rng.uniform(-5, 5, size=(2, 7, 2)).astype(np.float32), metrics={"t": t})
        if t == 3:
            print("ready", flush=True)
            sys.stdin.readline()  # the parent sends SIGINT, then a line
    rec.close()
    print("done", flush=True)
    """
)


def test_ignored_sigint_stays_ignored(tmp_path: Path) -> None:
    """A background job (SIGINT ignored, as a shell's ``cmd &`` sets it) goes on recording through a SIGINT."""
    script = tmp_path / "child.py"
    script.write_text(IGNORING_CHILD)
    path, steps = tmp_path / "bg.mcap", 12
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), str(steps)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    assert proc.stdout is not None and proc.stdin is not None
    assert proc.stdout.readline().strip() == "True"  # still ignored with a recorder open
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGINT)
    proc.stdin.write("go\n")
    proc.stdin.flush()
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and out.strip() == "done"
    rec = read_recording(path)
    assert rec.complete and rec.status == "complete"
    np.testing.assert_array_equal(rec.steps, np.arange(steps))  # nothing lost after the SIGINT
    np.testing.assert_array_equal(rec.positions, _child_positions(steps))


def test_import_installs_nothing_and_close_restores_handlers(tmp_path: Path) -> None:
    code = textwrap.dedent(
        """
        import atexit, signal
        hooks = []  # atexit hooks of the recorder's module that are registered now
        register, unregister = atexit.register, atexit.unregister
        def spy_register(f, *a, **k):
            if f.__module__ == "scarlib.logging.mcap_recorder":
                hooks.append(f)
            return register(f, *a, **k)
        def spy_unregister(f):
            while f in hooks:
                hooks.remove(f)
            return unregister(f)
        atexit.register, atexit.unregister = spy_register, spy_unregister
        before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
        import scarlib.logging.mcap_recorder as m
        after = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
        assert after == before and hooks == [], (before, after, hooks)
        mine = lambda s, f: None
        signal.signal(signal.SIGTERM, mine)
        a, b = m.McapRecorder(r"{0}/a.mcap"), m.McapRecorder(r"{0}/b.mcap")
        assert signal.getsignal(signal.SIGTERM) is m._on_signal and len(hooks) == 1
        a.close()
        assert signal.getsignal(signal.SIGTERM) is m._on_signal and len(hooks) == 1  # b is still open
        b.close()
        assert signal.getsignal(signal.SIGTERM) is mine and signal.getsignal(signal.SIGINT) is before[0]
        assert hooks == []
        print("ok")
        """
    ).replace("{0}", str(tmp_path))
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_incomplete_episodes_never_read_complete(tmp_path: Path) -> None:
    frame = np.zeros((1, 6, 2))
    short = McapRecorder(tmp_path / "short.mcap", expected_steps=3)
    short.add_step(0, frame)
    short.close()
    assert read_recording(tmp_path / "short.mcap").status == "incomplete: 1 of 3 steps written"
    with pytest.raises(ZeroDivisionError):
        with McapRecorder(tmp_path / "raised.mcap") as rec:
            rec.add_step(0, frame)
            raise ZeroDivisionError
    assert read_recording(tmp_path / "raised.mcap").status == "incomplete: the with block raised ZeroDivisionError"
    rec = McapRecorder(tmp_path / "finally.mcap")
    try:
        try:
            rec.add_step(0, frame)
            raise KeyError("x")
        finally:
            rec.close()  # as a rollout's finally block does
    except KeyError:
        pass
    assert not read_recording(tmp_path / "finally.mcap").complete
    whole = McapRecorder(tmp_path / "whole.mcap", expected_steps=2)
    whole.add_step(0, frame)
    whole.add_step(1, frame)
    whole.close()
    assert read_recording(tmp_path / "whole.mcap").complete
    assert recording_summary(tmp_path / "whole.mcap")["complete"]


def test_in_process_signal_chains_to_previous_handler(tmp_path: Path) -> None:
    calls = []
    original = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))
    try:
        rec = McapRecorder(tmp_path / "a.mcap")
        rec.add_step(0, np.zeros((1, 3, 2)))
        os.kill(os.getpid(), signal.SIGTERM)
        assert calls == [signal.SIGTERM]
        assert rec.closed
        rec.add_step(1, np.zeros((1, 3, 2)))  # closed by the signal: ignored, not an error
        got = read_recording(tmp_path / "a.mcap")
        assert not got.complete and got.status == "incomplete: interrupted by SIGTERM"
        assert len(got.steps) == 1  # the step after the signal was not written
    finally:
        signal.signal(signal.SIGTERM, original)
    rec2 = McapRecorder(tmp_path / "b.mcap")
    rec2.close()
    rec2.close()  # idempotent
    with pytest.raises(RuntimeError):
        rec2.add_step(0, np.zeros((1, 3, 2)))
