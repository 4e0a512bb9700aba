"""Errors a user can act on, and the one place that turns them into a line and an exit code.

Every CLI entry point runs through :func:`run_cli`, so no traceback (which could carry a key
in a local variable's repr) ever reaches the terminal for an expected failure.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NoReturn


class UserError(Exception):
    """A failure with a message that says what was wrong and what to do; never holds secrets."""

    exit_code = 1


class UsageError(UserError):
    """The command line itself was wrong."""

    exit_code = 2


def fail(message: str, code: int = 1) -> NoReturn:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


def run_cli(entry: Callable[[], object]) -> None:
    """Call a click entry point with standalone errors mapped to one line each."""
    try:
        entry()
    except UserError as exc:
        fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        fail("interrupted", 130)
