"""The exit statuses of every ``sungate`` command and the one place errors become them.

0 ok, 1 runtime failure, 2 bad usage or bad input (one line on stderr naming the file,
line or byte offset).
"""

from __future__ import annotations

import sys

from gateway.core.errors import ConfigError, DecodeError, LogError, SungateError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


class UsageError(SungateError):
    """Bad usage or bad input: exit status 2."""


def exit_status(exc: SungateError) -> int:
    """Bad usage or bad input (2) as opposed to a runtime failure (1)."""
    return EXIT_USAGE if isinstance(exc, (UsageError, ConfigError, DecodeError, LogError)) \
        else EXIT_FAILURE


def fail(prog: str, message: str) -> int:
    """Say why on one line of stderr, ``PROG: message``; the status of bad input."""
    print(f"{prog}: {message}", file=sys.stderr)
    return EXIT_USAGE
