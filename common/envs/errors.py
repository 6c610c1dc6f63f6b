"""Errors a user can act on: each message says what to run or change."""

from common.errors import UserError


class EnvError(UserError, RuntimeError):
    """An environment cannot be created as asked (bad task id, missing assets, no usable device)."""
