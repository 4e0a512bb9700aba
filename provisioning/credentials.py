"""The client credentials file the DTLS client and the console load (JSON, mode 0600).

**Contract**: ``{"identities": [{"identity": ..., "key": "<hex>", "role": "robot"|"operator"}],
"host": ..., "dtls_port": ...}`` (host and port when known). Knows nothing of boards or NVS.
The file is staged before the board is touched and put in place only after the board verified.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from provisioning.errors import CredentialsFileError

Role = Literal["robot", "operator"]
FILE_MODE = 0o600
FORMAT_VERSION = 1


@dataclass(frozen=True)
class CredentialEntry:
    identity: str
    key: bytes = field(repr=False)
    role: Role

    def to_json(self) -> dict[str, str]:
        return {"identity": self.identity, "key": self.key.hex(), "role": self.role}


@dataclass(frozen=True)
class Credentials:
    identities: tuple[CredentialEntry, ...]
    host: str | None = None
    dtls_port: int | None = None
    mac: str | None = None

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "format": FORMAT_VERSION,
            "identities": [e.to_json() for e in self.identities],
        }
        if self.mac is not None:
            doc["mac"] = self.mac
        if self.host is not None:
            doc["host"] = self.host
        if self.dtls_port is not None:
            doc["dtls_port"] = self.dtls_port
        return doc

    def render(self) -> bytes:
        return (json.dumps(self.to_json(), indent=2) + "\n").encode("utf-8")

    @property
    def robot(self) -> CredentialEntry | None:
        return next((e for e in self.identities if e.role == "robot"), None)

    def psk_store(self) -> dict[str, bytes]:
        return {e.identity: e.key for e in self.identities}


def parse_credentials(doc: object, source: str = "credentials file") -> Credentials:
    if not isinstance(doc, dict) or not isinstance(doc.get("identities"), list):
        raise CredentialsFileError(f"{source} has no 'identities' list: not a credentials file")
    entries: list[CredentialEntry] = []
    for i, item in enumerate(doc["identities"]):
        if not isinstance(item, dict):
            raise CredentialsFileError(f"{source}: identities[{i}] is not an object")
        identity, key_hex, role = item.get("identity"), item.get("key"), item.get("role")
        if not isinstance(identity, str) or not identity:
            raise CredentialsFileError(f"{source}: identities[{i}] has no identity string")
        if role not in ("robot", "operator"):
            raise CredentialsFileError(
                f"{source}: identities[{i}] role must be 'robot' or 'operator'"
            )
        try:
            key = bytes.fromhex(key_hex) if isinstance(key_hex, str) else b""
        except ValueError:
            key = b""
        if not key:
            raise CredentialsFileError(
                f"{source}: identities[{i}] ({identity}) has no hex key: re-export it"
            )
        entries.append(CredentialEntry(identity, key, role))
    host = doc.get("host")
    port = doc.get("dtls_port")
    mac = doc.get("mac")
    return Credentials(
        identities=tuple(entries),
        host=host if isinstance(host, str) else None,
        dtls_port=port if isinstance(port, int) and not isinstance(port, bool) else None,
        mac=mac if isinstance(mac, str) else None,
    )


def load_credentials(path: str | os.PathLike[str]) -> Credentials:
    """Read a credentials file (what the DTLS client and the console call)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CredentialsFileError(f"cannot read {p}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CredentialsFileError(f"{p} is not JSON: not a credentials file") from None
    return parse_credentials(doc, source=str(p))


def check_target(path: Path, force: bool) -> None:
    """Refuse early (before the board is touched) when the file would be overwritten."""
    if path.is_dir():
        raise CredentialsFileError(f"--credentials-out {path} is a directory: give a file name")
    if path.exists() and not force:
        raise CredentialsFileError(
            f"--credentials-out {path} already exists: choose another name or add --force"
        )
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise CredentialsFileError(
            f"the folder of --credentials-out {path} does not exist: create it first"
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CredentialsFileError(f"cannot write into {parent}: check its permissions")


def _create_exclusive(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
    try:
        # The umask can only remove bits, but a pre-set ACL default could add some: pin it.
        os.fchmod(fd, FILE_MODE)
        view = memoryview(data)
        while view:
            written = os.write(fd, view)
            view = view[written:]
        os.fsync(fd)
    finally:
        os.close(fd)


class StagedCredentials:
    """A fully written temporary file beside the target, put in place by :meth:`commit`.

    Staging first means a full disk or a read-only folder is found before the board is
    flashed, and the final name appears complete (never half-written) or not at all.
    """

    def __init__(self, path: Path, credentials: Credentials, force: bool) -> None:
        check_target(path, force)
        self.path = path
        self.force = force
        self._tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            _create_exclusive(self._tmp, credentials.render())
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._tmp.unlink()
            raise CredentialsFileError(
                f"cannot create {self._tmp}: {exc.strerror or exc}"
            ) from None
        self._done = False

    def commit(self) -> Path:
        if self._done:
            return self.path
        try:
            if self.force:
                os.replace(self._tmp, self.path)
            else:
                try:
                    # link() refuses an existing target: an atomic "create, never overwrite".
                    os.link(self._tmp, self.path)
                except OSError as exc:
                    if exc.errno == errno.EEXIST:
                        raise CredentialsFileError(
                            f"--credentials-out {self.path} appeared while provisioning: "
                            f"the credentials are kept in {self._tmp}; move them by hand"
                        ) from None
                    if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EXDEV):
                        raise
                    _create_exclusive(self.path, self._tmp.read_bytes())
                self._tmp.unlink()
        except OSError as exc:
            raise CredentialsFileError(
                f"cannot write {self.path}: {exc.strerror or exc}; the credentials are kept "
                f"in {self._tmp}"
            ) from None
        self._done = True
        return self.path

    def discard(self) -> None:
        if not self._done:
            with contextlib.suppress(OSError):
                self._tmp.unlink()
            self._done = True


def write_credentials(path: Path, credentials: Credentials, force: bool = False) -> Path:
    """Create the file in one step (offline use: ``--dry-run``)."""
    return StagedCredentials(path, credentials, force).commit()
