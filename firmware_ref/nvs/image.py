"""Whole NVS partition images in memory: read one into a dict, or build one from a dict.

Both go through the port's own store (:class:`firmware_ref.nvs.storage.Nvs`) over a RAM
flash, so an image is read exactly as the firmware would read it at boot. No files, no CLI.
"""

from __future__ import annotations

from collections.abc import Mapping

from firmware_ref.hal import FlashError
from firmware_ref.nvs.errors import NvsCorrupt
from firmware_ref.nvs.format import PAGE_SIZE
from firmware_ref.nvs.storage import Nvs, NvsValue

NvsImage = dict[str, dict[str, tuple[str, NvsValue]]]
"""{namespace: {key: (type name, value)}}; type names as ``inspect --json`` prints them."""


class BufferFlash:
    """A RAM flash with NOR semantics (a write clears bits, an erase sets 0xFF)."""

    SECTOR_SIZE = PAGE_SIZE

    def __init__(self, contents: bytes | int) -> None:
        if isinstance(contents, int):
            self._buf = bytearray(b"\xff" * contents)
        else:
            self._buf = bytearray(contents)

    @property
    def size(self) -> int:
        return len(self._buf)

    def _check(self, offset: int, length: int) -> None:
        if offset < 0 or length < 0 or offset + length > len(self._buf):
            raise FlashError(f"access 0x{offset:x}+0x{length:x} is outside the image")

    def read(self, offset: int, length: int) -> bytes:
        self._check(offset, length)
        return bytes(self._buf[offset : offset + length])

    def write(self, offset: int, data: bytes) -> None:
        self._check(offset, len(data))
        old = int.from_bytes(self._buf[offset : offset + len(data)], "little")
        new = old & int.from_bytes(data, "little")
        self._buf[offset : offset + len(data)] = new.to_bytes(len(data), "little")

    def erase(self, offset: int, length: int) -> None:
        if offset % PAGE_SIZE or length % PAGE_SIZE:
            raise FlashError(f"erase 0x{offset:x}+0x{length:x} is not sector-aligned")
        self._check(offset, length)
        self._buf[offset : offset + length] = b"\xff" * length

    def snapshot(self) -> bytes:
        return bytes(self._buf)


def _check_size(size: int) -> None:
    if size <= 0 or size % PAGE_SIZE:
        raise NvsCorrupt(
            f"an NVS image of {size} bytes is not a whole number of {PAGE_SIZE}-byte pages: "
            "pass the NVS partition only (e.g. esptool read-flash 0x9000 0x6000)"
        )


def read_image(image: bytes) -> NvsImage:
    """Every namespace and key of a partition image, read (and repaired, on a copy) as at boot.

    Values that ESP-IDF would drop (failed data CRC, incomplete blobs) are left out.
    Namespaces with no keys appear as empty dicts.
    """
    _check_size(len(image))
    nvs = Nvs(BufferFlash(image), read_only=True)
    result: NvsImage = {name: {} for name in nvs.namespaces()}
    for info, value in nvs.items():
        result.setdefault(info.namespace, {})[info.key] = (info.type, value)
    return result


def build_image(values: Mapping[str, Mapping[str, tuple[str, NvsValue]]], size: int) -> bytes:
    """A partition image of ``size`` bytes holding ``values``, written by the port's writer.

    Namespaces and keys are written in the mapping's order, so the layout matches what
    Espressif's generator makes from a CSV listing them in the same order (docs/nvs-layout.md).
    """
    _check_size(size)
    flash = BufferFlash(size)
    nvs = Nvs(flash)
    for namespace, keys in values.items():
        for key, (type_name, value) in keys.items():
            nvs.set(namespace, key, type_name, value)
    return flash.snapshot()
