"""Training progress: a tqdm bar on a terminal, plain throttled lines in CI logs, nothing when disabled.

Example::

    with Progress(total=100, desc="train") as bar:
        for it in range(100):
            bar.update(1, reward=0.5, fps=1234)
    # not a TTY:  "train 40/100 | reward=0.5 fps=1234"  (at most every `every_s` seconds, and at the end)
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

__all__ = ["Progress", "format_postfix"]


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if hasattr(value, "item"):  # numpy / torch scalars
        try:
            return _fmt(value.item())
        except (ValueError, RuntimeError):
            pass
    return str(value)


def format_postfix(postfix: dict[str, Any]) -> str:
    """``{"reward": 0.51234, "fps": 1200}`` -> ``"reward=0.5123 fps=1200"``."""
    return " ".join(f"{k}={_fmt(v)}" for k, v in postfix.items())


class Progress:
    """Progress over ``total`` iterations.

    Args:
        total: number of iterations expected.
        desc: label (``"train"``).
        enabled: False prints nothing at all.
        every_s: minimum seconds between two plain lines (non-TTY streams); the final line is always printed.
        stream: where to write (default ``sys.stderr``); a TTY gets a tqdm bar.

    Example::

        bar = Progress(10, "eval", stream=sys.stdout)
        bar.update(reward=1.0)
        bar.close()
    """

    def __init__(
        self,
        total: int,
        desc: str = "train",
        enabled: bool = True,
        every_s: float = 10.0,
        stream: TextIO | None = None,
    ) -> None:
        self.total = int(total)
        self.desc = desc
        self.enabled = enabled
        self.every_s = float(every_s)
        self.stream = stream if stream is not None else sys.stderr
        self.n = 0
        self.postfix: dict[str, Any] = {}
        self._closed = False
        self._last_print = -float("inf")
        self._printed_n = -1
        self._bar = None
        if enabled and _isatty(self.stream):
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, file=self.stream, dynamic_ncols=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` and show ``postfix`` (e.g. ``reward=..., fps=...``)."""
        if self._closed:
            return
        self.n += n
        if postfix:
            self.postfix.update(postfix)
        if not self.enabled:
            return
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix_str(format_postfix(self.postfix), refresh=False)
            self._bar.update(n)
            return
        now = time.monotonic()
        if now - self._last_print >= self.every_s or self.n >= self.total:
            self._print_line(now)

    def line(self) -> str:
        """The plain progress line: ``"desc it/total | key=value ..."``."""
        text = f"{self.desc} {self.n}/{self.total}"
        return f"{text} | {format_postfix(self.postfix)}" if self.postfix else text

    def _print_line(self, now: float) -> None:
        self.stream.write(self.line() + "\n")
        self.stream.flush()
        self._last_print = now
        self._printed_n = self.n

    def close(self) -> None:
        """Finish: close the bar, or print the final line if it was not printed yet. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        elif self._printed_n != self.n:
            self._print_line(time.monotonic())


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
