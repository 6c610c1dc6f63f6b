"""Whole-file writes: readers (and a rerun after a crash) see the old file or the complete new one."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

TEMP_SUFFIX = ".tmp"
"""Temp files are ``.<name>.<random>.tmp`` beside their target; a folder's leftovers match ``.*.tmp``."""


def write_atomically(path: str | Path, data: bytes | str) -> None:
    """Temp file in the same folder, fsync, rename, fsync the folder; text is written as UTF-8.

    The file gets the usual permissions (0666 less the umask), like any file a user writes; the folder's
    fsync makes the rename itself survive a power cut.
    """
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}")
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)


def fsync_directory(folder: str | Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def sweep_temp_files(folder: str | Path) -> list[Path]:
    """Remove what killed writes left in ``folder`` (its ``.*.tmp`` files); returns them."""
    stale = sorted(Path(folder).glob(f".*{TEMP_SUFFIX}"))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale
