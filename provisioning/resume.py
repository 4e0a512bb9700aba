"""Credentials left behind by a provision-keys run that was killed (SIGKILL, power loss of the
host) between flashing the board and putting the credentials file in place.

The run stages the credentials in a hidden ``.NAME.xxxxxxxx.tmp`` beside the target before
it writes the board; if it dies after the write, that file holds the only copy of the keys
the board now has. The next run for the same board finds it (same MAC in the file, or its
robot identity), tells whether the board really holds those keys, and either finishes the
old run (``--resume``: the file is put in place, the board is not written) or removes a
leftover whose keys never reached the board. Knows nothing of ports or the CLI.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
from dataclasses import dataclass
from pathlib import Path

from firmware_ref.nvs.commit import COMMIT_KEY, commit_value
from provisioning.credentials import FILE_MODE, Credentials, load_credentials
from provisioning.errors import CredentialsFileError, ProvisioningError
from provisioning.identity import MacAddress, robot_identity
from provisioning.image import NS_OPERATORS, NS_SECURITY, Layout

_STAGED = re.compile(r"\.(?P<name>.+)\.[0-9a-f]{8}\.tmp")


class InterruptedRunFound(ProvisioningError):
    """An earlier run flashed this board and died before writing its credentials file."""

    def __init__(self, leftover: Leftover) -> None:
        self.leftover = leftover
        super().__init__(
            f"an interrupted provision-keys run left the credentials of {leftover.identity} "
            f"(the keys this board now holds) in {leftover.path}; nothing was written"
        )


@dataclass(frozen=True)
class Leftover:
    path: Path  # the hidden temporary file
    target: Path  # the credentials file it was staged for
    credentials: Credentials

    @property
    def identity(self) -> str:
        robot = self.credentials.robot
        return robot.identity if robot is not None else "?"


def find_leftovers(folder: Path, mac: MacAddress) -> list[Leftover]:
    """Staged credentials files in ``folder`` for the board with ``mac``."""
    found = []
    identity = robot_identity(mac)
    with contextlib.suppress(OSError):
        for path in sorted(folder.iterdir()):
            match = _STAGED.fullmatch(path.name)
            if match is None or not path.is_file():
                continue
            try:
                creds = load_credentials(path)
            except CredentialsFileError:
                continue  # not ours, or damaged: left alone
            robot = creds.robot
            if creds.mac == str(mac) or (robot is not None and robot.identity == identity):
                found.append(Leftover(path, folder / match.group("name"), creds))
    return found


def board_holds(leftover: Leftover, layout: Layout | None) -> bool:
    """True if the board's store is complete (its commit record matches) and holds exactly
    the leftover's identities and keys."""
    if not layout:
        return False
    entries = [(ns, k, v.type, v.value) for ns, keys in layout.items() for k, v in keys.items()]
    record = layout.get(NS_SECURITY, {}).get(COMMIT_KEY)
    if record is None or record.value != commit_value(entries):
        return False
    security, operators = layout.get(NS_SECURITY, {}), layout.get(NS_OPERATORS, {})
    held: dict[str, object] = {}
    if "dtls_id" in security and "dtls_psk" in security:
        held[str(security["dtls_id"].value)] = security["dtls_psk"].value
    count = operators.get("count")
    for n in range(int(count.value) if count is not None else 0):
        ident, key = operators.get(f"id{n}"), operators.get(f"key{n}")
        if ident is not None and key is not None:
            held[str(ident.value)] = key.value
    return held == dict(leftover.credentials.psk_store())


def install(leftover: Leftover, target: Path, force: bool) -> Path:
    """Put the leftover in place as ``target`` (mode 0600, never over a file unless forced)."""
    try:
        os.chmod(leftover.path, FILE_MODE)
        if force:
            os.replace(leftover.path, target)
            return target
        try:
            os.link(leftover.path, target)
        except OSError as exc:
            if exc.errno == errno.EEXIST:
                raise CredentialsFileError(
                    f"{target} already exists: choose another --credentials-out or add --force"
                ) from None
            raise
        leftover.path.unlink()
    except CredentialsFileError:
        raise
    except OSError as exc:
        raise CredentialsFileError(
            f"cannot write {target}: {exc.strerror or exc}; the credentials are still in "
            f"{leftover.path}"
        ) from None
    return target


def remove_stale(leftover: Leftover) -> bool:
    with contextlib.suppress(OSError):
        leftover.path.unlink()
        return True
    return False
