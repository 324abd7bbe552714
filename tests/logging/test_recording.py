"""MCAP recorder: official schemas (decoded with the schema each file carries), round trip, large swarms,
truncation, SIGKILL / SIGTERM / SIGINT (with and without the entry points' signal policy), other format versions
refused."""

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
from _cli import default_signals
from foxglove.messages import PointCloud, SceneUpdate
from mcap.reader import make_reader

from scarlib.logging.mcap_reader import message_class

try:
    import jsonschema  # with the dev install
except ImportError:  # pragma: no cover
    jsonschema = None
from scarlib.logging.mcap_recorder import METRICS_SCHEMA, McapRecorder, read_recording, recording_summary

REPO = Path(__file__).resolve().parents[2]
B, N, T, DT = 2, 7, 12, 0.1
OFFICIAL = {"foxglove.PointCloud": PointCloud.get_schema().data, "foxglove.SceneUpdate": SceneUpdate.get_schema().data}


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


def _messages(path: Path) -> dict[str, list]:
    """``{topic: [(decoded, mcap message)]}``: each message decoded with the schema shipped in the file and
    checked against it (the schema is the SDK's maintained one; every byte belongs to a known field)."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None, channel.topic  # every channel has its schema
            if schema.encoding == "protobuf":
                assert schema.data == OFFICIAL[schema.name] and channel.message_encoding == "protobuf"
                decoded = message_class(schema.name, schema.data).FromString(message.data)
                known = type(decoded)()
                known.CopyFrom(decoded)
                known.DiscardUnknownFields()
                assert known.SerializeToString() == message.data  # nothing outside the official schema
            else:
                assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
                decoded = json.loads(message.data)
                if jsonschema is not None:
                    jsonschema.validate(decoded, json.loads(schema.data))
                assert isinstance(decoded["step"], int)
            out.setdefault(channel.topic, []).append((decoded, message))
    return out


def _ns(stamp) -> int:
    return stamp.seconds * 10**9 + stamp.nanos  # google.protobuf.Timestamp


def test_every_message_validates_against_the_official_schema(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    positions, leader, metrics = _write(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.statistics is not None
    topics = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert topics == {
        "/swarm/points": "foxglove.PointCloud",
        "/swarm": "foxglove.SceneUpdate",
        "/metrics": "scarlib.Metrics",
    }
    assert set(summary.statistics.channel_message_counts.values()) == {T}
    seen = _messages(path)
    assert [m.log_time for _, m in seen["/swarm/points"]] == [round(t * DT * 1e9) for t in range(T)]
    for t, (cloud, message) in enumerate(seen["/swarm/points"]):
        assert _ns(cloud.timestamp) == message.log_time == message.publish_time and cloud.frame_id == "world"
        assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8), ("leader", 12), ("env", 14)]
        assert cloud.point_stride == 16 and len(cloud.data) == 16 * B * N and cloud.pose.orientation.w == 1
        pts = np.frombuffer(
            cloud.data,
            np.dtype(
                {
                    "names": ["x", "y", "z", "leader", "env"],
                    "formats": ["<f4", "<f4", "<f4", "u1", "<u2"],
                    "offsets": [0, 4, 8, 12, 14],
                    "itemsize": 16,
                }
            ),
        )
        np.testing.assert_array_equal(np.stack([pts["x"], pts["y"]], -1), positions[t].reshape(-1, 2))
        assert (pts["z"] == 0).all() and pts["env"].tolist() == np.repeat(np.arange(B), N).tolist()
        np.testing.assert_array_equal(pts["leader"].astype(bool), leader[t].ravel())
    for t, (scene, message) in enumerate(seen["/swarm"]):
        assert [e.id for e in scene.entities] == [f"env/{b}" for b in range(B)]
        for b, e in enumerate(scene.entities):
            assert _ns(e.timestamp) == message.log_time and e.frame_id == "world" and e.HasField("lifetime")
            assert len(e.spheres) == N and all(s.pose.orientation.w == 1 for s in e.spheres)
            xy = np.array([[s.pose.position.x, s.pose.position.y] for s in e.spheres])
            np.testing.assert_array_equal(xy.astype(np.float32), positions[t, b])
            sizes = np.array([s.size.x for s in e.spheres])
            (lead,) = np.flatnonzero(leader[t, b])
            assert sizes[lead] == pytest.approx(0.8) and sizes[~leader[t, b]].tolist() == [0.4] * (N - 1)
            assert all(e.spheres[i].color != e.spheres[lead].color for i in range(N) if i != lead)
            assert {kv.key: kv.value for kv in e.metadata} == {"n_agents": str(N), "leaders": f"[{lead}]"}
    assert [m for m, _ in seen["/metrics"]] == [{"step": t, **metrics[t]} for t in range(T)]
    assert metadata["scarlib"]["seed"] == "3" and json.loads(metadata["scarlib"]["config"])["task"] == "flocking"
    assert METRICS_SCHEMA["required"] == ["step"]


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
    assert s["complete"] and s["topics"]["/swarm/points"]["schema"] == "foxglove.PointCloud"
    assert {k: v["messages"] for k, v in s["topics"].items()} == {"/swarm/points": T, "/swarm": T, "/metrics": T}


def test_large_swarm_points_only(tmp_path: Path) -> None:
    """Past ``scene_max_agents`` agents an env only goes in the compact cloud; steps need not start at 0."""
    pos = np.random.default_rng(2).normal(size=(3, 2, 5000, 2)).astype(np.float32)
    with McapRecorder(tmp_path / "big.mcap", dt=0.5, expected_steps=3) as rec:
        for t in range(3):
            rec.add_step(10 + t, pos[t], metrics={"x": t})
    got = read_recording(tmp_path / "big.mcap")
    assert got.complete and got.leader is None and got.steps.tolist() == [10, 11, 12]
    np.testing.assert_array_equal(got.positions, pos)
    assert set(_messages(tmp_path / "big.mcap")) == {"/swarm/points", "/metrics"}
    assert (tmp_path / "big.mcap").stat().st_size < 3 * 2 * 5000 * 16  # 16 bytes a point at most, compressed
    with McapRecorder(tmp_path / "many.mcap") as rec:  # 6 envs of 50: the scene holds the first 200 // 50
        rec.add_step(0, np.zeros((6, 50, 2)))
    [(scene, _)] = _messages(tmp_path / "many.mcap")["/swarm"]
    assert [e.id for e in scene.entities] == [f"env/{b}" for b in range(4)]
    assert read_recording(tmp_path / "many.mcap").positions.shape == (1, 6, 50, 2)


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
    [(scene, _)] = _messages(tmp_path / "t.mcap")["/swarm"]
    lines = [e.lines for e in scene.entities]
    assert lines[0][0].type == 2 and len(lines[0][0].points) == 2 * N  # LINE_LIST
    assert len(lines[1][0].points) == 2 * (N - 2)  # links touching the NaN agent are dropped
    assert len(scene.entities[1].spheres) == N - 1  # and so is its sphere (it stays in the cloud)


def _other_version_file(path: Path, info: dict[str, str] | None) -> Path:
    """A recording the way other format versions look: the JSON ``/swarm`` scene of the recorders before end
    records (``info``: its ``scarlib.recording`` record, None: none), one step."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if info is not None:
            w.add_metadata("scarlib.recording", info)
        swarm = w.register_channel("/swarm", "json", w.register_schema("foxglove.SceneUpdate", "jsonschema", b"{}"))
        spheres = [{"pose": {"position": {"x": float(i), "y": -1.0, "z": 0.0}}} for i in range(3)]
        data = json.dumps({"entities": [{"id": "env/0", "spheres": spheres}]}).encode()
        w.add_message(swarm, log_time=0, publish_time=0, sequence=0, data=data)
        w.finish()
    return path


