"""Errors that reach the user as one line and an exit code, never as a traceback."""


class UserError(Exception):
    """A problem the user can fix: bad config, missing port, missing file.

    The message is printed as one line; ``code`` is the process exit code
    (2: bad usage or config, 1: the run could not complete).
    """

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


class RunError(UserError):
    """The run could not complete (MCU gone, link dead): exit code 1."""

    def __init__(self, message: str) -> None:
        super().__init__(message, code=1)


class StorageError(RunError):
    """A file of the run could not be written (full disk, read-only, I/O error): exit 1,
    the message names the path and the cause."""
