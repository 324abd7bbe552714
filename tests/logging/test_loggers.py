"""Metric sinks: the backend table, the one-line missing-extra error, and what wandb (offline) and mlflow (a local
file store) hold after a run of the sinks, read back with each backend's own format or client. No network."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from scarlib.logging import sinks as sinks_module
from scarlib.logging.sinks import (
    BACKENDS,
    LOGGER_NAMES,
    LoggerUnavailable,
    MetricSink,
    check_loggers,
    flatten_config,
    log_recording,
    make_sinks,
)

COLUMNS = ["iteration", "frames", "reward_mean", "loss_qvalue", "eval_nn_dist_mean"]
ROWS = [
    {"iteration": 1, "frames": 20, "reward_mean": -0.5, "loss_qvalue": 1.25, "eval_nn_dist_mean": None},
    {"iteration": 2, "frames": 40, "reward_mean": -0.25, "loss_qvalue": 0.625, "eval_nn_dist_mean": None},
    {"iteration": 3, "frames": 60, "reward_mean": -0.1, "loss_qvalue": 0.1 + 0.2, "eval_nn_dist_mean": 0.33},
]
CONFIG = {
    "task": {"name": "flocking", "n_agents": 8},
    "model": {"hidden": [64, 64], "activation": "relu"},
    "seed": 3,
    "resume": None,
}


def _png(path: Path) -> Path:
    import imageio.v3 as iio

    image = np.zeros((16, 24, 3), np.uint8)
    image[4:8, 4:12] = 255
    iio.imwrite(path, image)
    return path


def _expected(key: str) -> dict[int, float]:
    return {row["iteration"]: row[key] for row in ROWS if row[key] is not None}


# -- the table and the early error ----------------------------------------------------------------------------
def test_every_schema_logger_has_a_backend():
    assert set(LOGGER_NAMES) <= set(BACKENDS)
    assert set(BACKENDS) == {"csv", "tensorboard", "wandb", "mlflow"}


@pytest.mark.parametrize("name", ["wandb", "mlflow"])
def test_missing_backend_is_one_line_naming_the_extra(monkeypatch, name):
    real = sinks_module.importlib.util.find_spec
    monkeypatch.setattr(
        sinks_module.importlib.util, "find_spec", lambda module, *a: None if module == name else real(module, *a)
    )
    with pytest.raises(LoggerUnavailable) as err:
        check_loggers(["csv", name])
    message = str(err.value)
    assert "\n" not in message
    assert f"pip install 'scarlib[{name}]'" in message and f"logger={name}" in message
    with pytest.raises(LoggerUnavailable):  # make_sinks checks before it creates anything
        make_sinks(["csv", name], Path("/nonexistent-run-dir"), COLUMNS)


def test_unknown_logger_names_the_allowed_values():
    with pytest.raises(ValueError, match=r"logger='foo' is not valid; allowed values: \['csv', 'tensorboard', "):
        check_loggers(["csv", "foo"])


def test_flatten_config():
    assert flatten_config(CONFIG) == {
        "task.name": "flocking",
        "task.n_agents": 8,
        "model.hidden": "[64, 64]",
        "model.activation": "relu",
        "seed": 3,
        "resume": "null",
    }


def test_csv_unchanged_by_hparams_and_media(tmp_path):
    sinks = make_sinks(["csv"], tmp_path, COLUMNS, config=CONFIG)
    for row in ROWS:
        sinks[0].log(row, step=row["iteration"])
    assert not sinks[0].wants_media
    sinks[0].log_image("eval/last_frame", _png(tmp_path / "x.png"), 3)  # a no-op
    sinks[0].close()
    assert (tmp_path / "metrics.csv").read_text() == (
        "iteration,frames,reward_mean,loss_qvalue,eval_nn_dist_mean\n"
        "1,20,-0.5,1.25,\n2,40,-0.25,0.625,\n3,60,-0.1,0.30000000000000004,0.33\n"
    )
    assert log_recording(sinks, tmp_path / "none.mcap", 3) == []  # nothing takes media: nothing rendered


class _Taker(MetricSink):
    """A sink that records the media it is given."""

    def __init__(self, images: bool, videos: bool) -> None:
        self.wants_media, self.wants_video, self.calls = images, videos, []

    def log_image(self, name, png_path, step):
        self.calls.append(("image", name, Path(png_path).name, step))

    def log_video(self, name, gif_path, step):
        self.calls.append(("video", name, Path(gif_path).name, step))


def test_log_recording_renders_what_the_sinks_take(tmp_path):
    from scarlib.logging.mcap_recorder import McapRecorder

    path = tmp_path / "run" / "recordings" / "eval_iter000003.mcap"
    path.parent.mkdir(parents=True)
    recorder = McapRecorder(path, metadata={"seed": "0"}, delta=0.2)
    rng = np.random.default_rng(0)
    for step in range(4):
        recorder.add_step(step, rng.random((2, 6, 2), dtype=np.float32), metrics={"reward_mean": -1.0})
    recorder.close()
    images_only, both = _Taker(images=True, videos=False), _Taker(images=True, videos=True)
    written = log_recording([images_only, both, _Taker(False, False)], path, step=3)
    assert [p.relative_to(tmp_path).as_posix() for p in written] == [
        "run/media/eval_iter000003.png",
        "run/media/eval_iter000003.gif",
    ]
    assert all(p.stat().st_size > 0 for p in written)
    assert images_only.calls == [("image", "eval/last_frame", "eval_iter000003.png", 3)]
    assert both.calls == [
        ("image", "eval/last_frame", "eval_iter000003.png", 3),
        ("video", "eval/episode", "eval_iter000003.gif", 3),
    ]


# -- wandb, offline -------------------------------------------------------------------------------------------
def _wandb_records(path: Path):
    """The records of a ``.wandb`` transaction log (W&B's LevelDB-style log: 7-byte header, 32 KiB blocks,
    chunks of ``crc32 u32 | length u16 | type u8 | data``; types full=1, first=2, middle=3, last=4)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, buf = 7, 32768, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # block trailer
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        buf += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = pb.Record()
            record.ParseFromString(buf)
            buf = b""
            yield record


