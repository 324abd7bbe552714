"""trainer.collector_workers: collection in TorchRL's MultiSyncCollector worker processes."""

from __future__ import annotations

import csv
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from _cli import TINY, run_cli, tiny_config

from scarlib.config.build import validate_config
from scarlib.train.trainer import Trainer

WORKERS = [
    "trainer.collector_workers=2",
    "trainer.num_envs=4",
    "trainer.frames_per_batch=40",
    "trainer.iterations=3",
    "trainer.record_eval=false",
]


def _metrics(run) -> list[dict[str, str]]:
    return list(csv.DictReader((run / "metrics.csv").open()))


def test_num_envs_must_split_evenly_across_workers():
    with pytest.raises(ValueError, match=r"trainer.num_envs=3 must be a multiple of trainer.collector_workers=2"):
        validate_config(tiny_config("trainer.collector_workers=2", "trainer.num_envs=3", "trainer.frames_per_batch=30"))


@pytest.fixture(scope="module")
def two_worker_run(tmp_path_factory) -> Path:
    """A run collected by two worker processes (multiprocessing), shared by the tests that compare with it."""
    run = tmp_path_factory.mktemp("two_workers") / "run"
    Trainer(tiny_config(*WORKERS), run, command="test").run()
    return run


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # with test_launchers.py: see there
def test_two_workers_train_reproducibly(tmp_path, two_worker_run):
    """Each iteration gets frames_per_batch frames from both workers; the same config gives the same metrics,
    and the data differs from one worker's (the workers step their own, differently seeded envs)."""
    runs = {"a": _metrics(two_worker_run)}
    for name, extra in (("b", WORKERS), ("one", [*WORKERS, "trainer.collector_workers=1"])):
        Trainer(tiny_config(*extra), tmp_path / name, command="test").run()
        runs[name] = _metrics(tmp_path / name)
    assert [int(r["frames"]) for r in runs["a"]] == [40, 80, 120]
    assert runs["a"] == runs["b"]
    assert [r["reward_mean"] for r in runs["a"]] != [r["reward_mean"] for r in runs["one"]]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray not installed")
@pytest.mark.parametrize(
    ("address", "message"),
    [("127.0.0.1:1", "no Ray cluster answers there"), ("nowhere", r"allowed values: null, auto, HOST:PORT")],
)
def test_an_unreachable_ray_address_fails_before_any_work(tmp_path, address, message):
    cfg = tiny_config("trainer.collector_backend=ray", f"trainer.ray_address={address}")
    with pytest.raises(ValueError, match=rf"trainer.ray_address=.*{message}"):
        Trainer(cfg, tmp_path / "run", command="test")
    assert not (tmp_path / "run").exists()


def test_a_ray_address_without_the_ray_backend_is_refused():
    with pytest.raises(ValueError, match=r"trainer.ray_address=HEAD:6379 is used only with trainer.collector_backend"):
        validate_config(tiny_config("trainer.ray_address=HEAD:6379"))


def test_an_unknown_backend_names_the_allowed_values():
    with pytest.raises(ValueError, match=r"trainer.collector_backend.*multiprocessing.*ray"):
        validate_config(tiny_config("trainer.collector_backend=threads"))


