"""Emulated SPI NOR flash: erase-before-write semantics, with power-cut injection.

A write can only clear bits (new = old AND data); an erase sets whole 4096-byte sectors to
0xFF. ``fail_after(n)`` models a power cut the way ESP-IDF's host tests do: a budget spent
per 32-bit word written and per sector erased; the operation that runs it out applies only
what was left and raises :class:`PowerCut`.
"""

from __future__ import annotations

import mmap
import os
import stat
from pathlib import Path

from firmware_ref.hal import FlashError

SECTOR_SIZE = 4096
DEFAULT_SIZE = 4 * 1024 * 1024


class PowerCut(FlashError):
    """Power was lost during a flash operation (only part of it reached the chip)."""


class _FlashBase:
    SECTOR_SIZE = SECTOR_SIZE

    def __init__(self, buffer: bytearray | mmap.mmap) -> None:
        self._buf = buffer
        self._budget: int | None = None
        self.words_written = 0
        self.sectors_erased = 0

    @property
    def size(self) -> int:
        return len(self._buf)

    def fail_after(self, operations: int | None) -> None:
        """Cut power after ``operations`` more word writes / sector erases (None: never)."""
        self._budget = operations

    def _check_range(self, offset: int, length: int) -> None:
        if offset < 0 or length < 0 or offset + length > self.size:
            raise FlashError(
                f"flash access 0x{offset:x}+0x{length:x} is outside the {self.size:#x}-byte chip"
            )

    def _spend(self) -> bool:
        """Spend one operation; False when power is already gone."""
        if self._budget is None:
            return True
        if self._budget <= 0:
            return False
        self._budget -= 1
        return True

    def read(self, offset: int, length: int) -> bytes:
        self._check_range(offset, length)
        return bytes(self._buf[offset : offset + length])

    def write(self, offset: int, data: bytes) -> None:
        self._check_range(offset, len(data))
        # Word by word so a power cut lands between 32-bit writes, as on the SPI bus.
        for start in range(0, len(data), 4):
            if not self._spend():
                raise PowerCut(f"power cut while writing flash at 0x{offset + start:x}")
            at = offset + start
            chunk = data[start : start + 4]
            old = self._buf[at : at + len(chunk)]
            self._buf[at : at + len(chunk)] = bytes(a & b for a, b in zip(old, chunk, strict=True))
            self.words_written += 1

    def erase(self, offset: int, length: int) -> None:
        if offset % SECTOR_SIZE or length % SECTOR_SIZE:
            raise FlashError(
                f"erase 0x{offset:x}+0x{length:x} is not aligned to {SECTOR_SIZE}-byte sectors"
            )
        self._check_range(offset, length)
        for sector in range(offset, offset + length, SECTOR_SIZE):
            if not self._spend():
                raise PowerCut(f"power cut while erasing flash sector 0x{sector:x}")
            self._buf[sector : sector + SECTOR_SIZE] = b"\xff" * SECTOR_SIZE
            self.sectors_erased += 1


class MemoryFlash(_FlashBase):
    """Flash held in memory (tests, fuzzing)."""

    def __init__(self, size: int = DEFAULT_SIZE, contents: bytes | None = None) -> None:
        if size % SECTOR_SIZE:
            raise ValueError(f"flash size must be a multiple of {SECTOR_SIZE}")
        buf = bytearray(b"\xff" * size)
        if contents is not None:
            buf[: len(contents)] = contents
        super().__init__(buf)

    def snapshot(self) -> bytes:
        return bytes(self._buf)


class FileFlash(_FlashBase):
    """Flash backed by a file in the emulator's state directory, so NVS survives power cycles.

    The file is memory-mapped; :meth:`flush` (and :meth:`close`) push it to disk. It holds
    the board's keys in the clear: created 0600, and an existing one readable by others is
    made 0600 when opened.
    """

    FILE_MODE = 0o600

    def __init__(self, path: str | os.PathLike[str], size: int = DEFAULT_SIZE) -> None:
        self.path = Path(path)
        if not self.path.exists():
            if size % SECTOR_SIZE:
                raise ValueError(f"flash size must be a multiple of {SECTOR_SIZE}")
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, self.FILE_MODE)
            with os.fdopen(fd, "wb") as f:
                f.write(b"\xff" * size)
        actual = self.path.stat().st_size
        if actual == 0 or actual % SECTOR_SIZE:
            raise FlashError(
                f"{self.path} is {actual} bytes, not a whole number of {SECTOR_SIZE}-byte "
                "sectors: not a flash image"
            )
        self._file = self.path.open("r+b")
        st = os.fstat(self._file.fileno())
        if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) & ~self.FILE_MODE:
            os.fchmod(self._file.fileno(), stat.S_IMODE(st.st_mode) & self.FILE_MODE)
        super().__init__(mmap.mmap(self._file.fileno(), 0))

    @property
    def created_blank(self) -> bool:
        return all(b == 0xFF for b in self._buf[: SECTOR_SIZE * 16])

    def flush(self) -> None:
        assert isinstance(self._buf, mmap.mmap)
        self._buf.flush()

    def close(self) -> None:
        assert isinstance(self._buf, mmap.mmap)
        if not self._buf.closed:
            self._buf.flush()
            self._buf.close()
        self._file.close()
