"""Never lose a user's data: run directories, locks, resumes, full disks, corrupt checkpoints, numeric failures.

Each test reproduces one way the platform used to destroy or misreport data, and asserts what is on disk
before and after (byte for byte where it matters).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _cli import TINY, assert_clean_error, run_cli, tiny_config

from scarlib.runs.checkpoint import (
    CheckpointError,
    StorageError,
    load_checkpoint,
    run_directory_of,
    save_checkpoint,
)
from scarlib.runs.rundir import RunDirectoryError, RunLock
from scarlib.train.trainer import NumericError, RunFinished, Trainer


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (``None`` for directories)."""
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = None if p.is_dir() else p.read_bytes()
    return out


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished tiny run (3 iterations, checkpoints at 2 and 3), made through the Python API."""
    run = tmp_path_factory.mktemp("finished") / "run1"
    cfg = tiny_config("trainer.checkpoint_every=2")
    Trainer(cfg, run, command="scarlib-train experiment=tiny").run()
    return run


def copy_run(run: Path, dest: Path) -> Path:
    subprocess.run(["cp", "-a", str(run), str(dest)], check=True)
    return dest


# -- a failed command removes only what it created --------------------------------------------------
@pytest.mark.slow
def test_config_error_keeps_a_users_directory_and_its_files(tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    (d / "notes.txt").write_text("x")
    r = run_cli("scarlib-train", "experiment=tiny", f"hydra.run.dir={d}", "task.n_agents=0", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip() == "error: task.n_agents=0 is not valid; allowed range: [1, inf)"
    assert snapshot(tmp_path) == {"D": None, "D/notes.txt": b"x"}
    # an error found only when the task is built (after Hydra made .hydra/ and the log): those go, D stays
    r = run_cli("scarlib-train", "experiment=tiny", f"hydra.run.dir={d}", "task.n_agents=5", cwd=tmp_path)
    assert_clean_error(r, 2, "error: task.n_agents must be > k=5")
    assert snapshot(tmp_path) == {"D": None, "D/notes.txt": b"x"}
    # a directory this invocation created (with its parents) is removed again
    r = run_cli(
        "scarlib-train", "experiment=tiny", f"hydra.run.dir={tmp_path / 'new' / 'run'}", "task.n_agents=5", cwd=tmp_path
    )
    assert_clean_error(r, 2, "error: task.n_agents must be > k=5")
    assert snapshot(tmp_path) == {"D": None, "D/notes.txt": b"x"}


@pytest.mark.slow
def test_config_error_with_the_current_directory_as_run_dir_keeps_it(tmp_path):
    (tmp_path / "thesis.tex").write_text("chapter 1")
    r = run_cli("scarlib-train", "experiment=tiny", "hydra.run.dir=.", "task.k=0", cwd=tmp_path)
    assert_clean_error(r, 2, "error: task.k=0 is not valid")
    assert snapshot(tmp_path) == {"thesis.tex": b"chapter 1"}


@pytest.mark.slow
def test_resume_writes_only_into_its_own_run(tmp_path, finished_run):
    outs = tmp_path / "outs"
    outs.mkdir()
    run1 = copy_run(finished_run, outs / "run1")
    (tmp_path / "notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    for run_dir in (".", "outs"):
        r = run_cli("scarlib-train", f"hydra.run.dir={run_dir}", f"resume={run1}", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert "is finished at iteration 3" in r.stderr and "trainer.iterations=M with M > 3" in r.stderr
        assert snapshot(tmp_path) == before, "a finished run's resume changes nothing, anywhere"


@pytest.mark.slow
def test_new_run_into_a_directory_holding_a_run_is_refused(tmp_path, finished_run):
    run1 = copy_run(finished_run, tmp_path / "run1")
    before = snapshot(tmp_path)
    r = run_cli("scarlib-train", "experiment=tiny", f"hydra.run.dir={run1}", cwd=tmp_path)
    assert_clean_error(r, 2, "already holds a run", f"resume={run1}")
    assert snapshot(tmp_path) == before


# -- resuming ----------------------------------------------------------------------------------------
def test_finished_run_changes_nothing_and_extends_with_more_iterations(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    before = snapshot(run)
    with pytest.raises(RunFinished, match=r"finished at iteration 3 .*trainer.iterations=M with M > 3"):
        Trainer.from_checkpoint(run).run()
    assert snapshot(run) == before
    with pytest.raises(ValueError, match=r"task.k cannot change when resuming"):
        Trainer.from_checkpoint(run, {"task.k": 3})
    with pytest.raises(ValueError, match=r"trainer.iterations=2 is below the checkpoint's iteration 3"):
        Trainer.from_checkpoint(run, {"trainer.iterations": 2})
    summary = Trainer.from_checkpoint(run, {"trainer.iterations": 5}).run()
    assert summary["iteration"] == 5 and summary["status"] == "finished"
    assert summary["command"].endswith("trainer.iterations=5")
    old = before["metrics.csv"].splitlines()
    new = (run / "metrics.csv").read_bytes().splitlines()
    assert new[: len(old)] == old and [int(r.split(b",")[0]) for r in new[1:]] == [1, 2, 3, 4, 5]


def test_resume_accepts_a_run_directory_or_its_checkpoints_only(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    assert run_directory_of(run) == run
    assert run_directory_of(run / "checkpoints") == run
    assert run_directory_of(run / "checkpoints" / "iter_000002.pt") == run
    loose = tmp_path / "x" / "y"
    loose.mkdir(parents=True)
    (loose / "model.pt").write_bytes((run / "checkpoints" / "last.pt").read_bytes())
    with pytest.raises(CheckpointError, match=r"model.pt is not a checkpoint inside a run directory"):
        run_directory_of(loose / "model.pt")
    with pytest.raises(CheckpointError, match=r"no checkpoint found in .*x"):
        run_directory_of(tmp_path / "x")


@pytest.mark.slow
def test_resume_of_a_loose_checkpoint_file_is_refused_and_writes_nothing(tmp_path, finished_run):
    loose = tmp_path / "x" / "y"
    loose.mkdir(parents=True)
    (loose / "model.pt").write_bytes((finished_run / "checkpoints" / "last.pt").read_bytes())
    before = snapshot(tmp_path)
    r = run_cli("scarlib-train", f"resume={loose / 'model.pt'}", cwd=tmp_path)
    assert_clean_error(r, 2, "is not a checkpoint inside a run directory")
    assert snapshot(tmp_path) == before


def test_corrupt_last_checkpoint_names_the_newest_intact_one(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    last = run / "checkpoints" / "last.pt"
    assert last.stat().st_ino == (run / "checkpoints" / "iter_000003.pt").stat().st_ino, "written once"
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])  # truncates iter_000003.pt too (same file)
    intact = run / "checkpoints" / "iter_000002.pt"
    with pytest.raises(
        CheckpointError,
        match=rf"corrupt or truncated.*newest intact checkpoint is {intact} "
        rf"\(iteration 2\): resume from it with resume={intact}",
    ):
        load_checkpoint(run)
    assert load_checkpoint(intact)["iteration"] == 2
    summary = Trainer.from_checkpoint(intact).run()  # resumes from iteration 2, rewrites iteration 3
    assert summary["iteration"] == 3 and load_checkpoint(run)["iteration"] == 3


def test_a_checkpoint_of_another_format_is_refused(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    state = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    state["format_version"] = 1
    (run / "checkpoints" / "last.pt").unlink()
    torch.save(state, run / "checkpoints" / "last.pt")
    with pytest.raises(
        CheckpointError,
        match=r"format version 1; this scarlib reads version 4 "
        r"\(use the scarlib version that wrote it\)$",
    ):
        load_checkpoint(run)


# -- one writer at a time ----------------------------------------------------------------------------
def test_a_second_writer_is_refused_naming_the_holder(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    before = snapshot(run)
    code = (
        "import time; from pathlib import Path; from scarlib.runs.rundir import RunLock; "
        f"RunLock(Path({str(run)!r}), 'scarlib-train resume=elsewhere').acquire(); print('held', flush=True); "
        "time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirectoryError, match=rf"in use by pid {holder.pid} .*scarlib-train resume=elsewhere"):
            Trainer.from_checkpoint(run, {"trainer.iterations": 5}).run()
    finally:
        holder.kill()
        holder.wait()
    after = snapshot(run)
    assert {k: v for k, v in after.items() if k != ".scarlib.lock"} == {
        k: v for k, v in before.items() if k != ".scarlib.lock"
    }


def test_a_killed_holder_does_not_leave_the_lock_stuck(tmp_path):
    code = (
        "import sys, time; from pathlib import Path; from scarlib.runs.rundir import RunLock; "
        f"RunLock(Path({str(tmp_path)!r}), 'holder').acquire(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(RunDirectoryError, match=rf"in use by pid {proc.pid}"):
        RunLock(tmp_path).acquire()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    RunLock(tmp_path).acquire().release()  # free again


def _lock_holder(run: Path, procs: list[subprocess.Popen], timeout: float = 240) -> subprocess.Popen | None:
    """The one of ``procs`` whose pid ``run``'s lock file names (it holds the lock: the holder writes its pid right
    after taking it), or ``None`` once one of them has exited or ``timeout`` has passed without one."""
    by_pid = {p.pid: p for p in procs}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and all(p.poll() is None for p in procs):
        try:
            holder = by_pid.get(json.loads((run / ".scarlib.lock").read_text())["pid"])
        except (OSError, ValueError, KeyError, TypeError):  # not written yet, or being rewritten
            holder = None
        if holder is not None:
            return holder
        time.sleep(0.01)
    return None


@pytest.mark.slow
def test_two_resumes_at_once_one_is_refused(tmp_path, finished_run):
    """Both start at once; whichever takes the lock first is paused (SIGSTOP) while it holds it, so the other
    reaches the lock while it is held however the two starts are scheduled (unpaused, a holder that finished its
    57 iterations before the other had even imported torchrl would let the other resume a finished run)."""
    run = copy_run(finished_run, tmp_path / "run")
    args = [str(Path(sys.executable).parent / "scarlib-train"), f"resume={run}", "trainer.iterations=60"]
    first = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    second = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    holder = _lock_holder(run, [first, second])
    order = [first, second] if holder is None else [second if holder is first else first, holder]
    errs = {}
    try:
        if holder is not None:
            holder.send_signal(signal.SIGSTOP)
        for p in order:
            if p is holder:
                holder.send_signal(signal.SIGCONT)  # the other one has exited: let the holder finish
            errs[p] = p.communicate(timeout=240)[1]
    finally:
        if holder is not None:
            holder.send_signal(signal.SIGCONT)  # never leave it stopped (no-op once it has exited)
    results = [(p.returncode, errs[p]) for p in (first, second)]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    refused = next(err for code, err in results if code == 2)
    assert "is in use by pid" in refused and "Traceback" not in refused
    for name in ("timings.csv", "metrics.csv"):
        rows = (run / name).read_text().splitlines()
        assert [int(line.split(",")[0]) for line in rows[1:]] == list(range(1, 61)), f"no garbage line in {name}"


# -- full disks --------------------------------------------------------------------------------------
def test_checkpoint_on_a_full_disk_names_the_path_and_removes_its_temp_file(tmp_path, monkeypatch):
    import shutil

    directory = tmp_path / "checkpoints"
    save_checkpoint({"iteration": 1, "config": {}}, directory, 1)
    before = snapshot(tmp_path)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=10))
    with pytest.raises(StorageError) as info:
        save_checkpoint({"iteration": 2, "config": {}}, directory, 2)
    assert info.value.errno == errno.ENOSPC
    assert str(info.value) == f"cannot write {directory / 'iter_000002.pt'}: No space left on device (ENOSPC)"
    assert snapshot(tmp_path) == before, "no temp file left, earlier checkpoint untouched"


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "M"
    mount.mkdir()
    if (
        os.geteuid() != 0
        or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", str(mount)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("needs root to mount a small tmpfs")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.slow
def test_disk_full_during_training_then_resume_changes_nothing(tmp_path, small_disk):
    run = small_disk / "run"
    r = run_cli(
        "scarlib-train",
        *TINY,
        "trainer.iterations=6",
        "trainer.checkpoint_every=1",
        "trainer.eval_every=0",
        f"hydra.run.dir={run}",
        cwd=tmp_path,
    )
    assert_clean_error(r, 3)
    [line] = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert "No space left on device (ENOSPC)" in line and str(run / "checkpoints") in line
    assert not list(run.rglob("*.tmp")), "temporary files are removed"
    kept = sorted(p.name for p in (run / "checkpoints").glob("iter_*.pt"))
    assert kept and load_checkpoint(run)["iteration"] == int(kept[-1][5:11])
    failure = json.loads((run / "failure.json").read_text())
    assert failure["type"] == "StorageError" and kept[-1] in failure["last_checkpoint"]
    before = snapshot(run)
    r = run_cli("scarlib-train", f"resume={run}", cwd=tmp_path)
    assert_clean_error(r, 3, "No space left on device", "nothing was changed")
    after = snapshot(run)
    for status_file in ("failure.json", ".scarlib.lock"):  # the resume's own status: why it stopped, who held it
        assert after.pop(status_file) and before.pop(status_file)
    assert after == before, "resume checks before it rewrites anything"


# -- numeric failures --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides, message",
    [
        (["algorithm=ppo", "algorithm.lr=1e12"], "the policy's outputs are non-finite at iteration 1"),
        (["algorithm.lr=1e38"], "the optimizer step failed at optimizer step 1"),
    ],
)
def test_non_finite_updates_stop_with_a_truthful_message(tmp_path, overrides, message):
    cfg = tiny_config(*overrides)
    with pytest.raises(NumericError, match=message) as info:
        Trainer(cfg, tmp_path).run()
    assert str(info.value).endswith("no checkpoint was written yet (nothing to resume from)")
    assert not (tmp_path / "checkpoints").exists()
    assert json.loads((tmp_path / "failure.json").read_text())["type"] == "NumericError"


def test_gradient_step_refuses_a_non_finite_loss_and_keeps_the_parameters():
    from scarlib.algorithms.base import GradientStep

    layer = torch.nn.Linear(3, 1)
    before = [p.detach().clone() for p in layer.parameters()]
    step = GradientStep(layer.parameters(), optimizer="adam", lr=1e-3, clip_mode="norm", max_value=1.0)
    with pytest.raises(NumericError, match="the loss is nan at optimizer step 1"):
        step(layer(torch.ones(2, 3)).sum() * float("nan"))
    with pytest.raises(NumericError, match="the gradient norm is inf at optimizer step 2"):
        w = layer.weight[0, 0]
        step(torch.sqrt(w - w.detach()))  # the loss is 0, its gradient 1 / (2·sqrt(0)) = inf
    assert all(torch.equal(a, b) for a, b in zip(before, layer.parameters(), strict=True))


# -- sweeps ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_one_failed_job_does_not_abort_the_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    r = run_cli(
        "scarlib-train",
        "-m",
        *TINY,
        "trainer.eval_steps=-1,5",
        f"hydra.sweep.dir={sweep}",
        "hydra.sweep.subdir=${hydra.job.num}",
        cwd=tmp_path,
    )
    assert_clean_error(r, 1, "1 job(s) of the sweep failed", "trainer.eval_steps=-1 is not valid")
    assert json.loads((sweep / "0" / "failure.json").read_text())["error"].startswith("trainer.eval_steps=-1")
    assert (sweep / "1" / "summary.json").is_file() and not (sweep / "1" / "failure.json").exists()


# -- TorchRL internals behind one adapter ------------------------------------------------------------
def test_collector_adapter_fails_loudly_when_torchrl_moves_its_state():
    from scarlib.train.collector_state import CollectorStateError, pending_observation

    class MovedCollector:
        pass

    with pytest.raises(CollectorStateError, match=r"torchrl .*MovedCollector has no TensorDict '_carrier'"):
        pending_observation(MovedCollector())


def test_threads_above_the_cores_warns():
    from scarlib.process import configure_cpu

    n = torch.get_num_threads()
    try:
        with pytest.warns(UserWarning, match=r"threads=4096 is more than the \d+ cores available"):
            configure_cpu(4096)
    finally:
        torch.set_num_threads(n)


def test_a_resume_keeps_earlier_failures_under_new_names_and_overwrites_none(tmp_path):
    from scarlib.runs.rundir import keep_failure

    (tmp_path / "failure.json").write_text("first")
    assert keep_failure(tmp_path, 12) == tmp_path / "failure.iter000012.json"
    (tmp_path / "failure.json").write_text("second")  # the resume from iteration 12 failed again
    assert keep_failure(tmp_path, 12) == tmp_path / "failure.iter000012.1.json"
    assert (tmp_path / "failure.iter000012.json").read_text() == "first"
    assert (tmp_path / "failure.iter000012.1.json").read_text() == "second"
    assert not (tmp_path / "failure.json").exists() and keep_failure(tmp_path, 12) is None
