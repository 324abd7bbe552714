"""Stop points: where a SIGTERM or Ctrl-C may end a command with every object consistent.

Library code (the training loop, optimizer steps, rollouts) calls :func:`stop_point`; the handlers that feed it are
installed only by the command-line entry points (:func:`scarlib.process.terminate_as_interrupt`). Without them,
:func:`stop_point` is a no-op.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any


class Terminated(KeyboardInterrupt):
    """Raised by :func:`stop_point` after SIGTERM under :func:`terminate_as_interrupt` (a KeyboardInterrupt, so
    the code that ends an interrupted run cleanly handles both)."""

    exit_code = 128 + signal.SIGTERM


def interruption(err: KeyboardInterrupt) -> tuple[str, int]:
    """What an interrupted command prints and its exit code: ``("terminated by SIGTERM", 143)`` for
    :class:`Terminated`, ``("interrupted", 130)`` for Ctrl-C."""
    return str(err) or "interrupted", int(getattr(err, "exit_code", 128 + signal.SIGINT))


_REQUESTED: list[int] = []  # signals received and not yet acted on
_DEFERRING = [0]  # open stops_deferred() blocks; outside them a signal acts at once


def _stop_now(signum: int) -> None:
    raise Terminated("terminated by SIGTERM") if signum == signal.SIGTERM else KeyboardInterrupt()


def request_stop(signum: int, frame: Any) -> None:
    """The signal handler :func:`scarlib.process.terminate_as_interrupt` installs."""
    if not _DEFERRING[0]:  # set-up or shutdown: nothing to keep consistent, stop at once
        _REQUESTED.clear()
        _stop_now(signum)
    if signum == signal.SIGINT and _REQUESTED:  # a second Ctrl-C: at once, wherever the program is
        _REQUESTED.clear()
        raise KeyboardInterrupt
    _REQUESTED.append(signum)


@contextlib.contextmanager
def stops_deferred() -> Iterator[None]:
    """Inside the block, SIGTERM / Ctrl-C wait for the next :func:`stop_point` (the training loop, a rollout);
    outside it (set-up, shutdown) they stop the command at once.

    Example::

        with stops_deferred():
            for batch in collector:
                stop_point()
                ...
    """
    _DEFERRING[0] += 1
    try:
        yield
    finally:
        _DEFERRING[0] -= 1
        if not _DEFERRING[0] and _REQUESTED:  # one that came during the block's last step
            signum = _REQUESTED[0]
            _REQUESTED.clear()
            _stop_now(signum)


def stop_point() -> None:
    """Raise :class:`Terminated` (SIGTERM) or ``KeyboardInterrupt`` (SIGINT) if one came since the last call; a
    no-op otherwise. Called at points where stopping leaves every object consistent: between the steps of a
    rollout, between optimizer steps, between training iterations."""
    if _REQUESTED:
        signum = _REQUESTED[0]
        _REQUESTED.clear()
        _stop_now(signum)
