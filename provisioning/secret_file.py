"""Files that hold secrets (NVS images, key partitions): created 0600, written whole to a
temporary name beside the target, then renamed over it, so a reader never sees half a file
and no other user ever can."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from provisioning.errors import ProvisioningError


def write_secret(path: Path, data: bytes) -> None:
    """Create or replace ``path`` with ``data`` (0600, fsynced, then renamed)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.fchmod(fd, 0o600)  # whatever the umask said
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ProvisioningError(f"cannot write {path}: {exc.strerror or exc}") from None
