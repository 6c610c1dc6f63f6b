"""Whole-file writes: readers (and a rerun after a crash) see the old file or the complete new one."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from common.errors import UserError

TEMP_SUFFIX = ".tmp"
"""Temp files are ``.<name>.<random>.tmp`` beside their target; a folder's leftovers match ``.*.tmp``."""


class WriteError(UserError, OSError):
    """A file could not be written (disk full, read-only or missing folder); the message names it."""


def cannot_write(path: str | Path, error: OSError) -> WriteError:
    """The one-line error for a failed write of ``path``: which file, and what the system said."""
    return WriteError(f"cannot write {path}: {error.strerror or error}; free space, or make the folder "
                      "writable, and run again (what was written before is intact)")


def write_atomically(path: str | Path, data: bytes | str) -> None:
    """Temp file in the same folder, fsync, rename, fsync the folder; text is written as UTF-8.

    The file gets the usual permissions (0666 less the umask), like any file a user writes; the folder's
    fsync makes the rename itself survive a power cut. A failed write leaves the old file and no temp
    file, and raises ``WriteError`` naming ``path``.
    """
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}")
    try:
        descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise cannot_write(path, exc) from None
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except OSError as exc:
        temporary.unlink(missing_ok=True)
        raise cannot_write(path, exc) from None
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
