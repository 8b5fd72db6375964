"""Errors the CLI reports as one clear line instead of a traceback."""


class CommandError(Exception):
    """A user-facing failure of a subcommand: printed as `splineformer CMD: error: ...`, exit status 2."""
