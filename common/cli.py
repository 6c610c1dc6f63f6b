"""Shared CLI behaviour: errors a user can fix print one line and exit non-zero, no traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable

from common.errors import UserError

USER_ERRORS: tuple[type[Exception], ...] = (UserError, FileNotFoundError)
USAGE_EXIT_CODE = 2


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run ``main``; known user errors become ``error: ...`` on stderr and exit code 2."""
    try:
        return int(main(argv) or 0)
    except USER_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE_EXIT_CODE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
