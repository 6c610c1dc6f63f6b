"""Progress of long work for a person watching: a bar on a terminal, plain lines with an ETA in a log.

A redrawn bar written to a file (``tee``, ``ray job logs``) turns into carriage-return noise, so off a
terminal the same numbers are printed as ordinary lines, at most one per tenth of the work.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class CountProgress:
    """``done`` of ``total`` items (episodes, say), shown as ``label``. ``initial`` items were done
    before it started (a resumed run): they count as done, not towards the rate behind the ETA."""

    def __init__(self, total: int, label: str, unit: str, stream: TextIO | None = None,
                 terminal: bool | None = None, initial: int = 0):
        self.total, self.label, self.unit, self.initial = total, label, unit, initial
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self.started = time.perf_counter()
        self._shown = initial
        self._bar = None
        if self.terminal:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=label, unit=unit, file=self.stream,
                             dynamic_ncols=True)

    def update(self, done: int, note: str = "") -> None:
        """``done`` items so far; ``note`` (e.g. "3 succeeded") is shown beside the count."""
        if self._bar is not None:
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.update(done - self._bar.n)
            return
        step = max(1, self.total // 10)
        if done - self._shown < step and not (done == self.total and done > self._shown):
            return
        self._shown = done
        elapsed = time.perf_counter() - self.started
        this_run = done - self.initial
        eta = format_duration(elapsed / this_run * (self.total - done)) if this_run > 0 else "unknown"
        noted = f" ({note})" if note else ""
        print(f"{self.label}: {done}/{self.total} {self.unit}s{noted}, {format_duration(elapsed)} elapsed, "
              f"ETA {eta}", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
