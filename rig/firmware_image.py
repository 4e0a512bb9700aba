"""ESP32-S3 application images that carry the reference port's firmware options.

A real bench holds firmware builds as esptool app images (what ``idf.py build`` leaves in
``build/<project>.bin``) and flashes them to the app partition; the emulator boots whatever
is there, as the ROM bootloader does. The image is the real format, written and parsed with
esptool's own classes (``esptool.bin_image``): a 24-byte header (magic 0xE9, segment count,
SPI mode, entry point, the extended header with chip id 9 for the ESP32-S3), its segments,
the XOR checksum padded to 16 bytes and the SHA-256 of everything before it.

The first segment is DROM at 0x3C000020, as ESP-IDF lays it out: it starts with the 256-byte
``esp_app_desc_t`` (magic 0xABCD5432, version, project name, build time, IDF version), and
right after it this project's firmware options as an sdkconfig text (``RIGSDKC1``, a
little-endian u32 length, the text): the build-time options a real image has compiled in.
Only the firmware port's own options (``CONFIG_ROBOT_*``, every one of them) are embedded;
Wi-Fi credentials never are (docs/emulator.md).
"""

from __future__ import annotations

import functools
import hashlib
import struct
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from esptool.bin_image import ESP32S3FirmwareImage, ImageSegment, LoadFirmwareImage
from esptool.util import FatalError

from firmware_ref.config import ConfigError, FirmwareConfig
from firmware_ref.firmware import FIRMWARE_VERSION
from firmware_ref.hal import US_PER_MS, US_PER_S, Flash, FlashError
from firmware_ref.partitions import TYPE_APP, Partition, PartitionError, find_partition
from rig.errors import UserError

CHIP = "esp32s3"
IMAGE_MAGIC = 0xE9
APP_DESC_MAGIC = 0xABCD5432
DROM_ADDRESS = 0x3C000020  # first DROM segment: header (0x18) + segment header (8) in
ENTRY_POINT = 0x40378000  # IRAM, where ESP-IDF's call_start_cpu0 lives on the S3
PROJECT_NAME = "robot"
IDF_VERSION = "v5.4"
SDKCONFIG_MAGIC = b"RIGSDKC1"
# esp_app_desc_t (ESP-IDF components/esp_app_format/include/esp_app_desc.h), 256 bytes
_APP_DESC = struct.Struct("<II8s32s32s16s16s32s32sHHB3s72s")
_BLOB_HEADER = struct.Struct("<8sI")
MAX_IMAGE_SIZE = 0x100000  # the default table's factory partition


class ImageError(UserError):
    """An app image is not a valid ESP32-S3 image of this firmware (bad magic, checksum,
    digest, missing app descriptor or options)."""


@dataclass(frozen=True)
class AppImage:
    """What the bootloader and the app read from a valid image."""

    project_name: str
    version: str
    sdkconfig: str
    sha256: bytes  # the digest appended to the image (esptool's "Validation hash")
    size: int  # bytes, digest included

    @property
    def config(self) -> FirmwareConfig:
        try:
            return FirmwareConfig.from_sdkconfig_text(self.sdkconfig)
        except ConfigError as exc:
            raise ImageError(f"the image's embedded sdkconfig is not valid: {exc}") from None

    def describe(self) -> str:
        plain = "plaintext control ON" if self.config.allow_plaintext_ctrl else "plaintext off"
        return (f"{self.project_name} {self.version} ({plain}; sha256 "
                f"{self.sha256.hex()[:16]}, {self.size} bytes)")


def _c_string(text: str, size: int) -> bytes:
    raw = text.encode()
    if len(raw) >= size:
        raise ImageError(f"{text!r} does not fit esp_app_desc_t's {size}-byte field")
    return raw.ljust(size, b"\x00")


def _app_desc(project: str, version: str, sdkconfig: str) -> bytes:
    return _APP_DESC.pack(
        APP_DESC_MAGIC, 0, b"\x00" * 8,
        _c_string(version, 32), _c_string(project, 32),
        # build time/date are fixed so one sdkconfig always gives the same image (reproducible)
        _c_string("00:00:00", 16), _c_string("Jan  1 2026", 16), _c_string(IDF_VERSION, 32),
        hashlib.sha256(sdkconfig.encode()).digest(),  # app_elf_sha256: of what it was built from
        0, 0xFFFF, 16, b"\x00" * 3, b"\x00" * 72,
    )


def build_app_image(config: FirmwareConfig, version: str = FIRMWARE_VERSION,
                    project: str = PROJECT_NAME) -> bytes:
    """The app image of the firmware built with ``config`` (bytes to write at the app
    partition's offset)."""
    text = sdkconfig_text(config)
    blob = text.encode()
    drom = _app_desc(project, version, text) + _BLOB_HEADER.pack(SDKCONFIG_MAGIC, len(blob)) + blob
    image = ESP32S3FirmwareImage()
    image.entrypoint = ENTRY_POINT
    image.flash_mode = 2  # DIO, ESP-IDF's default
    image.segments = [ImageSegment(DROM_ADDRESS, drom)]
    data = image.save(None)
    assert data is not None
    return bytes(data)


