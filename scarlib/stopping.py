"""Stop points: where a SIGTERM or Ctrl-C may end a command with every object consistent.

Library code (the training loop, optimizer steps, rollouts) calls :func:`stop_point`; the handlers that feed it are
installed only by the command-line entry points (:func:`scarlib.process.terminate_as_interrupt`). Without them,
:func:`stop_point` is a no-op.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
from collections.abc import Callable, Iterator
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
_AT_ONCE: list[Callable[[str], str] | None] = []  # open exits_at_once() blocks: the line each ends with (None: unwind)


def _stop(signum: int) -> KeyboardInterrupt:
    return Terminated("terminated by SIGTERM") if signum == signal.SIGTERM else KeyboardInterrupt()


def _stop_now(signum: int) -> None:
    raise _stop(signum)


def request_stop(signum: int, frame: Any) -> None:
    """The signal handler :func:`scarlib.process.terminate_as_interrupt` installs."""
    if not _DEFERRING[0]:  # set-up or shutdown: nothing to keep consistent, stop at once
        _REQUESTED.clear()
        if _AT_ONCE and _AT_ONCE[-1] is not None:
            _exit_now(signum, _AT_ONCE[-1])
        _stop_now(signum)
    if signum == signal.SIGINT and _REQUESTED:  # a second Ctrl-C: at once, wherever the program is
        _REQUESTED.clear()
        raise KeyboardInterrupt
    _REQUESTED.append(signum)


def _exit_now(signum: int, message: Callable[[str], str]) -> None:
    why, code = interruption(_stop(signum))
    print(f"error: {message(why)}", file=sys.stderr, flush=True)
    for handler in logging.getLogger().handlers:
        handler.flush()
    os._exit(code)  # no unwinding through whatever library call the signal landed in


@contextlib.contextmanager
def exits_at_once(message: Callable[[str], str] | None) -> Iterator[None]:
    """Inside the block, a SIGTERM / Ctrl-C that comes outside :func:`stops_deferred` (set-up, shutdown) ends the
    process at once with ``error: message(why)`` and exit code 143 / 130. An exception raised wherever the signal
    lands (inside a library's set-up, an import) can leave that library inconsistent; seen as a segfault or a
    second error on the way out. ``None``: raise as outside any block (worker processes that only the unwinding
    stops). Entry points only.

    Example::

        with exits_at_once(lambda why: f"{why} during set-up; start it again"):
            trainer.run()
    """
    _AT_ONCE.append(message)
    try:
        yield
    finally:
        _AT_ONCE.pop()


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
