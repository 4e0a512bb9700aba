"""The bench's second firmware build: flash the plaintext image, and the production one back.

A bench holds two app images (rig.firmware_image): the production build and one built with
CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y. The plaintext tests need the second one and a board with
no allow-list (with one, plaintext peers are always NOT_OPERATOR: docs/control-protocol.md),
so :class:`PlaintextBuild` does what a technician would with esptool on the ROM port: save the
NVS partition, flash the plaintext image and erase NVS, reset; afterwards flash the production
image and the saved NVS back (verified by the loader's MD5) and reset, so the run's
credentials hold again. The saved NVS (the board's keys) stays in this process's memory only.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from esptool.util import FatalError

from firmware_ref.partitions import (
    PARTITION_TABLE_MAX_LEN,
    PARTITION_TABLE_OFFSET,
    TYPE_APP,
    PartitionError,
    read_partition_table,
)
from provisioning.errors import BoardError
from provisioning.flasher import EsptoolBoard
from rig.errors import UserError
from rig.firmware_image import ImageError, parse_app_image


class BenchImageError(UserError):
    """A bench image is missing or wrong, or flashing it through the ROM port failed."""


def load_image(path: Path, plaintext: bool) -> bytes:
    """An image file the bench holds, checked as the bootloader would and for the option it
    must (or must not) have."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BenchImageError(f"cannot read the bench image {path}: {exc.strerror}") from None
    try:
        app = parse_app_image(data)
    except ImageError as exc:
        raise BenchImageError(f"bench image {path}: {exc}") from None
    if app.config.allow_plaintext_ctrl != plaintext:
        want = "with" if plaintext else "without"
        raise BenchImageError(f"bench image {path} is not built {want} "
                              "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y")
    return data


class PlaintextBuild:
    """Swap the board on ``rom`` to the plaintext build (:meth:`flash`) and back
    (:meth:`restore`)."""

    def __init__(self, rom: str, plain_image: Path, prod_image: Path) -> None:
        self.rom = rom
        self.plain = load_image(plain_image, plaintext=True)
        self.production = load_image(prod_image, plaintext=False)
        self._nvs: tuple[int, bytes] | None = None
        self._app_offset = 0

    def _board(self) -> EsptoolBoard:
        # an emulator's socket:// port needs no reset line; a USB board is put in download
        # mode by esptool's DTR/RTS sequence
        before = "no-reset" if self.rom.startswith(("socket://", "rfc2217://")) else "default-reset"
        return EsptoolBoard(self.rom, before=before, after="hard-reset")

    def _write(self, board: EsptoolBoard, offset: int, data: bytes, what: str) -> None:
        board.write_flash(offset, data)
        if board.flash_md5(offset, len(data)) != hashlib.md5(data).hexdigest():
            raise BenchImageError(f"{what} at 0x{offset:x} did not verify (MD5 differs)")

    def flash(self) -> None:
        """Save NVS, write the plaintext image and an erased NVS, reset into the new build."""
        try:
            with self._board() as board:
                table = read_partition_table(
                    board.read_flash(PARTITION_TABLE_OFFSET, PARTITION_TABLE_MAX_LEN))
                app = table.find(TYPE_APP)
                nvs = table.find("data", "nvs")
                self._app_offset = app.offset
                self._nvs = (nvs.offset, board.read_flash(nvs.offset, nvs.size))
                self._write(board, app.offset, self.plain, "the plaintext image")
                self._write(board, nvs.offset, b"\xff" * nvs.size, "the erased NVS")
        except (BoardError, PartitionError, FatalError, OSError) as exc:
            raise BenchImageError(f"flashing the plaintext build through {self.rom}: "
                                  f"{exc}") from None

    def restore(self) -> None:
        """The production image and the saved NVS back, then a reset into them."""
        if self._nvs is None:
            return  # flash() never read the board: nothing was changed
        offset, saved = self._nvs
        try:
            with self._board() as board:
                self._write(board, self._app_offset, self.production, "the production image")
                self._write(board, offset, saved, "the saved NVS")
        except (BoardError, FatalError, OSError) as exc:
            raise BenchImageError(f"restoring the production build through {self.rom}: {exc}; "
                                  "flash it by hand (esptool write-flash 0x10000 <image>) and "
                                  "re-provision the board") from None
        self._nvs = None