def parse_app_image(data: bytes) -> AppImage:
    """Check ``data`` (an image, possibly followed by the rest of its partition) as the ROM
    bootloader does, then read its app descriptor and options; :class:`ImageError` if any
    check fails."""
    if not data or data[0] != IMAGE_MAGIC:
        first = f"0x{data[0]:02x}" if data else "nothing"
        raise ImageError(f"invalid image header: magic byte {first}, expected 0xe9 "
                         "(no app flashed, or not an app image)")
    try:
        image: Any = LoadFirmwareImage(CHIP, bytes(data))
    except (FatalError, struct.error, ValueError, IndexError) as exc:
        raise ImageError(f"cannot read the app image: {exc}") from None
    if image.chip_id != ESP32S3FirmwareImage.ROM_LOADER.IMAGE_CHIP_ID:
        raise ImageError(f"the image is for chip id {image.chip_id}, not an ESP32-S3 (9)")
    if image.checksum != image.calculate_checksum():
        raise ImageError(f"image checksum 0x{image.checksum:02x} does not match its segments "
                         f"(0x{image.calculate_checksum():02x}): the image is corrupt")
    if not image.append_digest or image.stored_digest != image.calc_digest:
        raise ImageError("image SHA-256 does not match its contents: the image is corrupt")
    if not image.segments or image.segments[0].addr != DROM_ADDRESS:
        raise ImageError("the image's first segment is not DROM at 0x3c000020: no app "
                         "descriptor")
    drom = bytes(image.segments[0].data)
    if len(drom) < _APP_DESC.size + _BLOB_HEADER.size:
        raise ImageError("the image's first segment is too short for esp_app_desc_t")
    desc = _APP_DESC.unpack_from(drom)
    if desc[0] != APP_DESC_MAGIC:
        raise ImageError(f"app descriptor magic 0x{desc[0]:08x}, expected 0xabcd5432")
    magic, length = _BLOB_HEADER.unpack_from(drom, _APP_DESC.size)
    start = _APP_DESC.size + _BLOB_HEADER.size
    if magic != SDKCONFIG_MAGIC or start + length > len(drom):
        raise ImageError("the image carries no firmware options (RIGSDKC1 blob): not an "
                         "image of this firmware")
    try:
        text = drom[start : start + length].decode()
    except UnicodeDecodeError:
        raise ImageError("the image's embedded sdkconfig is not text") from None
    found = AppImage(
        project_name=desc[4].split(b"\x00", 1)[0].decode(errors="replace"),
        version=desc[3].split(b"\x00", 1)[0].decode(errors="replace"),
        sdkconfig=text, sha256=bytes(image.stored_digest), size=int(image.data_length) + 32,
    )
    found.config  # noqa: B018 -- an image whose options do not parse is refused here
    return found


# -- options <-> sdkconfig text ---------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _kconfig_names() -> dict[str, tuple[str, int]]:
    """FirmwareConfig field -> (its firmware_ref/Kconfig option, the scale from_sdkconfig
    applies), for the fields Kconfig names."""
    from rig.sdkconfig import load_options

    known = {f.name for f in fields(FirmwareConfig)}
    out: dict[str, tuple[str, int]] = {}
    for key in load_options(None):
        if not key.startswith("ROBOT_"):
            continue
        name = key[len("ROBOT_"):].lower()
        if name.endswith("_ms") and name[:-3] + "_us" in known:
            out[name[:-3] + "_us"] = (key, US_PER_MS)
        elif name.endswith("_s") and name[:-2] + "_us" in known:
            out[name[:-2] + "_us"] = (key, US_PER_S)
        elif name in known:
            out[name] = (key, 1)
    return out


def sdkconfig_text(config: FirmwareConfig) -> str:
    """Every option of ``config`` as sdkconfig lines: under its Kconfig name where it has one
    (and the value is a whole number of its unit), else as CONFIG_ROBOT_<FIELD>, so
    ``FirmwareConfig.from_sdkconfig_text`` gives ``config`` back exactly."""
    names = _kconfig_names()
    lines = ["# firmware options of this build (rig image build)"]
    for f in fields(FirmwareConfig):
        value = getattr(config, f.name)
        key, scale = names.get(f.name, (f"ROBOT_{f.name.upper()}", 1))
        if isinstance(value, bool):
            lines.append(f"CONFIG_{key}=y" if value else f"# CONFIG_{key} is not set")
            continue
        if isinstance(value, int) and value % scale:
            key, scale = f"ROBOT_{f.name.upper()}", 1
        shown = value // scale if isinstance(value, int) else repr(float(value))
        lines.append(f"CONFIG_{key}={shown}")
    return "\n".join(lines) + "\n"


def config_from_options(options: Mapping[str, Any]) -> FirmwareConfig:
    try:
        return FirmwareConfig.from_sdkconfig(options)
    except ConfigError as exc:
        raise ImageError(str(exc)) from None


# -- the app partition ------------------------------------------------------------------------

def app_partition(flash: Flash) -> Partition:
    """The partition the bootloader boots: the table's first app partition (factory)."""
    try:
        return find_partition(flash, TYPE_APP)
    except PartitionError as exc:
        raise ImageError(f"no app partition to boot: {exc}") from None


def write_app_image(flash: Flash, data: bytes) -> Partition:
    """Erase what ``data`` spans of the app partition and write it there (as esptool
    write-flash does)."""
    part = app_partition(flash)
    if len(data) > part.size:
        raise ImageError(f"the image is {len(data)} bytes, larger than the {part.label} "
                         f"partition ({part.size:#x})")
    span = -(-len(data) // flash.SECTOR_SIZE) * flash.SECTOR_SIZE
    try:
        flash.erase(part.offset, span)
        flash.write(part.offset, data)
    except FlashError as exc:
        raise ImageError(f"cannot write the app image: {exc}") from None
    return part


def read_app_image(flash: Flash) -> AppImage:
    """Parse the image in the app partition (what the ROM bootloader checks at every boot)."""
    part = app_partition(flash)
    try:
        head = flash.read(part.offset, min(part.size, MAX_IMAGE_SIZE))
    except FlashError as exc:
        raise ImageError(f"cannot read the app partition: {exc}") from None
    return parse_app_image(head)
