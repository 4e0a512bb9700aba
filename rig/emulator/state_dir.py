"""The emulator's state directory: the board's flash image and its eFuse MAC.

Everything a real board keeps across power cycles lives here, so an emulator restarted on
the same directory is the same board; it knows nothing of what the flash contains.
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from provisioning.identity import MacAddress
from rig.errors import UserError

# Espressif's OUI, so emulated boards look like ESP32-S3 parts to tools that check vendors.
_ESPRESSIF_OUI = bytes.fromhex("7CDFA1")


class StateDirError(UserError):
    """The state directory cannot be used (not writable, or its board file is damaged)."""


class StateDir:
    FLASH_FILE = "flash.bin"
    BOARD_FILE = "board.json"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StateDirError(
                f"cannot create state directory {self.path}: {exc.strerror}"
            ) from None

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
                self.board_path.write_text(json.dumps(board, indent=2) + "\n")
            except OSError as exc:
                raise StateDirError(
                    f"cannot write {self.board_path}: {exc.strerror}; give a writable --state-dir"
                ) from None
        return mac
