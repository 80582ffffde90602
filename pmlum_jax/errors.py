"""The one user-error class of the package."""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from Python, a file or the command line; printed by the CLI as one line, exit 2."""
