"""The typed failures ``provision-keys`` reports: each says what was wrong and what to do.

They subclass :class:`rig.errors.UserError` so the CLI prints one line; they never carry a key
or a password (messages name the field, never its value).
"""

from __future__ import annotations

from enum import Enum

from rig.errors import UsageError, UserError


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
