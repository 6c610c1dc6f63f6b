"""What a user watching a run sees each round: one line, with how far the stage is and how long it has left.

On a terminal it is a progress bar over the current stage's step budget (tqdm, redrawn in place); in a
log (a file, ``ray job logs``) it is one plain line per round with the same numbers and the ETA, since
a redrawn bar there turns into carriage-return noise.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, TextIO

from common.progress import format_duration

if TYPE_CHECKING:
    from learner.trainer import RoundStats


class RoundProgress:
    """Reports each round against ``limit``, the step at which the current stage ends at the latest.

    The ETA comes from this session's pace (training, evaluation hand-off and checkpoints together), so
    it holds for the loop as it runs, not only for the optimiser steps.
    """

    def __init__(self, stream: TextIO | None = None, terminal: bool | None = None):
        self.stream = stream if stream is not None else sys.stdout
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self._bar = None
        self._first: tuple[float, int] | None = None

    def round(self, stats: RoundStats, limit: int) -> str:
        """Show one round; returns the text shown (the plain line in a log)."""
        now = time.perf_counter()
        if self._first is None:
            self._first = (now - stats.seconds, stats.step - stats.updates)
        started, first_step = self._first
        pace = (stats.step - first_step) / max(now - started, 1e-9)
        left = max(limit - stats.step, 0)
        eta = format_duration(left / pace) if pace > 0 else "unknown"
        val = f"{stats.validation_loss:.4f}" if stats.validation_loss is not None else "n/a"
        numbers = (f"train loss {stats.train_loss:.4f}, val loss {val}, "
                   f"{stats.samples_per_second:.0f} samples/s")
        if self.terminal:
            return self._draw(stats, limit, numbers)
        line = (f"[learner] step {stats.step}/{limit} stage {stats.stage}: {numbers}, "
                f"ETA {eta} to the stage's step budget")
        print(line, file=self.stream, flush=True)
        return line

    def _draw(self, stats: RoundStats, limit: int, numbers: str) -> str:
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(total=limit, initial=stats.step, unit="step", file=self.stream,
                             dynamic_ncols=True, desc=f"[learner] stage {stats.stage}")
        self._bar.total = limit
        self._bar.set_description(f"[learner] stage {stats.stage}", refresh=False)
        self._bar.set_postfix_str(numbers, refresh=False)
        self._bar.update(stats.step - self._bar.n)
        return str(self._bar)

    def message(self, text: str) -> None:
        """A line of its own (a decision, a stop) that must not be drawn over by the bar."""
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
