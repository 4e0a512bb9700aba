"""Where provision-keys keeps secrets nobody named a path for: outside any working tree.

``$PROVISION_KEYS_HOME``, else ``$XDG_DATA_HOME/provision-keys``, else
``~/.local/share/provision-keys``; created 0700, and refused when other users can read it
(a credentials file there holds PSKs).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from provisioning.errors import ValidationError

HOME_ENV = "PROVISION_KEYS_HOME"


def secrets_root() -> Path:
    """Where the private folder is (nothing is created)."""
    override = os.environ.get(HOME_ENV)
    if override:
        return Path(override).expanduser()
    data = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data).expanduser() / "provision-keys"


def secrets_dir() -> Path:
    """The private folder (made 0700 if missing); raises when it is open to other users."""
    root = secrets_root()
    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        mode = root.stat().st_mode
    except OSError as exc:
        raise ValidationError(f"cannot create {root} for the credentials: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValidationError(
            f"{root} is open to other users (mode {stat.S_IMODE(mode):04o}); "
            f"chmod 700 it or give --credentials-out"
        )
    return root


def default_credentials(identity: str) -> Path:
    return secrets_dir() / f"{identity}.json"


def saved_credentials(identity: str) -> Path | None:
    """The credentials provision-keys saved by default for ``identity``, if there are any."""
    path = secrets_root() / f"{identity}.json"
    return path if path.is_file() else None


def default_image(identity: str) -> Path:
    return secrets_dir() / f"{identity}-nvs.bin"
