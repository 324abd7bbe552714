"""A single-node Ray cluster on 127.0.0.1 only, for tests, benchmarks and trying ``trainer.collector_backend=ray``
on one machine: ``ray start --head --block`` in its own process group, with a private token and temp dir.

Example::

    cluster = LoopbackRayCluster(Path(tempfile.mkdtemp(prefix="sr")), num_cpus=2)
    cluster.start()                # returns once the head takes connections
    ...                            # trainer.ray_address=cluster.address, with cluster.env in the environment
    cluster.stop()
"""

from __future__ import annotations

import atexit
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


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


#: Set by :func:`prepare_loopback_ray`: the directory of the loopback cluster a run starts for itself.
LOOPBACK_DIR_ENV = "SCARLIB_LOOPBACK_RAY"


def prepare_loopback_ray() -> bool:
    """For a run that starts its own Ray (``collector_backend=ray``, no address): set, before ``ray`` is imported
    (Ray reads them then), the environment of a private loopback cluster, which the run's collection starts
    (:class:`~scarlib.train.collection.RayCollection`). A process-wide setting, for entry points only; returns
    False (nothing set) once ``ray`` is imported.

    Example::

        prepare_loopback_ray()   # in scarlib-train, before the trainer is imported
    """
    if "ray" in sys.modules:
        return False
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="scarlib-ray-"))  # short: Ray's socket paths must stay under ~107 chars
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)  # this invocation's, whether or not the run starts
    env = loopback_ray_env(tmp)
    for key in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_USAGE_STATS_ENABLED", "RAY_AUTH_TOKEN_PATH"):
        os.environ[key] = env[key]
    os.environ[LOOPBACK_DIR_ENV] = str(tmp)
    return True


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