@pytest.mark.parametrize(
    ("info", "version"),
    [
        ({"delta": "0.5", "dt": "1.0"}, "1"),  # the JSON-scene recorder: no end record, no format key
        (None, "1"),  # no scarlib.recording record at all
        ({"format": "4", "end_record": "true", "dt": "1.0"}, "4"),  # a newer marker
    ],
)
def test_recordings_of_another_format_version_are_refused_in_one_line(
    tmp_path: Path, info: dict[str, str] | None, version: str
) -> None:
    from scarlib.logging.mcap_reader import FORMAT_VERSION, RecordingFormatError

    path = _other_version_file(tmp_path / "other.mcap", info)
    for read in (read_recording, recording_summary):
        with pytest.raises(RecordingFormatError) as err:
            read(path)
        line = str(err.value)
        assert "\n" not in line and str(path) in line
        assert f"format version {version}," in line and "reads format versions 2, 3 only" in line
    assert FORMAT_VERSION == "3" and version != FORMAT_VERSION


def test_the_current_recorder_writes_the_read_format(tmp_path: Path) -> None:
    from scarlib.logging.mcap_reader import FORMAT_KEY, FORMAT_VERSION

    with McapRecorder(tmp_path / "now.mcap", delta=0.5) as rec:
        rec.add_step(0, np.zeros((1, 3, 2), np.float32))
    with open(tmp_path / "now.mcap", "rb") as f:
        info = dict(next(m for m in make_reader(f).iter_metadata() if m.name == "scarlib.recording").metadata)
    assert info[FORMAT_KEY] == FORMAT_VERSION and read_recording(tmp_path / "now.mcap").complete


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
    from scarlib.process import terminate_as_interrupt
    from scarlib.stopping import stop_point

    if sys.argv[5] == "policy":  # as the console entry points do
        terminate_as_interrupt()
    rng = np.random.default_rng(0)
    rec = McapRecorder(path, {"seed": "0"}, chunk_size=chunk_size)
    for t in range(1000):
        rec.add_step(t, rng.uniform(-5, 5, size=(2, 7, 2)).astype(np.float32), metrics={"t": t})
        print(t, int(rec._pending_bytes == 0), flush=True)
        # stop at step argv[3], or (pending mode) at the first step after it that is not flushed yet
        if t >= int(sys.argv[3]) and (sys.argv[4] == "exact" or rec._pending_bytes > 0):
            print("ready", flush=True)
            while True:  # as a rollout waits between its steps
                time.sleep(0.05)
                stop_point()
    """
)


def _child_positions(k: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(-5, 5, size=(2, 7, 2)).astype(np.float32) for _ in range(k)])


def _run_child(
    tmp_path: Path, chunk_size: int, stop_at: int, sig: int, mode: str = "exact", policy: bool = False
) -> tuple[Path, list[str], int]:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    path = tmp_path / "child.mcap"
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), str(chunk_size), str(stop_at), mode, "policy" if policy else "-"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=default_signals,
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


@pytest.mark.parametrize(
    "sig, policy", [(signal.SIGTERM, True), (signal.SIGINT, False)], ids=["SIGTERM-entry-point-policy", "SIGINT"]
)
def test_interruption_closes_file(tmp_path: Path, sig: int, policy: bool) -> None:
    path, _, rc = _run_child(tmp_path, chunk_size=64 * 1024, stop_at=9, sig=sig, policy=policy)
    assert rc == (1 if policy else -signal.SIGINT)  # uncaught: Terminated exits 1, KeyboardInterrupt by SIGINT
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()  # seeking reader: needs the footer and summary section
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 3 * 10  # points, scene, metrics
    rec = read_recording(path)
    # a valid file with every step written so far, but the episode was cut short: never "complete"
    assert not rec.complete and rec.status == "incomplete: the process exited before close()"
    assert not recording_summary(path)["complete"] and recording_summary(path)["footer"]
    np.testing.assert_array_equal(rec.positions, _child_positions(10))


def test_sigterm_without_the_policy_kills_and_the_file_reads_to_its_last_chunk(tmp_path: Path) -> None:
    """Library code installs no handler: a plain script dies of SIGTERM, and the file still reads back."""
    path, lines, rc = _run_child(tmp_path, chunk_size=5000, stop_at=8, sig=signal.SIGTERM, mode="pending")
    assert rc == -signal.SIGTERM
    flushed = [int(t) for t, f in (line.split() for line in lines if line != "ready") if f == "1"]
    rec = read_recording(path)
    assert not rec.complete and rec.status.startswith("truncated: no footer")
    np.testing.assert_array_equal(rec.steps, np.arange(flushed[-1] + 1))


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


def test_recorders_install_no_signal_handler_and_one_exit_hook_while_open(tmp_path: Path) -> None:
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
        handlers = lambda: (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
        before = handlers()
        import scarlib.logging.mcap_recorder as m
        assert handlers() == before and hooks == [], (before, handlers(), hooks)
        a, b = m.McapRecorder(r"{0}/a.mcap"), m.McapRecorder(r"{0}/b.mcap")
        a.add_step(0, [[0.0, 0.0]])
        assert handlers() == before and len(hooks) == 1
        a.close()
        assert len(hooks) == 1  # b is still open
        b.close()
        assert handlers() == before and hooks == []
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


def test_an_interruption_inside_add_step_leaves_no_partial_step(tmp_path: Path, monkeypatch) -> None:
    frame = np.zeros((1, 3, 2))
    with pytest.raises(KeyboardInterrupt):
        with McapRecorder(tmp_path / "a.mcap") as rec:
            rec.add_step(0, frame, metrics={"t": 0})
            rec.add_step(1, frame + 1, metrics={"t": 1})
            real = type(rec._channels["/metrics"]).log
            calls = []

            def interrupted_log(channel, data, **kwargs):  # Ctrl-C after the step's first messages
                calls.append(1)
                if len(calls) == 2:
                    raise KeyboardInterrupt
                return real(channel, data, **kwargs)

            monkeypatch.setattr(type(rec._channels["/metrics"]), "log", interrupted_log)
            rec.add_step(2, frame + 2, metrics={"t": 2})
    got = read_recording(tmp_path / "a.mcap")
    assert not got.complete and got.status == "incomplete: the with block raised KeyboardInterrupt"
    np.testing.assert_array_equal(got.steps, [0, 1])  # step 2 had its scene or metrics written, not its points
    np.testing.assert_array_equal(got.positions, np.stack([frame, frame + 1]))
    assert [m["t"] for m in got.metrics] == [0, 1]
    rec2 = McapRecorder(tmp_path / "b.mcap")
    rec2.close()
    rec2.close()  # idempotent
    with pytest.raises(RuntimeError):
        rec2.add_step(0, np.zeros((1, 3, 2)))
