"""The ESP32-S3 ROM serial loader (and esptool's flasher stub) emulated over the board's
flash, so the unmodified esptool can flash the emulator; no firmware logic lives here.

Layers: :mod:`~rig.rom.slip` (framing) and :mod:`~rig.rom.protocol` (sans-I/O loader) over
:mod:`~rig.rom.chip` (eFuse, SPI1, RAM); :mod:`~rig.rom.server` puts one on a TCP port or a
pty; :mod:`~rig.rom.flashfile` opens the flash file ``rig rom-server`` serves.
"""

from rig.rom.chip import EfuseBlock, jedec_id_for
from rig.rom.flashfile import FlashFileError, open_flash_file
from rig.rom.protocol import (
    BaudRateChanged,
    CommandFailed,
    Event,
    Failure,
    FlashErased,
    FlashWritten,
    ProtocolError,
    RamCodeStarted,
    Reset,
    RomLoader,
    RunUserCode,
    StubStarted,
)
from rig.rom.server import RomServer, esptool_stub_entries, is_reboot

__all__ = [
    "BaudRateChanged",
    "CommandFailed",
    "EfuseBlock",
    "Event",
    "Failure",
    "FlashErased",
    "FlashFileError",
    "FlashWritten",
    "ProtocolError",
    "RamCodeStarted",
    "Reset",
    "RomLoader",
    "RomServer",
    "RunUserCode",
    "StubStarted",
    "esptool_stub_entries",
    "is_reboot",
    "jedec_id_for",
    "open_flash_file",
]
