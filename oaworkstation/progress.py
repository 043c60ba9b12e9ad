"""Progress of long jobs (model, export, ...): a bar on a terminal, plain lines otherwise.

On a terminal tqdm draws a bar with the rate and the time left; when stderr is
a pipe or a file (CI logs, `2> log`) a bar's carriage returns are noise, so a
plain ``oaw CMD: label: n/total (rate/s, ~Ns left)`` line is printed every
``interval_s`` seconds instead. ``quiet`` silences both.
"""

from __future__ import annotations

import sys
import time
from typing import IO


class Progress:
    """Counts steps of one job; use as a context manager, call :meth:`update` per step."""

    def __init__(self, total: int | None, label: str, *, command: str = "", quiet: bool = False,
                 stream: IO[str] | None = None, interval_s: float = 5.0, unit: str = "it") -> None:
        self.total, self.label, self.quiet = total, label, quiet
        self.stream = stream if stream is not None else sys.stderr
        self.prefix = f"oaw {command}: " if command else ""
        self.interval_s, self.unit = interval_s, unit
        self.count = 0
        self._start = time.monotonic()
        self._last_line = self._start
        self._bar = None
        if not quiet and _is_terminal(self.stream):
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=f"{self.prefix}{label}", unit=unit, file=self.stream,
                             dynamic_ncols=True, leave=True)

    def update(self, n: int = 1) -> None:
        self.count += n
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.monotonic()
        if now - self._last_line >= self.interval_s:
            self._last_line = now
            self._line(now)

    def _line(self, now: float) -> None:
        elapsed = max(now - self._start, 1e-9)
        rate = self.count / elapsed
        text = f"{self.prefix}{self.label}: {self.count}"
        if self.total:
            text += f"/{self.total}"
            if rate > 0:
                text += f" ({rate:.1f} {self.unit}/s, ~{max(self.total - self.count, 0) / rate:.0f} s left)"
        else:
            text += f" ({rate:.1f} {self.unit}/s)"
        print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif not self.quiet and self.count:
            self._line(time.monotonic())
            self.quiet = True  # one final line only

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
