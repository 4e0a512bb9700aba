"""The typed failures ``provision-keys`` reports: each says what was wrong and what to do.

They subclass :class:`UserError`, which :func:`run_cli` turns into one line and an exit code;
they never carry a key or a password (messages name the field, never its value). The tool
stands on its own: this is its own error base; the bench (``rig.errors``) re-uses it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from enum import Enum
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
    """Call a click entry point with expected failures mapped to one line each, so no
    traceback (which could carry a key in a local variable's repr) reaches the terminal."""
    try:
        entry()
    except UserError as exc:
        fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        fail("interrupted", 130)


class ProvisioningError(UserError):
    """Base of every provisioning failure."""


class ValidationError(ProvisioningError, UsageError):
    """A value given on the command line (or in a file) breaks a rule; nothing was touched."""


class KeyLengthError(ValidationError):
    """A PSK length below the 16-byte minimum (or above what the firmware stores)."""


class CredentialsFileError(ProvisioningError):
    """The credentials file cannot be created where it was asked for."""


class ImageBuildError(ProvisioningError):
    """The NVS image could not be built or did not read back as intended."""


class BoardState(Enum):
    """What a failure left on the board, so the message can say it plainly."""

    UNTOUCHED = "board untouched"
    PARTIAL = "the board may hold a partial image"
    PROVISIONED = "board fully provisioned (verified)"


class BoardError(ProvisioningError):
    """Talking to the board failed; ``state`` says whether the flash was written."""

    def __init__(self, message: str, state: BoardState = BoardState.UNTOUCHED) -> None:
        self.state = state
        if state is BoardState.UNTOUCHED:
            text = f"{message} (board untouched: nothing was written)"
        elif state is BoardState.PARTIAL:
            text = (
                f"{message} ({state.value}: re-run the same command to provision it fully)"
            )
        else:
            text = f"{message} ({state.value})"
        super().__init__(text)
