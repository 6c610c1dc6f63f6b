"""Whole-file writes: readers (and a rerun after a crash) see the old file or the complete new one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

TEMP_SUFFIX = ".tmp"
"""Temp files are ``.<name>.<random>.tmp`` beside their target; a folder's leftovers match ``.*.tmp``."""


def write_atomically(path: str | Path, data: bytes | str) -> None:
    """Temp file in the same folder, fsync, rename; text is written as UTF-8."""
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    handle = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX,
                                         delete=False)
    try:
        with handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise
