#!/usr/bin/env python3
"""Run the same small sweep under each Hydra launcher and print one JSON object per line.

    python scripts/sweep_launchers.py [--runs 4] [--iterations 20] [--frames-per-batch 400]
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
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from scarlib.train.loopback_ray import BIN, LoopbackRayCluster

LAUNCHERS = {
    "basic": [],
    "joblib": ["hydra/launcher=scarlib_joblib", "hydra.launcher.n_jobs=2"],
    "ray": ["hydra/launcher=scarlib_ray_cluster"],  # + hydra.launcher.ray.init.address=127.0.0.1:PORT
    "submitit_local": ["hydra/launcher=scarlib_submitit_local"],
}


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
