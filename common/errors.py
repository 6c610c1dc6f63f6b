"""The base of every error a user can fix, below everything that raises one (config, files, envs, data)."""


class UserError(Exception):
    """A problem the user can fix (a bad flag, config value, file): CLIs print its one line and exit 2."""
