"""Sweeps under the launcher presets of conf/hydra/launcher/ (the `distributed` extra, part of `dev`).

Each launcher runs the same tiny 2-run sweep; every run must write its directory with metrics.csv, byte-identical
to the run of the same seed under Hydra's basic (sequential) launcher: determinism does not depend on the launcher.
"""

from __future__ import annotations

import importlib.util
import secrets
import shutil
import tempfile
from pathlib import Path

import pytest
from _cli import TINY, run_cli

# subprocess sweeps under every launcher; on one xdist worker (`make test`: --dist loadgroup), with the Ray test of
# test_collector_workers.py: the `basic` sweep is made once, and two Ray clusters never start at once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray")]

SEEDS = (0, 1)


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def sweep(sweep_dir: Path, *launcher: str, seeds: tuple[int, ...] = SEEDS) -> dict[int, bytes]:
    """Run `scarlib-train -m` with the launcher overrides; returns seed -> metrics.csv bytes of its runs."""
    proc = run_cli(
        "scarlib-train",
        "-m",
        *launcher,
        f"seed={','.join(map(str, seeds))}",
        *TINY,
        f"hydra.sweep.dir={sweep_dir}",
        cwd=sweep_dir.parent,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    runs = {}
    for seed in seeds:
        dirs = list(sweep_dir.glob(f"*_seed{seed}"))
        assert len(dirs) == 1, f"seed {seed}: run directories {dirs} in {sorted(sweep_dir.iterdir())}"
        metrics = dirs[0] / "metrics.csv"
        assert metrics.is_file(), f"no metrics.csv in {dirs[0]}"
        assert (dirs[0] / ".hydra" / "config.yaml").is_file()
        runs[seed] = metrics.read_bytes()
    return runs


@pytest.fixture(scope="module")
def basic(tmp_path_factory) -> dict[int, bytes]:
    return sweep(tmp_path_factory.mktemp("basic") / "sweep")


def _composed_launcher(preset: str) -> str:
    """``hydra.launcher`` with ``hydra/launcher=<preset>``, composed in this process from the config scarlib-train
    composes: the YAML that ``scarlib-train hydra/launcher=<preset> --cfg hydra --package hydra.launcher`` prints
    below its ``# @package`` line."""
    from omegaconf import OmegaConf

    from scarlib.config.build import compose_config

    return OmegaConf.to_yaml(compose_config([f"hydra/launcher={preset}"], return_hydra_config=True).hydra.launcher)


def test_presets_compose():
    """Every preset composes on top of its plugin's own launcher config. All five are composed in this process (a
    ``scarlib-train --cfg`` process per preset spent ~30 s importing); one goes through ``scarlib-train --cfg`` too,
    which must print exactly the YAML composed here."""
    targets = {
        "scarlib_joblib": "JoblibLauncher",
        "scarlib_submitit_local": "LocalLauncher",
        "scarlib_submitit_slurm": "SlurmLauncher",
        "scarlib_ray_local": "RayLauncher",
        "scarlib_ray_cluster": "RayLauncher",
    }
    composed = {preset: _composed_launcher(preset) for preset in targets}
    for preset, target in targets.items():
        assert target in composed[preset], (preset, composed[preset])
    preset = "scarlib_ray_cluster"
    proc = run_cli(
        "scarlib-train", f"hydra/launcher={preset}", "--cfg", "hydra", "--package", "hydra.launcher", timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == f"# @package hydra.launcher\n{composed[preset]}", (proc.stdout, composed[preset])


@pytest.mark.skipif(not _has("hydra_plugins.hydra_joblib_launcher"), reason="hydra-joblib-launcher not installed")
def test_joblib_two_jobs_match_basic(tmp_path, basic):
    runs = sweep(tmp_path / "sweep", "hydra/launcher=scarlib_joblib", "hydra.launcher.n_jobs=2")
    assert runs == basic


@pytest.mark.skipif(not _has("hydra_plugins.hydra_submitit_launcher"), reason="hydra-submitit-launcher not installed")
def test_submitit_local_matches_basic(tmp_path, basic):
    runs = sweep(tmp_path / "sweep", "hydra/launcher=scarlib_submitit_local", seeds=(1,))
    assert runs == {1: basic[1]}
    assert list((tmp_path / "sweep" / ".submitit").iterdir()), "submitit left no job folders"


@pytest.mark.skipif(
    not (_has("ray") and _has("hydra_plugins.hydra_ray_launcher")),
    reason="ray / hydra-ray-launcher not importable (pip install 'scarlib[distributed]')",
)
def test_ray_local_matches_basic(tmp_path, basic, monkeypatch):
    # A private Ray started by the launcher (ray.init), on 127.0.0.1 only, with its own token and temp dir
    # (short: Ray's unix socket paths must stay under ~107 characters).
    ray_tmp = Path(tempfile.mkdtemp(prefix="sr"))
    token = ray_tmp / "token"
    token.write_text(secrets.token_hex(32))
    for key, value in {
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
    }.items():
        monkeypatch.setenv(key, value)
    try:
        runs = sweep(
            tmp_path / "sweep",
            "hydra/launcher=scarlib_ray_local",
            "hydra.launcher.ray.init.num_cpus=2",
            f"+hydra.launcher.ray.init._temp_dir={ray_tmp}",
        )
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert runs == basic
