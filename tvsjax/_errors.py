"""User-facing error type.

`UserError` marks a mistake in the user's input (a file, a config value, a command-line flag).
The CLI prints its message without a traceback and exits with status 2; library callers can
catch it like any `ValueError`.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from the user: the message says what is wrong and how to fix it."""