def _wandb_contents(run_dir: Path) -> tuple[list[dict], dict, dict]:
    """(history rows, summary, config) of the offline run(s) under ``run_dir/wandb``."""
    history, summary, config = [], {}, {}
    for log in sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb")):
        for record in _wandb_records(log):
            kind = record.WhichOneof("record_type")
            if kind == "history":
                history.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in record.history.item})
            elif kind == "summary":
                summary.update(
                    {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in record.summary.update}
                )
            elif kind == "config":
                config.update({i.key: json.loads(i.value_json) for i in record.config.update})
    return history, summary, config


@pytest.mark.slow  # wandb's service process takes several seconds to start
def test_wandb_offline_run_holds_the_logged_values(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb-home"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "wandb-cache"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (sink,) = make_sinks(["wandb"], run_dir, COLUMNS, config=CONFIG)
    for row in ROWS:
        sink.log(row, step=row["iteration"])
    sink.log_image("eval/last_frame", _png(tmp_path / "frame.png"), 3)
    sink.close()

    run_id = json.loads((run_dir / "loggers.json").read_text())["wandb"]
    logs = list(run_dir.glob(f"wandb/offline-run-*-{run_id}/run-{run_id}.wandb"))
    assert len(logs) == 1  # inside the run directory, offline
    history, summary, config = _wandb_contents(run_dir)
    for key in ("reward_mean", "loss_qvalue", "frames", "eval_nn_dist_mean"):
        got = {row["step"]: row[key] for row in history if key in row}
        assert got == _expected(key), key
    assert not any("iteration" in row for row in history)
    assert summary["reward_mean"] == ROWS[-1]["reward_mean"] and summary["loss_qvalue"] == ROWS[-1]["loss_qvalue"]
    assert summary["eval/last_frame/_type"] == "image-file" and summary["eval/step"] == 3
    assert (logs[0].parent / "files" / summary["eval/last_frame/path"]).is_file()
    assert config["task"] == CONFIG["task"] and config["model"] == CONFIG["model"] and config["seed"] == 3

    # A resumed run continues the same W&B run.
    (resumed,) = make_sinks(["wandb"], run_dir, COLUMNS, resume_after=3, config=CONFIG)
    resumed.log({"iteration": 4, "frames": 80, "reward_mean": 0.5, "loss_qvalue": 0.1}, step=4)
    resumed.close()
    assert resumed.run_id == run_id
    history, _, _ = _wandb_contents(run_dir)
    assert {row["step"]: row["reward_mean"] for row in history if "reward_mean" in row}[4] == 0.5


# -- mlflow, a local file store -------------------------------------------------------------------------------
@pytest.mark.slow  # importing mlflow takes several seconds on 2 shared cores
def test_mlflow_local_store_holds_the_logged_values(tmp_path, monkeypatch):
    for var in ("MLFLOW_TRACKING_URI", "MLFLOW_EXPERIMENT_NAME", "MLFLOW_RUN_ID"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    import mlflow

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (sink,) = make_sinks(["mlflow"], run_dir, COLUMNS, config=CONFIG)
    assert sink.tracking_uri == (run_dir / "mlruns").resolve().as_uri()
    for row in ROWS:
        sink.log(row, step=row["iteration"])
    sink.log_image("eval/last_frame", _png(tmp_path / "frame.png"), 3)
    sink.close()
    assert mlflow.active_run() is None

    client = mlflow.MlflowClient(tracking_uri=sink.tracking_uri)
    run = client.get_run(sink.run_id)
    assert run.info.run_name == "run" and run.info.status == "FINISHED"
    assert client.get_experiment(run.info.experiment_id).name == "scarlib"
    for key in ("reward_mean", "loss_qvalue", "frames", "eval_nn_dist_mean"):
        got = {m.step: m.value for m in client.get_metric_history(sink.run_id, key)}
        assert got == _expected(key), key
    assert "iteration" not in run.data.metrics
    assert run.data.params == {k: str(v) for k, v in flatten_config(CONFIG).items()}
    assert [a.path for a in client.list_artifacts(sink.run_id, "images/eval/last_frame")] == [
        "images/eval/last_frame/frame.png"
    ]

    # A resumed run continues the same MLflow run (parameters are not re-logged: MLflow refuses changes).
    (resumed,) = make_sinks(
        ["mlflow"], run_dir, COLUMNS, resume_after=3, config={**CONFIG, "trainer": {"iterations": 5}}
    )
    resumed.log({"iteration": 4, "frames": 80, "reward_mean": 0.5, "loss_qvalue": 0.1}, step=4)
    resumed.close()
    assert resumed.run_id == sink.run_id
    assert {m.step: m.value for m in client.get_metric_history(sink.run_id, "reward_mean")} == {
        **_expected("reward_mean"),
        4: 0.5,
    }
