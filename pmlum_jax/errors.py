"""The user-error class of the package, and the interrupt raised on SIGTERM."""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from Python, a file or the command line; printed by the CLI as one line, exit 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is (the CLI installs the handler): a subclass of
    :class:`KeyboardInterrupt`, so every command cleans up and records the interruption the
    way it does for Ctrl-C; the CLI then exits 143 instead of 130."""
