"""Reads a whole NVS partition image into typed values with the firmware's own NVS port.

The one place provisioning touches ``firmware_ref.nvs``; it turns that port's errors into
:class:`provisioning.errors.ImageBuildError` and knows nothing of boards or files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

from firmware_ref.hal import FlashError
from firmware_ref.nvs.errors import NvsError, NvsNotFound
from firmware_ref.nvs.storage import Nvs
from provisioning.errors import ImageBuildError
from rig.sim.flash import MemoryFlash

if TYPE_CHECKING:
    from provisioning.image import Layout, NvsType


def read_entries(partition_image: bytes) -> Layout:
    from provisioning.image import NvsValue

    if not partition_image or len(partition_image) % MemoryFlash.SECTOR_SIZE:
        raise ImageBuildError(
            f"{len(partition_image)} bytes is not a whole number of 4096-byte NVS pages"
        )
    # A private copy: loading repairs (erases) what a power cut left, and the caller's
    # bytes must stay exactly what was read from the board.
    flash = MemoryFlash(len(partition_image), partition_image)
    try:
        nvs = Nvs(flash, read_only=True)
        layout: Layout = {}
        for info in nvs.entries():
            try:
                _, value = nvs.get(info.namespace, info.key)
            except NvsNotFound:
                # A damaged item (bad data CRC) is erased on read, as on the device: it is
                # simply not in the store any more.
                continue
            layout.setdefault(info.namespace, {})[info.key] = NvsValue(
                cast("NvsType", info.type), value
            )
    except (NvsError, FlashError) as exc:
        raise ImageBuildError(f"not a readable NVS partition: {exc}") from None
    return layout
