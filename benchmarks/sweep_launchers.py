#!/usr/bin/env python3
"""Run the same small sweep under each Hydra launcher and print one JSON object per line.

    python benchmarks/sweep_launchers.py [--runs 4] [--iterations 20] [--frames-per-batch 400]
        [--launchers basic,joblib,ray,submitit_local] [--keep]

Launchers: ``basic`` (Hydra's sequential default), ``joblib`` (``hydra/launcher=scarlib_joblib``, 2 processes),
``ray`` (``hydra/launcher=scarlib_ray_cluster`` against a Ray cluster that this script starts on 127.0.0.1 with
``ray start --head`` and stops at the end) and ``submitit_local`` (``hydra/launcher=scarlib_submitit_local``).
Each line: launcher, runs, wall_s (the whole ``scarlib-train -m`` command), ok (every run wrote metrics.csv) and
same_metrics_as_basic (every run's metrics.csv byte-identical to the basic launcher's run of the same seed).
Everything is written under a temporary directory, removed at the end unless ``--keep``. Needs the
``distributed`` extra (``pip install 'scarlib[distributed]'``).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
LAUNCHERS = {
    "basic": [],
    "joblib": ["hydra/launcher=scarlib_joblib", "hydra.launcher.n_jobs=2"],
    "ray": ["hydra/launcher=scarlib_ray_cluster"],  # + hydra.launcher.ray.init.address=127.0.0.1:PORT
    "submitit_local": ["hydra/launcher=scarlib_submitit_local"],
}


def loopback_ray_env(tmp: Path) -> dict[str, str]:
    """Environment for `ray start` and the sweep's driver: loopback only, no usage report, a private token."""
    token = tmp / "ray_auth_token"
    if not token.exists():
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
    return {
        **os.environ,
        # Ray replaces 127.0.0.1 by the host's routable address unless it believes clusters are off: this keeps
        # every Ray service (GCS, raylet, object manager, agents) bound to 127.0.0.1.
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",  # a local test cluster: SIGTERM tears it down at once
    }


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackRayCluster:
    """A single-node Ray cluster on 127.0.0.1 (`ray start --head --block`), stopped by its own process group."""

    def __init__(self, tmp: Path, num_cpus: int):
        self.tmp, self.num_cpus = tmp, num_cpus
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = loopback_ray_env(tmp)
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 120.0) -> None:
        cmd = [
            str(BIN / "ray"),
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            f"--port={self.port}",
            f"--num-cpus={self.num_cpus}",
            "--num-gpus=0",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--dashboard-host=127.0.0.1",
            f"--ray-client-server-port={free_port()}",
            "--object-store-memory=100000000",
            f"--temp-dir={self.tmp / 'ray_session'}",
        ]
        self.log = open(self.tmp / "ray_start.log", "w")
        self.proc = subprocess.Popen(
            cmd, env=self.env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"ray start exited with {self.proc.returncode}: {(self.tmp / 'ray_start.log').read_text()[-2000:]}"
                )
            if "Ray runtime started" in (self.tmp / "ray_start.log").read_text():
                return
            time.sleep(0.5)
        raise RuntimeError("ray start did not come up in time")

    def stop(self) -> None:
        if self.proc is None:
            return
        for sig, wait in ((signal.SIGTERM, 20), (signal.SIGKILL, 5)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
            # `ray start --block` took its services down; make sure nothing of its group is left
            time.sleep(1)
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            break
        self.log.close()
        self.proc = None


def train_command() -> list[str]:
    script = BIN / "scarlib-train"
    if script.exists():
        return [str(script)]
    return [sys.executable, str(Path(__file__).resolve().parent / "train.py")]


def run_sweep(
    name: str, sweep_dir: Path, overrides: list[str], extra: list[str], env: dict[str, str], timeout: float
) -> dict:
    cmd = [*train_command(), "-m", *LAUNCHERS[name], *extra, *overrides, f"hydra.sweep.dir={sweep_dir}"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=sweep_dir.parent)
    wall = time.perf_counter() - t0
    (sweep_dir.parent / f"{name}.log").write_text(proc.stdout + proc.stderr)
    return {"rc": proc.returncode, "wall_s": round(wall, 2), "tail": (proc.stdout + proc.stderr)[-3000:]}


def metrics_by_seed(sweep_dir: Path) -> dict[int, bytes]:
    """seed -> metrics.csv bytes of every run directory of a sweep (subdir names end in _seed<N>)."""
    out = {}
    for m in sorted(sweep_dir.glob("*/metrics.csv")):
        out[int(m.parent.name.rsplit("_seed", 1)[1])] = m.read_bytes()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=4, help="runs in the sweep (seeds 0..runs-1)")
    p.add_argument("--iterations", type=int, default=20, help="trainer.iterations of each run (experiment=tiny)")
    p.add_argument(
        "--launchers",
        default="basic,joblib,ray,submitit_local",
        help="comma-separated subset of: " + ",".join(LAUNCHERS),
    )
    p.add_argument("--frames-per-batch", type=int, default=400, help="trainer.frames_per_batch (tiny: 20)")
    p.add_argument("--workers", type=int, default=2, help="parallel jobs (joblib n_jobs, Ray CPUs)")
    p.add_argument("--timeout", type=float, default=900, help="seconds for each sweep")
    p.add_argument("--keep", action="store_true", help="keep the temporary directory (printed on stderr)")
    args = p.parse_args(argv)

    names = [n.strip() for n in args.launchers.split(",") if n.strip()]
    unknown = set(names) - set(LAUNCHERS)
    if unknown:
        p.error(f"unknown launcher(s): {sorted(unknown)}")
    seeds = ",".join(str(s) for s in range(args.runs))
    overrides = [
        f"seed={seeds}",
        "experiment=tiny",
        f"trainer.iterations={args.iterations}",
        f"trainer.frames_per_batch={args.frames_per_batch}",
        "trainer.num_envs=8",
        f"trainer.eval_every={args.iterations}",
        f"trainer.checkpoint_every={args.iterations}",
        "threads=1",
        "logger=[csv]",
        "progress=false",
    ]

    tmp = Path(tempfile.mkdtemp(prefix="scarlib-sweeps-"))
    print(f"working under {tmp}", file=sys.stderr)
    ray_cluster = None
    results: dict[str, dict] = {}
    failed = False
    try:
        for name in names:
            sweep_dir = tmp / name
            env = {**os.environ, "HYDRA_FULL_ERROR": "1"}
            extra: list[str] = []
            if name == "joblib":
                extra = [f"hydra.launcher.n_jobs={args.workers}"]
            if name == "ray":
                t0 = time.perf_counter()
                ray_cluster = LoopbackRayCluster(tmp, num_cpus=args.workers)
                ray_cluster.start()
                start_s = round(time.perf_counter() - t0, 2)
                env = {**ray_cluster.env, "HYDRA_FULL_ERROR": "1"}
                extra = [f"hydra.launcher.ray.init.address={ray_cluster.address}"]
            res = run_sweep(name, sweep_dir, overrides, extra, env, args.timeout)
            metrics = metrics_by_seed(sweep_dir)
            workers = {"basic": 1, "submitit_local": args.runs}.get(name, args.workers)
            row = {
                "launcher": name,
                "runs": args.runs,
                "iterations": args.iterations,
                "workers": workers,
                "wall_s": res["wall_s"],
                "ok": res["rc"] == 0 and len(metrics) == args.runs,
            }
            if name == "ray":
                row["ray_start_s"] = start_s
                row["ray_address"] = ray_cluster.address
                ray_cluster.stop()
                ray_cluster = None
            results[name] = {"metrics": metrics, **row}
            if "basic" in results and name != "basic":
                row["same_metrics_as_basic"] = metrics == results["basic"]["metrics"]
                if "wall_s" in results["basic"]:
                    row["speedup_vs_basic"] = round(results["basic"]["wall_s"] / max(res["wall_s"], 1e-9), 2)
            if not row["ok"] or row.get("same_metrics_as_basic") is False:
                failed = True
                print(res["tail"], file=sys.stderr)
            print(json.dumps(row), flush=True)
    finally:
        if ray_cluster is not None:
            ray_cluster.stop()
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