@pytest.fixture
def local_ray_cluster(monkeypatch):
    """A Ray head on 127.0.0.1 only (:class:`LoopbackRayCluster`: its own token, a short temp dir, stopped with its
    process group); yields its address, with the cluster's environment set for the commands the test runs."""
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray not installed (pip install 'scarlib[distributed]')")
    from scarlib.train.loopback_ray import LoopbackRayCluster

    tmp = Path(tempfile.mkdtemp(prefix="sr"))  # short: Ray's unix socket paths must stay under ~107 characters
    cluster = LoopbackRayCluster(tmp, num_cpus=2)
    for key, value in cluster.env.items():
        monkeypatch.setenv(key, value)
    try:
        cluster.start()
        yield cluster.address
    finally:
        cluster.stop()
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # with test_launchers.py: see there
def test_ray_actors_repeat_the_multiprocessing_run(tmp_path, local_ray_cluster, two_worker_run):
    """Two Ray actors on a local cluster collect what two worker processes collect: the same metrics, byte for
    byte (same per-worker seeds, weights sent to the actors after every update, batches in worker order). The Ray
    run is a ``scarlib-train`` process (Ray reads its token when it is imported), the cluster outlives it."""
    ray = [*WORKERS, "trainer.collector_backend=ray", f"trainer.ray_address={local_ray_cluster}"]
    result = run_cli("scarlib-train", *TINY, *ray, f"hydra.run.dir={tmp_path / 'ray'}", timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "ray" / "metrics.csv").read_bytes() == (two_worker_run / "metrics.csv").read_bytes()
    assert [int(r["frames"]) for r in _metrics(tmp_path / "ray")] == [40, 80, 120]
    # the actors are released: the cluster's CPUs free again (its status report lags by a few seconds)
    deadline, status = time.monotonic() + 90, ""
    while "0.0/2.0 CPU" not in status and time.monotonic() < deadline:
        time.sleep(2)
        status = subprocess.run(
            [str(Path(sys.executable).with_name("ray")), "status", f"--address={local_ray_cluster}"],
            capture_output=True,
            text=True,
            timeout=120,
        ).stdout
    assert "0.0/2.0 CPU" in status, status[-2000:]


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_the_runs_own_ray_listens_on_loopback_only(tmp_path):
    """collector_backend=ray with no address: the run's own cluster (127.0.0.1, token auth on) listens on loopback
    only, and it is gone when the run ends."""
    import os

    import psutil

    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray not installed (pip install 'scarlib[distributed]')")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    ray = ["trainer.collector_backend=ray", "trainer.num_envs=4", "trainer.frames_per_batch=40"]
    args = [*TINY, *ray, "trainer.iterations=40", "trainer.record_eval=false", f"hydra.run.dir={tmp_path}/r"]
    cmd = [str(Path(sys.executable).with_name("scarlib-train")), *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: set[tuple[str, str]] = set()
    try:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            ours = {p.pid for p in psutil.Process(proc.pid).children(recursive=True)} | {proc.pid}
            for c in psutil.net_connections("inet"):
                if c.status == psutil.CONN_LISTEN and c.pid in ours:
                    seen.add((c.laddr.ip, psutil.Process(c.pid).name()))
            time.sleep(0.5)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert seen, "no Ray service was seen listening"
    outside = {(ip, name) for ip, name in seen if ip not in ("127.0.0.1", "::ffff:127.0.0.1", "::1")}
    # known and not scarlib's to bind: TorchRL's weight sync serves a torch.distributed TCPStore from the trainer's
    # own process on every interface; every Ray service (GCS, raylet, agents, actors) is on loopback
    assert {name for _, name in outside} <= {"scarlib-train"}, outside
    time.sleep(2)
    left = [p.pid for p in psutil.process_iter(["cmdline"]) if "scarlib-ray-" in " ".join(p.info["cmdline"] or [])]
    assert left == [], left


def test_a_prepared_loopback_ray_leaves_nothing_behind_when_no_run_starts(tmp_path):
    """scarlib-train prepares the run's Ray before validation; a command refused after that removes the directory
    (and its token) it made."""
    code = (
        "import os; from scarlib.train.loopback_ray import LOOPBACK_DIR_ENV, prepare_loopback_ray; "
        "assert prepare_loopback_ray(); d = os.environ[LOOPBACK_DIR_ENV]; "
        "assert os.path.isfile(os.environ['RAY_AUTH_TOKEN_PATH']); print(d)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    made = Path(out.stdout.strip())
    assert made.name.startswith("scarlib-ray-") and not made.exists()


@pytest.mark.parametrize(
    ("workers", "backend", "in_process"),
    [(1, "multiprocessing", True), (2, "multiprocessing", False), (1, "ray", False)],
)
def test_a_signal_may_end_the_run_at_once_only_when_no_worker_or_ray_holds_the_collection(workers, backend, in_process):
    """The CLI's at-once exit and the collector choice read one predicate; a Ray collection with one worker still
    has a Ray runtime to stop, so it must unwind."""
    from torchrl.collectors import Collector, MultiSyncCollector

    from scarlib.config.build import build_algorithm, build_env
    from scarlib.train.collection import build_collector, collects_in_process

    cfg = tiny_config(f"trainer.collector_workers={workers}", f"trainer.collector_backend={backend}")
    assert collects_in_process(cfg.trainer) is in_process
    if backend == "ray":
        return  # building it would start Ray (its own tests above)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0)
    collector = build_collector(cfg, env, build_algorithm(cfg, env).collection_policy, 1)
    try:
        assert isinstance(collector, Collector if in_process else MultiSyncCollector)
    finally:
        collector.shutdown()
