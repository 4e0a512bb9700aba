"""Reads a whole NVS partition image into typed values with the firmware's own NVS port.

The one place provisioning touches ``firmware_ref.nvs``; it turns that port's errors into
:class:`provisioning.errors.ImageBuildError` and knows nothing of boards or files. It hands
back plain ``(namespace, key, type, value)`` rows: :mod:`provisioning.image` builds its typed
layout from them, so the two modules do not import each other.
"""

from __future__ import annotations

from firmware_ref.hal import FlashError
from firmware_ref.nvs.errors import NvsError, NvsNotFound
from firmware_ref.nvs.image import BufferFlash
from firmware_ref.nvs.storage import Nvs
from provisioning.errors import ImageBuildError

Entry = tuple[str, str, str, int | str | bytes]
"""(namespace, key, NVS type name, value), in the store's order."""


def read_entries(partition_image: bytes) -> list[Entry]:
    if not partition_image or len(partition_image) % BufferFlash.SECTOR_SIZE:
        raise ImageBuildError(
            f"{len(partition_image)} bytes is not a whole number of 4096-byte NVS pages"
        )
    # A private copy: loading repairs (erases) what a power cut left, and the caller's
    # bytes must stay exactly what was read from the board.
    flash = BufferFlash(partition_image)
    try:
        nvs = Nvs(flash, read_only=True)
        entries: list[Entry] = []
        for info in nvs.entries():
            try:
                _, value = nvs.get(info.namespace, info.key)
            except NvsNotFound:
                # A damaged item (bad data CRC) is erased on read, as on the device: it is
                # simply not in the store any more.
                continue
            entries.append((info.namespace, info.key, info.type, value))
    except (NvsError, FlashError) as exc:
        raise ImageBuildError(f"not a readable NVS partition: {exc}") from None
    return entries
