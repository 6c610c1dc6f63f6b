"""JSON-lines run logs (train.jsonl, eval.jsonl, controller.jsonl): one record per line, appended.

One rule for every log: a line is committed once its newline is on disk. A last line without one is a
write that a crash cut short: readers leave it out, and the appender cuts it off before it appends, so
the next record starts on a line of its own (appending behind a torn line would glue the two together
and hide every later record). A committed line that is not JSON is damage, not a torn write: reading
raises ``JsonlError`` naming the file and line.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from common.atomic import cannot_write, write_atomically
from common.errors import UserError

logger = logging.getLogger(__name__)


class JsonlError(UserError, ValueError):
    """A committed line of a run log is not a JSON record."""


def _committed(path: Path) -> tuple[bytes, int]:
    data = path.read_bytes()
    return data, data.rfind(b"\n") + 1


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The committed records of a log, oldest first (none if the file does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    data, committed = _committed(path)
    records = []
    for number, line in enumerate(data[:committed].splitlines(), start=1):
        try:
            records.append(json.loads(line))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise JsonlError(f"{path}: line {number} is not a JSON record ({exc})") from None
    return records


def rewrite_jsonl(path: str | Path, records: list[dict[str, Any]]) -> None:
    """Replace a log by ``records`` in one atomic step (a crash leaves the old log or the new one)."""
    write_atomically(path, "".join(json.dumps(record) + "\n" for record in records))


def cut_torn_tail(path: str | Path) -> int:
    """Remove a last line that has no newline; returns how many bytes were cut (0 if none)."""
    path = Path(path)
    if not path.is_file():
        return 0
    data, committed = _committed(path)
    if committed == len(data):
        return 0
    with open(path, "r+b") as handle:
        handle.truncate(committed)
        handle.flush()
        os.fsync(handle.fileno())
    logger.warning("%s: cut a torn last line of %d bytes (a write that a crash interrupted)", path,
                   len(data) - committed)
    return len(data) - committed


class JsonlAppender:
    """Appends records durably (flush and fsync per record) to a log whose torn tail it cut on opening."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.cut_bytes = cut_torn_tail(self.path)

    def append(self, record: dict[str, Any]) -> None:
        """A full disk or a read-only folder is a ``WriteError`` naming the log; a partial line it leaves
        is a torn tail, cut on the next open."""
        try:
            with open(self.path, "a", encoding="utf-8") as handle:
                handle.write(json.dumps(record) + "\n")
                handle.flush()
                os.fsync(handle.fileno())
        except OSError as exc:
            raise cannot_write(self.path, exc) from None
