"""The training runtime: outputs, determinism, crash-safe resume, checkpoints, validation before work."""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _cli import BIN, TINY, assert_clean_error, default_signals, run_cli

from scarlib.config.build import compose_config
from scarlib.runs.checkpoint import CheckpointError, load_checkpoint
from scarlib.train.trainer import Trainer


def _train(tmp: Path, overrides: list[str]) -> dict:
    cfg = compose_config(overrides)
    return Trainer(cfg, tmp, command="test").run()


def test_run_directory_contents(tmp_path, tiny_overrides):
    summary = _train(tmp_path, tiny_overrides)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert int(rows[-1]["frames"]) == 3 * 20 and int(rows[-1]["agent_steps"]) == 3 * 20 * 8
    # reward is the sum of its components, logged separately
    for r in rows:
        assert float(r["reward_mean"]) == pytest.approx(
            float(r["cohesion_mean"]) + float(r["collision_mean"]), abs=1e-5
        )
    assert rows[-1]["eval_nn_dist_mean"] != ""  # the tiny preset still evaluates once
    assert (tmp_path / "checkpoints" / "last.pt").is_file()
    timings = list(csv.DictReader((tmp_path / "timings.csv").open()))
    assert len(timings) == 3 and all(float(t["agent_steps_per_s"]) > 0 for t in timings)
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data == json.loads(json.dumps(summary))
    assert set(data["versions"]) == {"python", "torch", "torchrl", "tensordict", "hydra", "scarlib"}
    assert data["frames"] == 60 and data["seed"] == 0 and data["command"] == "test"
    assert list((tmp_path / "recordings").glob("*.mcap")), "evaluation episodes are recorded"


def test_same_seed_same_metrics_different_seed_differs(tmp_path, tiny_overrides):
    _train(tmp_path / "a", tiny_overrides)
    _train(tmp_path / "b", tiny_overrides)
    _train(tmp_path / "c", [*tiny_overrides, "seed=1"])
    a = (tmp_path / "a" / "metrics.csv").read_bytes()
    assert a == (tmp_path / "b" / "metrics.csv").read_bytes()
    assert a != (tmp_path / "c" / "metrics.csv").read_bytes()


def test_checkpoint_round_trip_restores_everything(tmp_path, tiny_overrides):
    _train(tmp_path, tiny_overrides)
    state = load_checkpoint(tmp_path)
    assert state["iteration"] == 3 and state["frames"] == 60
    assert {"algorithm", "env", "rng", "carrier", "config"} <= set(state)
    assert state["config"]["trainer"]["iterations"] == 3


