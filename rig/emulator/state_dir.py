"""The emulator's state directory: the board's flash image and its eFuse MAC.

Everything a real board keeps across power cycles lives here, so an emulator restarted on
the same directory is the same board; it knows nothing of what the flash contains. The flash
holds the board's PSKs in the clear, so the directory is 0700 and its files 0600 (modes of an
older, looser directory are tightened on start). One emulator at a time: :meth:`lock` holds
an flock on ``DIR/lock`` for the process's lifetime.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import secrets
import stat
from pathlib import Path

from provisioning.identity import MacAddress
from rig.errors import UserError

# Espressif's OUI, so emulated boards look like ESP32-S3 parts to tools that check vendors.
_ESPRESSIF_OUI = bytes.fromhex("7CDFA1")


class StateDirError(UserError):
    """The state directory cannot be used (not writable, or its board file is damaged)."""


DIR_MODE = 0o700
FILE_MODE = 0o600


def tighten_mode(path: Path, mode: int) -> None:
    """Take group and other permissions off ``path`` (ours); leave anyone else's alone."""
    with contextlib.suppress(OSError):
        st = path.stat()
        if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) & ~mode:
            path.chmod(stat.S_IMODE(st.st_mode) & mode)


class StateDir:
    FLASH_FILE = "flash.bin"
    BOARD_FILE = "board.json"
    LOCK_FILE = "lock"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock_fd: int | None = None
        try:
            self.path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
        except OSError as exc:
            raise StateDirError(
                f"cannot create state directory {self.path}: {exc.strerror}"
            ) from None
        tighten_mode(self.path, DIR_MODE)
        for name in (self.FLASH_FILE, self.BOARD_FILE, self.LOCK_FILE):
            tighten_mode(self.path / name, FILE_MODE)

    @property
    def lock_path(self) -> Path:
        return self.path / self.LOCK_FILE

    def lock(self) -> None:
        """Make this process the directory's only emulator (until :meth:`unlock` or exit).

        Two emulators on one flash file would each keep their own NVS cache and overwrite
        the other's writes; the second one is refused, naming the first one's PID."""
        if self._lock_fd is not None:
            return
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, FILE_MODE)
        except OSError as exc:
            raise StateDirError(f"cannot create {self.lock_path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = ""
            with contextlib.suppress(OSError, ValueError):
                holder = os.pread(fd, 32, 0).decode("ascii").strip()
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StateDirError(f"cannot lock {self.lock_path}: {exc.strerror}") from None
            who = f"PID {holder}" if holder.isdigit() else "another process"
            raise StateDirError(
                f"state directory {self.path} is in use by another emulator ({who}); stop "
                "it or give another --state-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        self._lock_fd = fd

    def unlock(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            os.close(fd)  # closing the descriptor releases the flock

    @property
    def flash_path(self) -> Path:
        return self.path / self.FLASH_FILE

    @property
    def board_path(self) -> Path:
        return self.path / self.BOARD_FILE

    def _read_board(self) -> dict[str, str]:
        if not self.board_path.exists():
            return {}
        try:
            data = json.loads(self.board_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StateDirError(
                f"{self.board_path} is damaged ({exc}); delete it to let the emulator choose a "
                "new MAC, or pass --mac"
            ) from None
        if not isinstance(data, dict):
            raise StateDirError(f"{self.board_path} is not a JSON object; delete it or pass --mac")
        return {str(k): str(v) for k, v in data.items()}

    def mac(self, requested: str | None = None) -> MacAddress:
        """The board's MAC: ``requested`` if given (and then remembered), else the one chosen
        the first time this directory was used."""
        board = self._read_board()
        if requested is not None:
            mac = MacAddress.parse(requested)
        elif "mac" in board:
            mac = MacAddress.parse(board["mac"])
        else:
            mac = MacAddress(_ESPRESSIF_OUI + secrets.token_bytes(3))
        if board.get("mac") != str(mac):
            board["mac"] = str(mac)
            try:
                fd = os.open(self.board_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
                with os.fdopen(fd, "w") as f:
                    f.write(json.dumps(board, indent=2) + "\n")
            except OSError as exc:
                raise StateDirError(
                    f"cannot write {self.board_path}: {exc.strerror}; give a writable --state-dir"
                ) from None
        return mac
