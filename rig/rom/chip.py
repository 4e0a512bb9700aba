"""The ESP32-S3 as its ROM loader exposes it to READ_REG/WRITE_REG: eFuse words, the SPI1
flash controller running user commands against the flash, RAM, and plain peripheral words.

Pure state, no protocol framing, sockets or threads; addresses and bit positions follow the
ESP32-S3 Technical Reference Manual (and esptool's targets/esp32s3.py, which reads them).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from firmware_ref.hal import Flash
from rig.sim import efuse as efc
from rig.sim.efuse import Efuses

IMAGE_CHIP_ID = 9  # what GET_SECURITY_INFO reports on an ESP32-S3

EFUSE_BASE = 0x60007000
EFUSE_END = 0x60007200
EFUSE_MAC_WORD0 = EFUSE_BASE + 0x044  # RD_MAC_SPI_SYS_0: MAC bytes 2..5
EFUSE_MAC_WORD1 = EFUSE_BASE + 0x048  # RD_MAC_SPI_SYS_1: MAC bytes 0..1 in bits 0..15
EFUSE_BLOCK1 = EFUSE_BASE + 0x044
EFUSE_BLOCK2 = EFUSE_BASE + 0x05C

SPI1_BASE = 0x60002000
SPI1_END = 0x60003000
SPI_CMD = 0x00
SPI_ADDR = 0x04
SPI_USR = 0x18
SPI_USR1 = 0x1C
SPI_USR2 = 0x20
SPI_MOSI_DLEN = 0x24
SPI_MISO_DLEN = 0x28
SPI_W0 = 0x58
SPI_W_COUNT = 16
SPI_CMD_USR = 1 << 18
SPI_USR_COMMAND = 1 << 31
SPI_USR_ADDR = 1 << 30
SPI_USR_MISO = 1 << 28
SPI_USR_MOSI = 1 << 27

RTC_CNTL_OPTION1 = 0x6000812C  # bit 0 forces download boot; esptool clears it to hard-reset
RTC_CNTL_WDTCONFIG0 = 0x60008098
RTC_CNTL_WDT_EN = 1 << 31

PERIPHERAL_START = 0x60000000
PERIPHERAL_END = 0x600D1000

# Internal SRAM as the ROM's MEM_* commands may load it (TRM "Internal Memory").
RAM_REGIONS: tuple[tuple[int, int, str], ...] = (
    (0x3FC88000, 0x3FD00000, "DRAM"),
    (0x40370000, 0x403E0000, "IRAM"),
    (0x600FE000, 0x60100000, "RTC_FAST"),
    (0x50000000, 0x50002000, "RTC_SLOW"),
)
ROM_REGIONS: tuple[tuple[int, int], ...] = ((0x40000000, 0x40060000), (0x3FF00000, 0x3FF20000))

WINBOND_ID = 0xEF
W25Q_MEMORY_TYPE = 0x40

SFDP_SIGNATURE = b"SFDP"


class RegisterAccessError(Exception):
    """READ_REG/WRITE_REG of an address where the ESP32-S3 has nothing mapped."""


@dataclass(frozen=True)
class EfuseBlock:
    """The read-only eFuse words esptool looks at: base MAC, chip revision, package, features.

    Secure boot and secure download mode read as blank. The key blocks, their purposes and
    read protection and SPI_BOOT_CRYPT_CNT come from :class:`rig.sim.efuse.Efuses` when the
    chip has one (flash encryption and the HMAC key of encrypted NVS).
    """

    mac: bytes
    chip_revision: tuple[int, int] = (0, 2)  # v0.2: the revision shipping in current modules
    block_version: tuple[int, int] = (1, 3)

    def __post_init__(self) -> None:
        if len(self.mac) != 6:
            raise ValueError(f"a MAC is 6 bytes, got {len(self.mac)}")
        major, minor = self.chip_revision
        if not (0 <= major <= 3 and 0 <= minor <= 15):
            raise ValueError(f"chip revision v{major}.{minor} does not fit the eFuse fields")

    def words(self) -> dict[int, int]:
        major, minor = self.chip_revision
        blk_major, blk_minor = self.block_version
        mac1, mac0 = struct.unpack(">II", b"\x00\x00" + self.mac)
        w: dict[int, int] = {EFUSE_MAC_WORD0: mac0, EFUSE_MAC_WORD1: mac1}
        # BLOCK1 word 3: WAFER_VERSION_MINOR_LO [18:20], PKG_VERSION [21:23] (0 = QFN56),
        # BLK_VERSION_MINOR [24:26], FLASH_CAP [27:29] (0 = no in-package flash).
        w[EFUSE_BLOCK1 + 12] = ((minor & 0x7) << 18) | ((blk_minor & 0x7) << 24)
        # BLOCK1 word 5: WAFER_VERSION_MINOR_HI [23], WAFER_VERSION_MAJOR [24:25].
        w[EFUSE_BLOCK1 + 20] = (((minor >> 3) & 0x1) << 23) | ((major & 0x3) << 24)
        # BLOCK2 word 4: BLK_VERSION_MAJOR [0:1].
        w[EFUSE_BLOCK2 + 16] = blk_major & 0x3
        return w


def jedec_id_for(size: int) -> int:
    """RDID answer of a Winbond W25Q-family chip of ``size`` bytes (capacity byte = log2)."""
    if size <= 0 or size & (size - 1):
        raise ValueError(f"flash size {size:#x} is not a power of two")
    return WINBOND_ID | (W25Q_MEMORY_TYPE << 8) | (size.bit_length() - 1) << 16


def sfdp_table(size: int) -> bytes:
    """A JESD216 SFDP area: header, one parameter header, and the basic flash parameter table.

    The table values are those of a W25Q-class quad SPI NOR chip; DWORD 2 carries the real
    density so a host that sizes the chip from SFDP gets the emulated size.
    """
    bfpt_offset = 0x30
    bfpt = [
        0xFFF920E5,  # 4 KiB erase (0x20), 3-byte addressing, fast-read modes
        size * 8 - 1,  # density in bits, minus one
        0x6B08EB44,
        0xBB423B08,
        0xFFFFFFFE,
        0xFF00FFFF,
        0xEB40FFFF,
        0x520F200C,  # sector types: 4 KiB / 0x20, 32 KiB / 0x52
        0xFF00D810,  # 64 KiB / 0xD8
    ]
    header = SFDP_SIGNATURE + bytes([0x06, 0x01, 0x00, 0xFF])
    param_header = bytes([0x00, 0x06, 0x01, len(bfpt)]) + bfpt_offset.to_bytes(3, "little")
    param_header += b"\xff"
    area = bytearray(b"\xff" * 0x100)
    area[0:8] = header
    area[8:16] = param_header
    area[bfpt_offset : bfpt_offset + 4 * len(bfpt)] = struct.pack(f"<{len(bfpt)}I", *bfpt)
    return bytes(area)


class SpiFlashChip:
    """The SPI NOR chip's command set as seen through SPI1 user commands.

    Array reads/writes go through the loader's flash commands, not here; this answers the
    identification, SFDP, status-register and reset opcodes esptool sends by register.
    """

    def __init__(self, flash: Flash) -> None:
        self.flash = flash
        self.jedec_id = jedec_id_for(flash.size)
        self.sfdp = sfdp_table(flash.size)
        self.status = 0x000200  # SR2 QE set, as Espressif modules ship for QIO boot
        self.write_enabled = False
        self.volatile_write_enabled = False
        self.powered_down = False

    def reset(self) -> None:
        self.write_enabled = False
        self.volatile_write_enabled = False
        self.powered_down = False

    def transact(self, opcode: int, address: int, mosi: bytes, miso_len: int) -> bytes:
        """Run one command; returns ``miso_len`` bytes (0xFF where the chip does not drive)."""
        out = self._run(opcode, address, mosi)
        if len(out) < miso_len:
            out += b"\xff" * (miso_len - len(out))
        return out[:miso_len]

    def _run(self, opcode: int, address: int, mosi: bytes) -> bytes:
        if self.powered_down and opcode != 0xAB and opcode != 0xFF:
            return b""
        if opcode == 0x9F:  # RDID
            return self.jedec_id.to_bytes(3, "little")
        if opcode == 0x5A:  # RDSFDP: the area repeats past its end, as a real chip wraps
            start = address % len(self.sfdp)
            return (self.sfdp[start:] + self.sfdp)[:64]
        if opcode in (0x05, 0x35, 0x15):  # RDSR, RDSR2, RDSR3
            shift = {0x05: 0, 0x35: 8, 0x15: 16}[opcode]
            value = (self.status >> shift) & 0xFF
            if opcode == 0x05 and self.write_enabled:
                value |= 0x02  # WEL
            return bytes([value])
        if opcode == 0x06:  # WREN
            self.write_enabled = True
        elif opcode == 0x50:  # volatile SR write enable
            self.volatile_write_enabled = True
        elif opcode == 0x04:  # WRDI
            self.write_enabled = False
            self.volatile_write_enabled = False
        elif opcode in (0x01, 0x31, 0x11):  # WRSR, WRSR2, WRSR3
            if (self.write_enabled or self.volatile_write_enabled) and mosi:
                shift = {0x01: 0, 0x31: 8, 0x11: 16}[opcode]
                data = mosi[:2] if opcode == 0x01 else mosi[:1]
                value = int.from_bytes(data, "little")
                mask = (0xFFFF if len(data) == 2 else 0xFF) << shift
                # BUSY and WEL are read-only status bits.
                mask &= ~0x03
                self.status = (self.status & ~mask) | ((value << shift) & mask)
            self.write_enabled = False
            self.volatile_write_enabled = False
        elif opcode == 0xB9:  # deep power-down
            self.powered_down = True
        elif opcode == 0xAB:  # release from power-down; answers the device id
            self.powered_down = False
            return bytes([(self.jedec_id >> 16) - 1])
        elif opcode == 0x99:  # reset (after 0x66 reset-enable); 0x79/0xFF UDPD need nothing
            self.reset()
        return b""


class RamArea:
    """Internal SRAM that MEM_DATA fills and READ_REG can read back (bytes never executed)."""

    def __init__(self) -> None:
        self._regions: dict[int, bytearray] = {}

    @staticmethod
    def region_of(address: int, length: int = 1) -> tuple[int, int, str] | None:
        for start, end, name in RAM_REGIONS:
            if start <= address and address + length <= end:
                return start, end, name
        return None

    def _backing(self, start: int, end: int) -> bytearray:
        buf = self._regions.get(start)
        if buf is None:
            buf = bytearray(end - start)
            self._regions[start] = buf
        return buf

    def write(self, address: int, data: bytes) -> None:
        region = self.region_of(address, len(data))
        if region is None:
            raise RegisterAccessError(f"0x{address:08x}+{len(data)} is not internal RAM")
        start, end, _ = region
        buf = self._backing(start, end)
        buf[address - start : address - start + len(data)] = data

    def read_word(self, address: int) -> int:
        region = self.region_of(address, 4)
        if region is None:
            raise RegisterAccessError(f"0x{address:08x} is not internal RAM")
        start, _end, _ = region
        buf = self._regions.get(start)
        if buf is None:
            return 0
        return int.from_bytes(buf[address - start : address - start + 4], "little")

    def clear(self) -> None:
        self._regions.clear()


class ChipRegisters:
    """Word-addressed view of the chip for READ_REG / WRITE_REG.

    eFuse read words change only through the eFuse controller (PGM_DATA/CHECK_VALUE, CONF,
    CMD: :mod:`rig.sim.efuse`); SPI1 runs a user command when ``SPI_CMD_USR`` is written;
    other peripheral words just hold what was written (the ROM flow only needs them to
    read back). Unmapped addresses raise :class:`RegisterAccessError`, which the loader
    turns into an error status instead of the crash a real chip would have.
    """

    def __init__(
        self, efuse: EfuseBlock, spi_flash: SpiFlashChip, efuses: Efuses | None = None
    ) -> None:
        self.efuse = efuse
        self.efuses = efuses
        self.spi_flash = spi_flash
        self.ram = RamArea()
        self._efuse_words = efuse.words()
        self._efuse_pgm: dict[int, int] = {}
        self._efuse_ctrl: dict[int, int] = {}
        self._words: dict[int, int] = {}

    def reset(self) -> None:
        """A chip reset: peripherals back to their reset values, RAM contents kept."""
        self._words.clear()
        self._efuse_pgm.clear()
        self._efuse_ctrl.clear()
        if self.efuses is not None:
            self.efuses.reload()  # a reset loads the read registers from the fuses
        self.spi_flash.reset()

    @staticmethod
    def _is_peripheral(address: int) -> bool:
        return PERIPHERAL_START <= address < PERIPHERAL_END

    def read(self, address: int) -> int:
        if address % 4:
            raise RegisterAccessError(f"0x{address:08x} is not word-aligned")
        if EFUSE_BASE <= address < EFUSE_END:
            return self._read_efuse(address - EFUSE_BASE)
        if RamArea.region_of(address, 4) is not None:
            return self.ram.read_word(address)
        if self._is_peripheral(address) or any(s <= address < e for s, e in ROM_REGIONS):
            return self._words.get(address, 0)
        raise RegisterAccessError(f"nothing is mapped at 0x{address:08x}")

    def write(self, address: int, value: int, mask: int = 0xFFFFFFFF) -> None:
        if address % 4:
            raise RegisterAccessError(f"0x{address:08x} is not word-aligned")
        value &= 0xFFFFFFFF
        if EFUSE_BASE <= address < EFUSE_END:
            self._write_efuse(address - EFUSE_BASE, value, mask)
            return
        if RamArea.region_of(address, 4) is not None:
            old = self.ram.read_word(address)
            self.ram.write(address, ((old & ~mask) | (value & mask)).to_bytes(4, "little"))
            return
        if not self._is_peripheral(address):
            raise RegisterAccessError(f"0x{address:08x} is not writable")
        old = self._words.get(address, 0)
        new = (old & ~mask) | (value & mask)
        self._words[address] = new & 0xFFFFFFFF
        if address == SPI1_BASE + SPI_CMD and new & SPI_CMD_USR:
            self._run_spi_user_command()

    # -- the eFuse controller ------------------------------------------------------------
    def _read_efuse(self, offset: int) -> int:
        if offset < efc.RD_WR_DIS:  # PGM_DATA0..7, PGM_CHECK_VALUE0..2: what was written
            return self._efuse_pgm.get(offset, 0)
        if offset in efc.CONTROL_REGISTERS:
            return self._efuse_ctrl.get(offset, 0)
        if offset == efc.DATE:
            return efc.DATE_VALUE
        if offset == efc.STATUS:
            return 0  # idle: a command completes as it is written
        # BLOCK1/BLOCK2 are the factory's words (the MAC); the rest is the fuse model
        factory = efc.RD_BLOCK_BASE[1] <= offset < efc.RD_BLOCK_BASE[3]
        if self.efuses is not None and not factory and offset in self.efuses.read_words():
            return self.efuses.read_words()[offset]
        return self._efuse_words.get(EFUSE_BASE + offset, 0)

    def _write_efuse(self, offset: int, value: int, mask: int) -> None:
        if offset < efc.RD_WR_DIS:
            old = self._efuse_pgm.get(offset, 0)
            self._efuse_pgm[offset] = (old & ~mask) | (value & mask)
            return
        if offset not in efc.CONTROL_REGISTERS:
            return  # the read registers ignore writes: bits are burned through PGM_CMD
        old = self._efuse_ctrl.get(offset, 0)
        new = (old & ~mask) | (value & mask)
        self._efuse_ctrl[offset] = new
        if offset != efc.CMD:
            return
        conf = self._efuse_ctrl.get(efc.CONF, 0)
        if new & efc.PGM_CMD and conf == efc.WRITE_OP_CODE:
            words = [self._efuse_pgm.get(4 * i, 0) for i in range(11)]
            if self.efuses is not None:
                self.efuses.program((new >> 2) & 0xF, words)
        elif new & efc.READ_CMD and conf == efc.READ_OP_CODE and self.efuses is not None:
            self.efuses.reload()
        # the controller clears the command bits when done (instantly here); a command
        # with the wrong opcode in EFUSE_CONF does nothing, as on the chip
        self._efuse_ctrl[offset] = new & ~(efc.PGM_CMD | efc.READ_CMD)

    def _run_spi_user_command(self) -> None:
        w = self._words
        usr = w.get(SPI1_BASE + SPI_USR, 0)
        usr2 = w.get(SPI1_BASE + SPI_USR2, 0)
        opcode = usr2 & 0xFF
        address = w.get(SPI1_BASE + SPI_ADDR, 0) if usr & SPI_USR_ADDR else 0
        mosi = b""
        if usr & SPI_USR_MOSI:
            mosi_bytes = ((w.get(SPI1_BASE + SPI_MOSI_DLEN, 0) & 0x3FF) + 8) // 8
            raw = b"".join(
                w.get(SPI1_BASE + SPI_W0 + 4 * i, 0).to_bytes(4, "little")
                for i in range(SPI_W_COUNT)
            )
            mosi = raw[:mosi_bytes]
        miso_len = 0
        if usr & SPI_USR_MISO:
            miso_len = min(64, ((w.get(SPI1_BASE + SPI_MISO_DLEN, 0) & 0x3FF) + 8) // 8)
        if usr & SPI_USR_COMMAND:
            answer = self.spi_flash.transact(opcode, address, mosi, miso_len)
            padded = answer + b"\x00" * (-len(answer) % 4)
            for i in range(len(padded) // 4):
                w[SPI1_BASE + SPI_W0 + 4 * i] = int.from_bytes(padded[4 * i : 4 * i + 4], "little")
        # The controller clears the start bit when the transaction is done (instantly here).
        w[SPI1_BASE + SPI_CMD] &= ~SPI_CMD_USR