@pytest.mark.slow
def test_corrupt_or_missing_checkpoint_is_a_clear_error(tmp_path, tiny_overrides):
    with pytest.raises(CheckpointError, match="no checkpoint found"):
        load_checkpoint(tmp_path / "nothing")
    _train(tmp_path, tiny_overrides)
    last = tmp_path / "checkpoints" / "last.pt"
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(tmp_path)
    result = run_cli("scarlib-train", f"resume={tmp_path}", cwd=tmp_path)
    assert_clean_error(result, 2, "error: ", "corrupt or truncated")
    assert last.read_bytes() == data[: len(data) // 2], "a corrupt checkpoint is never overwritten"


# The kill tests signal a run as soon as its iteration-4 checkpoint exists (polled every 20 ms). The run must not
# have passed its last stop point when the signal lands: 16 more iterations (~1 s on an idle core, longer on a busy
# one) leave the test's wake-up far more margin than 4 (~0.2 s) did when another test loads the machine.
KILL_AT = 4
KILL_ARGS = [*TINY, "trainer.iterations=20", "trainer.checkpoint_every=2", "trainer.eval_every=3"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """A ``scarlib-train`` run of ``KILL_ARGS`` into ``hydra.run.dir``, made once per module and only read (its tests
    share the xdist group "uninterrupted", so that ``--dist loadgroup`` makes it on one worker only)."""
    ref = tmp_path_factory.mktemp("uninterrupted") / "ref"
    result = run_cli("scarlib-train", *KILL_ARGS, f"hydra.run.dir={ref}", cwd=ref.parent)
    assert result.returncode == 0, result.stderr
    return ref


@pytest.mark.slow
@pytest.mark.xdist_group("uninterrupted")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_kill_and_resume_matches_uninterrupted_run(tmp_path, uninterrupted, sig):
    killed = tmp_path / "killed"
    with (tmp_path / "stderr.txt").open("w") as stderr:
        proc = subprocess.Popen(
            [str(BIN / "scarlib-train"), *KILL_ARGS, f"hydra.run.dir={killed}"],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
            preexec_fn=default_signals,
        )
        checkpoint, deadline = killed / "checkpoints" / f"iter_{KILL_AT:06d}.pt", time.time() + 120
        while not checkpoint.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        if not checkpoint.exists():
            proc.kill()
            proc.wait()
            err = (tmp_path / "stderr.txt").read_text()
            pytest.fail(f"the run wrote no {checkpoint.name} (exit status {proc.returncode}): {err[-3000:]}")
        proc.send_signal(sig)
        proc.wait()
    err = (tmp_path / "stderr.txt").read_text()
    assert not (killed / "summary.json").exists(), "the run was stopped before it finished"
    resumed = run_cli("scarlib-train", f"resume={killed}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert (killed / "metrics.csv").read_bytes() == (uninterrupted / "metrics.csv").read_bytes()
    final = json.loads((killed / "summary.json").read_text())["final"]
    assert final == json.loads((uninterrupted / "summary.json").read_text())["final"]
    if sig == signal.SIGKILL:
        assert proc.returncode == -sig, (proc.returncode, err[-3000:])
    else:  # Ctrl-C, and SIGTERM under the entry point's signal policy: 128 + signal, one line saying how to continue
        assert proc.returncode == 128 + sig and "Traceback" not in err, (proc.returncode, err[-3000:])
        last = err.strip().splitlines()[-1]
        said = "interrupted" if sig == signal.SIGINT else "terminated by SIGTERM"
        assert last.startswith(f"error: {said} after iteration ") and f"resume={killed}" in last, last


@pytest.mark.slow
def test_cli_help_cfg_and_typo(tmp_path):
    help_ = run_cli("scarlib-train", "--help", cwd=tmp_path)
    groups = {line.split(":")[0]: line.split(":")[1] for line in help_.stdout.splitlines() if ": " in line}
    assert help_.returncode == 0 and "leader" in groups["task"] and "ppo" in groups["algorithm"]
    job = run_cli("scarlib-train", "--cfg", "job", cwd=tmp_path)
    assert job.returncode == 0 and "n_agents: 50" in job.stdout
    assert not (tmp_path / "outputs").exists(), "--help and --cfg write nothing"
    typo = run_cli("scarlib-train", "algorithm.lrr=1", cwd=tmp_path)
    assert_clean_error(typo, 1, "Could not override 'algorithm.lrr'")
    assert not (tmp_path / "outputs").exists(), "a typo is refused before Hydra creates the run directory"


@pytest.mark.parametrize(
    "entry, args",
    [
        ("train", ["--help"]),
        ("train", ["--cfg", "job"]),
        ("train", ["algorithm.lrr=1"]),  # a typo: refused by Hydra
        ("evaluate", ["--help"]),
        ("bench", ["--help"]),
    ],
)
def test_help_and_a_refused_option_do_not_import_torch(tmp_path, entry, args):
    """What needs no training answers without importing torch or torchrl (~6 s of every start): the entry point
    runs in a fresh interpreter, which reports at exit which of them it imported."""
    program = (
        "import atexit, sys\n"
        "atexit.register(lambda: print('IMPORTED', sorted(m for m in ('torch', 'torchrl') if m in sys.modules)))\n"
        f"sys.argv = ['scarlib', *{args!r}]\n"
        f"import scarlib.cli\nscarlib.cli.{entry}()\n"
    )
    proc = subprocess.run([sys.executable, "-c", program], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert "IMPORTED []" in proc.stdout.splitlines(), (proc.stdout[-1000:], proc.stderr[-2000:])


@pytest.mark.parametrize(
    "override, message",
    [
        ("task.n_agents=5", "task.n_agents must be > k=5"),
        ("task.n_agents=0", "task.n_agents=0 is not valid; allowed range: [1, inf)"),
        ("task.delta=0", "task.delta=0.0 is not valid; allowed range: (0, inf)"),
        ("task.delta=inf", "task.delta=inf is not valid; allowed range: (0, inf)"),
        ("task.step_size=-0.1", "task.step_size=-0.1 is not valid; allowed range: (0, inf)"),
        ("task.episode_length=0", "task.episode_length=0 is not valid; allowed range: [1, inf)"),
        ("algorithm.gamma=1.5", "algorithm.gamma=1.5 is not valid; allowed range: [0, 1]"),
        ("algorithm.gamma=10", "algorithm.gamma=10.0 is not valid; allowed range: [0, 1]"),
        ("algorithm=ppo algorithm.gamma=-0.1", "algorithm.gamma=-0.1 is not valid; allowed range: [0, 1]"),
        ("algorithm.lr=nan", "algorithm.lr=nan is not valid; allowed range: (0, inf)"),
        ("model.hidden=[0]", "model.hidden=[0] is not valid; allowed range: [1, inf)"),
        ("model.hidden=[64,-1]", "model.hidden=[64, -1] is not valid; allowed range: [1, inf)"),
        ("trainer.eval_steps=-1", "trainer.eval_steps=-1 is not valid; allowed range: [1, inf)"),
        ("threads=-1", "threads=-1 is not valid; allowed range: [0, inf)"),
        (f"seed={2**70}", f"seed={2**70} is not valid; allowed range: [0, {2**63 - 1}]"),
        (
            "logger=[csv,foo]",
            "logger=['csv', 'foo'] is not valid; allowed values: ['csv', 'tensorboard', 'wandb', 'mlflow']",
        ),
        ("algorithm=ppo algorithm.critic=global", "algorithm.critic='global' is not valid; allowed values"),
        ("algorithm.eps_init=1.5", "algorithm.eps_init=1.5 is not valid; allowed range: [0, 1]"),
        ("mode=dtde algorithm=vdn", "does not support mode=dtde"),
        ("model.input_size=7", "model.input_size=7 does not match the observation size 10"),
        ("observation=leader", "needs sensor"),
        ("algorithm.optimizer=adamw", "algorithm.optimizer='adamw' is not valid; allowed values"),
        ("model.activation=foo", "model.activation='foo' is not valid; allowed values"),
        ("algorithm.clip_mode=clamp", "algorithm.clip_mode='clamp' is not valid; allowed values: ['value', 'norm']"),
    ],
)
def test_validation_before_any_work(tmp_path, tiny_overrides, override, message):
    cfg = compose_config([*tiny_overrides, *override.split()])
    with pytest.raises(ValueError, match=re.escape(message)):
        Trainer(cfg, tmp_path / "run")


@pytest.mark.slow
def test_cli_validation_error_leaves_no_run_directory(tmp_path):
    result = run_cli("scarlib-train", "experiment=tiny", "task.delta=-1", cwd=tmp_path)
    assert_clean_error(result, 2, "error: task.delta=-1.0 is not valid")
    assert not list(tmp_path.rglob(".hydra")), "a run that fails validation leaves no directory"


def test_numeric_guard_stops_with_message(tmp_path, tiny_overrides, monkeypatch):
    from scarlib.algorithms.dqn import DQN
    from scarlib.train.trainer import NumericError

    calls = {"n": 0}
    original = DQN.update

    def poisoned(self):
        calls["n"] += 1
        out = original(self)
        return {**out, "loss_qvalue": float("nan")} if calls["n"] == 2 else out

    monkeypatch.setattr(DQN, "update", poisoned)
    cfg = compose_config([*tiny_overrides, "trainer.checkpoint_every=1"])
    with pytest.raises(NumericError, match="loss_qvalue=nan at iteration 2"):
        Trainer(cfg, tmp_path).run()
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    assert state["iteration"] == 1, "the last good checkpoint is kept"


@pytest.mark.slow
def test_console_scripts_exist():
    for name in ("scarlib-train", "scarlib-eval", "scarlib-report", "scarlib-bench"):
        assert (BIN / name).exists(), name
    no_run_dir = run_cli("scarlib-eval", cwd=Path(sys.prefix))
    assert_clean_error(no_run_dir, 2, "run_dir")


@pytest.mark.slow
@pytest.mark.xdist_group("uninterrupted")  # the uninterrupted run is its first run (on the kill tests' worker)
def test_recorded_command_regenerates_identical_metrics(tmp_path, uninterrupted):
    """The command a run's summary.json records (a ``scarlib-train`` run given ``hydra.run.dir``: the kill tests'
    uninterrupted run, which this test only reads) trains the same run again, into Hydra's default directory."""
    import shlex

    command = json.loads((uninterrupted / "summary.json").read_text())["command"]
    assert command.startswith("scarlib-train ") and "hydra.run.dir" not in command
    script, *args = shlex.split(command)
    again = run_cli(script, *args, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    [metrics] = list((tmp_path / "outputs").rglob("metrics.csv"))
    assert metrics.read_bytes() == (uninterrupted / "metrics.csv").read_bytes()
    assert (metrics.parent / ".hydra" / "config.yaml").is_file()


def test_training_eval_recording_matches_the_env(tmp_path, tiny_overrides):
    from mcap.reader import make_reader

    from scarlib.config.build import build_env
    from scarlib.evaluate.rollout import rollout
    from scarlib.logging import read_recording
    from scarlib.logging.mcap_reader import message_class

    cfg = compose_config(tiny_overrides)
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    [path] = list((tmp_path / "recordings").glob("eval_iter*.mcap"))
    steps = cfg.task.episode_length
    with path.open("rb") as f:
        reader = make_reader(f)
        counts: dict[str, int] = {}
        schemas = {}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if channel.topic == "/swarm":
                scene = message_class(schema.name, schema.data).FromString(message.data)
                assert len(scene.entities) == cfg.trainer.eval_envs  # one entity per env
    assert counts == {"/swarm/points": steps + 1, "/swarm": steps + 1, "/metrics": steps + 1}  # one per step
    assert schemas == {
        "/swarm/points": "foxglove.PointCloud",
        "/swarm": "foxglove.SceneUpdate",
        "/metrics": "scarlib.Metrics",
    }
    rec = read_recording(path)
    # An independent replay: same eval layout, same trained policy, positions must match step by step.
    env = build_env(cfg.task, cfg.observation, cfg.trainer.eval_envs, seed=cfg.trainer.eval_seed)
    positions = []

    class Collect:
        def add_step(self, step, pos, leader_mask=None, metrics=None):
            positions.append(pos.clone())

    rollout(trainer.algorithm.policy_for(cfg.task.n_agents), env, steps, recorder=Collect())
    assert rec.positions.shape == (steps + 1, cfg.trainer.eval_envs, cfg.task.n_agents, 2)
    assert torch.allclose(torch.as_tensor(rec.positions), torch.stack(positions).float(), atol=1e-6)
    assert rec.metadata["seed"] == "0" and "n_agents: 8" in rec.metadata["config"]


def test_bench_train_times_every_iteration_but_the_first():
    """agent-steps/s is the frames of the timed iterations (all but the first) times N over their seconds."""
    from scarlib.commands.bench import bench_train

    frames, n_agents, iterations = 20, 10, 3
    tiny = ["experiment=tiny", "threads=1"]
    dqn = [*tiny, "algorithm.updates_per_iteration=3"]
    result = bench_train("dqn", n_agents=n_agents, num_envs=2, iterations=iterations, extra=dqn)
    timed = (iterations - 1) * frames * n_agents
    assert result["agent_steps_per_s"] * (result["collect_s"] + result["train_s"]) == pytest.approx(timed)
    assert result["collect_agent_steps_per_s"] * result["collect_s"] == pytest.approx(timed)
    assert result["optimizer_steps_per_iteration"] == 3
    # PPO: epochs x (frames_per_batch / minibatch_size) = 2 x (20 / 10) optimizer steps an iteration
    ppo = [*tiny, "algorithm.epochs=2", "algorithm.minibatch_size=10"]
    result = bench_train("ppo", n_agents=n_agents, num_envs=2, iterations=iterations, extra=ppo)
    assert result["optimizer_steps_per_iteration"] == 4


def test_trainer_callbacks_run_in_order_and_keep_their_state(tmp_path, tiny_overrides):
    from scarlib.train.callbacks import TrainerCallback

    class Recorder(TrainerCallback):
        columns = ("seen",)

        def __init__(self):
            self.calls: list[str] = []
            self.count = 0

        def on_update_start(self, trainer):
            self.calls.append("update_start")

        def on_update_end(self, trainer):
            self.calls.append("update_end")

        def on_iteration_end(self, trainer, row):
            self.count += 1
            row["seen"] = self.count
            self.calls.append("iteration_end")

        def on_evaluation(self, trainer, metrics):
            self.calls.append("evaluation")

        def on_iteration_logged(self, trainer, row, timing):
            assert set(timing) == {"iteration", "wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s"}
            self.calls.append("logged")

        def state_dict(self):
            return {"count": self.count}

        def load_state_dict(self, state):
            self.count = state["count"]

    cb = Recorder()
    trainer = Trainer(compose_config(tiny_overrides), tmp_path, callbacks=[cb])
    for phase in ("process", "update", "end_iteration"):  # the hooks bracket the whole training phase
        method = getattr(trainer.algorithm, phase)
        setattr(trainer.algorithm, phase, lambda *a, _m=method, _p=phase: (cb.calls.append(_p), _m(*a))[1])
    trainer.run()
    per_iteration = ["update_start", "process", "update", "end_iteration", "update_end", "iteration_end"]
    assert cb.calls == [*per_iteration, "logged"] * 2 + [*per_iteration, "evaluation", "logged"]
    assert [r["seen"] for r in csv.DictReader((tmp_path / "metrics.csv").open())] == ["1", "2", "3"]
    assert load_checkpoint(tmp_path)["callbacks"] == {"Recorder": {"count": 3}}
    with pytest.raises(CheckpointError, match=r"holds state of callbacks \['Recorder'\] that this run lacks"):
        Trainer.from_checkpoint(tmp_path, {"trainer.iterations": 4}).run()
