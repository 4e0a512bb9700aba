"""The board's flash as a file: created blank with ESP-IDF's default partition table at
0x8000 the first time, reopened as it is afterwards.

Knows the flash file and the partition-table codec; nothing about the loader or its port.
"""

from __future__ import annotations

import os
from pathlib import Path

from firmware_ref.hal import FlashError
from firmware_ref.partitions import DEFAULT_PARTITION_TABLE, PartitionError, write_partition_table
from rig.errors import UserError
from rig.sim.flash import DEFAULT_SIZE, FileFlash


class FlashFileError(UserError):
    """The flash file cannot be created, opened or used as an SPI NOR image."""


def open_flash_file(path: str | os.PathLike[str], size: int = DEFAULT_SIZE) -> FileFlash:
    """Open ``path`` as the board's flash; a missing file becomes ``size`` bytes of erased
    flash holding the default partition table (nvs at 0x9000, 0x6000 long)."""
    p = Path(path)
    created = not p.exists()
    if created and (size <= 0 or size & (size - 1)):
        raise FlashFileError(f"flash size {size:#x} is not a power of two: use 4 MB, 8 MB, ...")
    if p.exists() and not p.is_file():
        raise FlashFileError(f"{p} is not a regular file: give the path of a flash image")
    try:
        flash = FileFlash(p, size)
    except (OSError, ValueError) as exc:
        raise FlashFileError(f"cannot open flash file {p}: {exc}") from None
    actual = flash.size
    if actual & (actual - 1) or actual < 1024 * 1024:
        flash.close()
        raise FlashFileError(
            f"{p} is {actual} bytes; an SPI flash image is a power of two of 1 MB or more"
        )
    if created:
        try:
            write_partition_table(flash, DEFAULT_PARTITION_TABLE)
        except (FlashError, PartitionError) as exc:
            flash.close()
            p.unlink(missing_ok=True)
            raise FlashFileError(f"cannot write the partition table into {p}: {exc}") from None
        flash.flush()
    return flash
