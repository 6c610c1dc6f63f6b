"""Errors a user can act on: each message says what to run or change."""

from common.errors import UserError

SETUP_COMMAND = "bash deploy/setup.sh"
"""What installs and builds everything the simulators need; error messages name it."""


class EnvError(UserError, RuntimeError):
    """An environment cannot be created as asked (bad task id, missing assets, no usable device)."""
