"""The ESP32-S3 ROM serial download protocol, and esptool's flasher stub protocol, as a
sans-I/O state machine: feed it received bytes, take the bytes to send and the events.

It must not know about sockets, ptys, threads or wall-clock time; the uploaded stub code is
never executed, its protocol is spoken instead.
"""

from __future__ import annotations

import hashlib
import operator
import struct
import zlib
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from enum import Enum
from functools import reduce
from typing import ClassVar

from firmware_ref.hal import Flash, FlashError
from rig.rom import slip
from rig.rom.chip import (
    IMAGE_CHIP_ID,
    RTC_CNTL_OPTION1,
    RTC_CNTL_WDT_EN,
    RTC_CNTL_WDTCONFIG0,
    ChipRegisters,
    EfuseBlock,
    RamArea,
    RegisterAccessError,
    SpiFlashChip,
)
from rig.sim.efuse import Efuses

# Opcodes (esptool's ESPLoader.ESP_CMDS names).
FLASH_BEGIN = 0x02
FLASH_DATA = 0x03
FLASH_END = 0x04
MEM_BEGIN = 0x05
MEM_END = 0x06
MEM_DATA = 0x07
SYNC = 0x08
WRITE_REG = 0x09
READ_REG = 0x0A
SPI_SET_PARAMS = 0x0B
SPI_ATTACH = 0x0D
READ_FLASH_SLOW = 0x0E
CHANGE_BAUDRATE = 0x0F
FLASH_DEFL_BEGIN = 0x10
FLASH_DEFL_DATA = 0x11
FLASH_DEFL_END = 0x12
SPI_FLASH_MD5 = 0x13
GET_SECURITY_INFO = 0x14
ERASE_FLASH = 0xD0
ERASE_REGION = 0xD1
READ_FLASH = 0xD2
RUN_USER_CODE = 0xD3

OPCODE_NAMES: dict[int, str] = {
    FLASH_BEGIN: "FLASH_BEGIN",
    FLASH_DATA: "FLASH_DATA",
    FLASH_END: "FLASH_END",
    MEM_BEGIN: "MEM_BEGIN",
    MEM_END: "MEM_END",
    MEM_DATA: "MEM_DATA",
    SYNC: "SYNC",
    WRITE_REG: "WRITE_REG",
    READ_REG: "READ_REG",
    SPI_SET_PARAMS: "SPI_SET_PARAMS",
    SPI_ATTACH: "SPI_ATTACH",
    READ_FLASH_SLOW: "READ_FLASH_SLOW",
    CHANGE_BAUDRATE: "CHANGE_BAUDRATE",
    FLASH_DEFL_BEGIN: "FLASH_DEFL_BEGIN",
    FLASH_DEFL_DATA: "FLASH_DEFL_DATA",
    FLASH_DEFL_END: "FLASH_DEFL_END",
    SPI_FLASH_MD5: "SPI_FLASH_MD5",
    GET_SECURITY_INFO: "GET_SECURITY_INFO",
    ERASE_FLASH: "ERASE_FLASH",
    ERASE_REGION: "ERASE_REGION",
    READ_FLASH: "READ_FLASH",
    RUN_USER_CODE: "RUN_USER_CODE",
}

SYNC_PAYLOAD = b"\x07\x07\x12\x20" + b"\x55" * 32
SYNC_REPLIES = 8  # esptool reads the first reply, then 7 more
ROM_SYNC_VALUE = 0x20120707  # any non-zero value says "ROM"; the stub answers 0
CHECKSUM_SEED = 0xEF
SECTOR_SIZE = 0x1000
MAX_DATA_BLOCK = 0x4000  # the stub's block size; the ROM's own buffer is no larger
ROM_DEFAULT_CHIP_SIZE = 2 * 1024 * 1024  # the ROM assumes 2 MB until SPI_SET_PARAMS
READ_FLASH_SLOW_MAX = 64
STUB_GREETING = b"OHAI"
READ_FLASH_MAX_IN_FLIGHT = 256
# A stub READ_FLASH stream is encoded this far ahead of what the caller has taken; the rest
# of the host's window is produced as data_to_send() is called (bounded memory).
READ_AHEAD = 64 * 1024


class Failure(Enum):
    """Why a command failed; each maps to the ROM's and to the stub's error code."""

    INVALID_MESSAGE = "invalid message"
    INVALID_PARAMETER = "invalid parameter"
    BAD_CHECKSUM = "bad checksum"
    BAD_LENGTH = "bad data length"
    BAD_BLOCKSIZE = "bad block size"
    FLASH_WRITE = "flash write error"
    FLASH_READ = "flash read error"
    READ_LENGTH = "flash read length error"
    DEFLATE = "deflate error"
    NOT_IN_FLASH_MODE = "not in flash mode"
    NOT_ENOUGH_DATA = "not enough data"
    TOO_MUCH_DATA = "too much data"
    RAM_SIZE = "invalid RAM binary size"
    RAM_ADDRESS = "invalid RAM binary address"
    NOT_IMPLEMENTED = "command not implemented"


# The ROM answers [1, code, 0, 0]: esptool reads (0x100 | code) as the error number.
ROM_CODES: dict[Failure, int] = {
    Failure.INVALID_MESSAGE: 0x05,
    Failure.INVALID_PARAMETER: 0x01,
    Failure.BAD_CHECKSUM: 0x07,
    Failure.BAD_LENGTH: 0x05,
    Failure.BAD_BLOCKSIZE: 0x01,
    Failure.FLASH_WRITE: 0x08,
    Failure.FLASH_READ: 0x09,
    Failure.READ_LENGTH: 0x0A,
    Failure.DEFLATE: 0x0B,
    Failure.NOT_IN_FLASH_MODE: 0x06,
    Failure.NOT_ENOUGH_DATA: 0x06,
    Failure.TOO_MUCH_DATA: 0x0B,
    Failure.RAM_SIZE: 0x0E,
    Failure.RAM_ADDRESS: 0x0F,
    Failure.NOT_IMPLEMENTED: 0x05,
}
# The stub answers [code, 0]: esptool reads (code << 8).
STUB_CODES: dict[Failure, int] = {
    Failure.INVALID_MESSAGE: 0xC0,
    Failure.INVALID_PARAMETER: 0xC0,
    Failure.BAD_CHECKSUM: 0xC1,
    Failure.BAD_LENGTH: 0xC0,
    Failure.BAD_BLOCKSIZE: 0xC2,
    Failure.FLASH_WRITE: 0xC4,
    Failure.FLASH_READ: 0xC4,
    Failure.READ_LENGTH: 0xC0,
    Failure.DEFLATE: 0xC7,
    Failure.NOT_IN_FLASH_MODE: 0xC6,
    Failure.NOT_ENOUGH_DATA: 0xC8,
    Failure.TOO_MUCH_DATA: 0xC9,
    Failure.RAM_SIZE: 0xC0,
    Failure.RAM_ADDRESS: 0xC0,
    Failure.NOT_IMPLEMENTED: 0xFF,
}


# ---------------------------------------------------------------------------- events


@dataclass(frozen=True)
class CommandFailed:
    """A command was answered with an error status (``code`` as sent on the wire)."""

    op: int
    failure: Failure
    code: int
    detail: str

    def __str__(self) -> str:
        name = OPCODE_NAMES.get(self.op, f"0x{self.op:02X}")
        return f"{name} failed with {self.failure.value} (0x{self.code:02X}): {self.detail}"


@dataclass(frozen=True)
class ProtocolError:
    """Input that was not a command at all (bad framing, not a request); nothing was sent."""

    reason: str


@dataclass(frozen=True)
class FlashErased:
    offset: int
    length: int


@dataclass(frozen=True)
class FlashWritten:
    offset: int
    length: int


@dataclass(frozen=True)
class BaudRateChanged:
    baud: int


@dataclass(frozen=True)
class StubStarted:
    """MEM_END started esptool's flasher stub: the loader now speaks the stub protocol."""

    entry: int


@dataclass(frozen=True)
class RamCodeStarted:
    """MEM_END asked to run uploaded code that is not the flasher stub; it is not run."""

    entry: int


@dataclass(frozen=True)
class RunUserCode:
    """The loader was told to leave download mode and run the application in flash."""


@dataclass(frozen=True)
class Reset:
    """The chip was reset. ``boots_app``: the firmware starts (a hard or watchdog reset);
    a software reset re-enters download mode because the boot strap is latched."""

    reason: str

    @property
    def boots_app(self) -> bool:
        return self.reason in ("hard-reset", "watchdog-reset")


Event = (
    CommandFailed
    | ProtocolError
    | FlashErased
    | FlashWritten
    | BaudRateChanged
    | StubStarted
    | RamCodeStarted
    | RunUserCode
    | Reset
)


# ----------------------------------------------------------------------- internals


class _CommandError(Exception):
    def __init__(self, failure: Failure, detail: str) -> None:
        super().__init__(detail)
        self.failure = failure
        self.detail = detail


def checksum(data: bytes, state: int = CHECKSUM_SEED) -> int:
    """The ROM's data checksum: the seed XOR every byte (folded 8 bytes at a time)."""
    padded = bytes(data) + b"\x00" * (-len(data) % 8)
    folded = reduce(operator.xor, memoryview(padded).cast("Q"), 0)
    for byte in folded.to_bytes(8, "little"):
        state ^= byte
    return state


def _sector_floor(value: int) -> int:
    return value - value % SECTOR_SIZE


def _sector_ceil(value: int) -> int:
    return -(-value // SECTOR_SIZE) * SECTOR_SIZE


@dataclass
class _FlashSession:
    """One FLASH_BEGIN / FLASH_DEFL_BEGIN until its END (or the next BEGIN)."""

    offset: int
    size: int  # bytes the host will write (ROM: rounded up to whole blocks)
    num_blocks: int
    block_size: int
    compressed: bool
    erase_as_written: bool  # the stub erases just ahead of its writes; the ROM up front
    erased_until: int
    next_seq: int = 0
    written: int = 0
    inflater: zlib._Decompress | None = None
    encrypted: bool = False  # the chip's encrypted write: data goes through the XTS engine
    pending: bytes = b""  # encrypted: bytes held back until a 16-byte boundary


@dataclass
class _MemSession:
    offset: int
    size: int
    num_blocks: int
    block_size: int
    next_seq: int = 0


@dataclass
class _ReadStream:
    """A stub READ_FLASH in progress: data frames out, byte-count acks in."""

    offset: int
    length: int
    packet_size: int
    max_unacked: int
    sent: int = 0
    acked: int = 0
    md5: hashlib._Hash = field(default_factory=hashlib.md5)


# ------------------------------------------------------------------------ the loader

_Handler = Callable[["RomLoader", int, bytes, int, list[Event]], None]


class RomLoader:
    """The chip in UART download mode, as esptool sees it over one serial line.

    ``receive_data`` takes whatever bytes arrived and returns the events they caused;
    ``data_to_send`` drains the bytes to put on the wire. Chip state (stub running, flash
    session, registers) outlives a connection, like a real board whose port is reopened;
    :meth:`connection_made` only forgets half-received frames and aborts a stub read.

    ``stub_entries``: entry points accepted as esptool's flasher stub at MEM_END
    (``None`` accepts any entry, i.e. whatever is uploaded is taken to be the stub).
    """

    def __init__(
        self,
        flash: Flash,
        efuse: EfuseBlock,
        *,
        stub_entries: Collection[int] | None = None,
        efuses: Efuses | None = None,
    ) -> None:
        self.flash = flash
        self.efuse = efuse
        self.efuses = efuses
        self.spi_flash = SpiFlashChip(flash)
        self.registers = ChipRegisters(efuse, self.spi_flash, efuses)
        self.stub_entries = None if stub_entries is None else frozenset(stub_entries)
        self._decoder = slip.SlipDecoder(max_frame=slip.DEFAULT_MAX_FRAME)
        self._out = bytearray()
        self.baud: int | None = None
        self._enter_rom()

    # -- state --------------------------------------------------------------------

    def _enter_rom(self) -> None:
        self.stub_running = False
        self.flash_attached = False
        self.rom_chip_size = ROM_DEFAULT_CHIP_SIZE
        self._flash_session: _FlashSession | None = None
        self._mem_session: _MemSession | None = None
        self._read_stream: _ReadStream | None = None
        self.registers.reset()

    @property
    def mode(self) -> str:
        return "stub" if self.stub_running else "rom"

    def connection_made(self) -> None:
        """A client opened the port: drop half-received frames and any stub read stream."""
        self._decoder.reset()
        self._read_stream = None
        self._out.clear()

    def connection_lost(self) -> None:
        """The client went away: nothing half-received or unsent is kept for the next one."""
        self._decoder.reset()
        self._read_stream = None
        self._out.clear()

    def reset(self, reason: str = "hard-reset") -> Reset:
        """Reset the chip from outside (the bench's EN button); back to the ROM loader."""
        self._enter_rom()
        self._read_stream = None
        return Reset(reason)

    # -- I/O surface --------------------------------------------------------------

    def receive_data(self, data: bytes) -> list[Event]:
        events: list[Event] = []
        for item in self._decoder.feed(data):
            if isinstance(item, slip.FramingError):
                events.append(ProtocolError(item.reason))
            else:
                events.extend(self._handle_frame(item.payload))
        return events

    def data_to_send(self, max_bytes: int | None = None) -> bytes:
        """Bytes to put on the wire: at most about ``max_bytes`` (None: all there are).

        A stub READ_FLASH stream is produced here, lazily, one packet at a time as the caller
        takes them (and only inside the host's ack window): the loader never holds a whole
        read in memory, so a host that asks and does not read costs nothing."""
        limit = max_bytes if max_bytes is not None else None
        if self._read_stream is not None:
            self._pump_read(limit)
        if limit is None or len(self._out) <= limit:
            out = bytes(self._out)
            self._out.clear()
            return out
        out = bytes(self._out[:limit])
        del self._out[:limit]
        return out

    @property
    def has_output(self) -> bool:
        """True while :meth:`data_to_send` would return something."""
        stream = self._read_stream
        return bool(self._out) or (
            stream is not None
            and stream.sent < stream.length
            and stream.sent - stream.acked < stream.max_unacked * stream.packet_size
        )

    # -- framing ------------------------------------------------------------------

    def _handle_frame(self, frame: bytes) -> list[Event]:
        if self._read_stream is not None:
            if len(frame) == 4:
                return self._handle_read_ack(struct.unpack("<I", frame)[0])
            self._read_stream = None
            events: list[Event] = [ProtocolError("stub READ_FLASH aborted by a non-ack frame")]
            return events + self._handle_command(frame)
        return self._handle_command(frame)

    def _handle_command(self, frame: bytes) -> list[Event]:
        if len(frame) < 8:
            return [ProtocolError(f"{len(frame)}-byte frame is shorter than a command header")]
        direction, op, length, chk = struct.unpack_from("<BBHI", frame)
        if direction != 0x00:
            return [ProtocolError(f"frame direction byte 0x{direction:02X} is not a request")]
        data = frame[8:]
        events: list[Event] = []
        try:
            if len(data) != length:
                raise _CommandError(
                    Failure.INVALID_MESSAGE,
                    f"header says {length} data bytes, frame carries {len(data)}",
                )
            handler = (self._STUB_HANDLERS if self.stub_running else self._ROM_HANDLERS).get(op)
            if handler is None:
                failure = Failure.NOT_IMPLEMENTED if self.stub_running else Failure.INVALID_MESSAGE
                raise _CommandError(failure, f"opcode 0x{op:02X} is not a {self.mode} command")
            handler(self, op, data, chk, events)
        except _CommandError as exc:
            codes = STUB_CODES if self.stub_running else ROM_CODES
            code = codes[exc.failure]
            self._reply(op, status=code)
            events.append(CommandFailed(op, exc.failure, code, exc.detail))
        return events

    def _reply(self, op: int, value: int = 0, data: bytes = b"", status: int = 0) -> None:
        if self.stub_running:
            trailer = bytes([status, 0])
        else:
            trailer = bytes([1, status, 0, 0]) if status else b"\x00\x00\x00\x00"
        body = (data if not status else b"") + trailer
        self._out += slip.encode(struct.pack("<BBHI", 0x01, op, len(body), value) + body)

    # -- argument helpers ---------------------------------------------------------

    @staticmethod
    def _words(data: bytes, counts: tuple[int, ...], op_name: str) -> tuple[int, ...]:
        if len(data) not in tuple(4 * c for c in counts):
            expected = " or ".join(str(4 * c) for c in counts)
            raise _CommandError(
                Failure.INVALID_MESSAGE,
                f"{op_name} takes {expected} parameter bytes, got {len(data)}",
            )
        return struct.unpack(f"<{len(data) // 4}I", data)

    @staticmethod
    def _data_block(data: bytes, chk: int, op_name: str) -> tuple[int, bytes]:
        if len(data) < 16:
            raise _CommandError(
                Failure.INVALID_MESSAGE, f"{op_name} needs a 16-byte block header"
            )
        size, seq, _, _ = struct.unpack_from("<IIII", data)
        payload = data[16:]
        if size != len(payload):
            raise _CommandError(
                Failure.BAD_LENGTH,
                f"{op_name} block header says {size} bytes, {len(payload)} arrived",
            )
        actual = checksum(payload)
        if actual != chk & 0xFF:
            raise _CommandError(
                Failure.BAD_CHECKSUM,
                f"{op_name} seq {seq}: checksum 0x{actual:02X}, header says 0x{chk & 0xFF:02X}",
            )
        return seq, payload

    def _check_flash_range(self, offset: int, length: int, failure: Failure) -> None:
        limit = self.flash.size if self.stub_running else min(self.rom_chip_size, self.flash.size)
        if offset < 0 or length < 0 or offset + length > limit:
            raise _CommandError(
                failure,
                f"0x{offset:x}+0x{length:x} is beyond the {limit:#x}-byte flash"
                + ("" if self.stub_running else " (SPI_SET_PARAMS sets the ROM's size)"),
            )

    def _require_attached(self) -> None:
        if not self.flash_attached:
            raise _CommandError(
                Failure.FLASH_READ, "SPI flash is not attached: send SPI_ATTACH first"
            )

    def _erase(self, offset: int, length: int, events: list[Event]) -> None:
        if length <= 0:
            return
        try:
            self.flash.erase(offset, length)
        except FlashError as exc:
            raise _CommandError(Failure.FLASH_WRITE, str(exc)) from None
        events.append(FlashErased(offset, length))

    # -- ROM commands -------------------------------------------------------------

    def _cmd_sync(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        if data != SYNC_PAYLOAD:
            raise _CommandError(Failure.INVALID_MESSAGE, "SYNC payload is not 07 07 12 20 55*32")
        value = 0 if self.stub_running else ROM_SYNC_VALUE
        for _ in range(SYNC_REPLIES):
            self._reply(op, value)

    def _cmd_read_reg(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        (address,) = self._words(data, (1,), "READ_REG")
        try:
            value = self.registers.read(address)
        except RegisterAccessError as exc:
            raise _CommandError(Failure.INVALID_PARAMETER, str(exc)) from None
        self._reply(op, value)

    def _cmd_write_reg(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        if not data or len(data) % 16:
            raise _CommandError(
                Failure.INVALID_MESSAGE,
                f"WRITE_REG takes 16-byte (addr, value, mask, delay) groups, got {len(data)}",
            )
        after: Reset | None = None
        for address, value, mask, _delay_us in struct.iter_unpack("<IIII", data):
            try:
                self.registers.write(address, value, mask)
            except RegisterAccessError as exc:
                raise _CommandError(Failure.INVALID_PARAMETER, str(exc)) from None
            if address == RTC_CNTL_OPTION1 and mask & 1 and not value & 1:
                # esptool's hard reset clears "force download boot" and then pulses EN;
                # the pulse is invisible on a socket, so the register write stands for it.
                after = Reset("hard-reset")
            elif address == RTC_CNTL_WDTCONFIG0 and value & mask & RTC_CNTL_WDT_EN:
                after = Reset("watchdog-reset")
        self._reply(op)
        if after is not None:
            self._enter_rom()
            events.append(after)

    def _cmd_spi_attach(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        self._words(data, (1, 2), "SPI_ATTACH")
        self.flash_attached = True
        self._reply(op)

    def _cmd_spi_set_params(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        _fl_id, total, _block, sector, page, _mask = self._words(data, (6,), "SPI_SET_PARAMS")
        if total == 0 or sector != SECTOR_SIZE or page == 0:
            raise _CommandError(
                Failure.INVALID_PARAMETER,
                f"SPI_SET_PARAMS size {total:#x}, sector {sector:#x}, page {page:#x} unusable",
            )
        self.rom_chip_size = total
        self._reply(op)

    def _cmd_change_baudrate(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        new_baud, _old = self._words(data, (2,), "CHANGE_BAUDRATE")
        if not 300 <= new_baud <= 5_000_000:
            raise _CommandError(Failure.INVALID_PARAMETER, f"baud rate {new_baud} not possible")
        self._reply(op)
        self.baud = new_baud
        events.append(BaudRateChanged(new_baud))

    def _cmd_security_info(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        if data:
            raise _CommandError(Failure.INVALID_MESSAGE, "GET_SECURITY_INFO takes no data")
        # flags 0: no secure boot, no secure download mode; no keys; chip id 9 = ESP32-S3
        info = struct.pack("<IB7BII", 0, 0, *([0] * 7), IMAGE_CHIP_ID, 0)
        self._reply(op, data=info)

    def _begin_flash(self, op: int, data: bytes, compressed: bool, events: list[Event]) -> None:
        name = OPCODE_NAMES[op]
        params = self._words(data, (4, 5), name)
        size, num_blocks, block_size, offset = params[:4]
        encrypted = params[4] if len(params) == 5 else 0
        self._flash_session = None
        if encrypted and (self.efuses is None or not self.efuses.flash_encryption_enabled):
            raise _CommandError(
                Failure.INVALID_PARAMETER,
                "encrypted write refused: flash encryption is not enabled (no XTS key in eFuse)",
            )
        if encrypted and offset % 16:
            raise _CommandError(
                Failure.INVALID_PARAMETER,
                f"encrypted writes start 16-byte aligned, not {offset:#x}",
            )
        if not 0 < block_size <= MAX_DATA_BLOCK:
            raise _CommandError(Failure.BAD_BLOCKSIZE, f"block size {block_size:#x} unusable")
        if self.stub_running:
            erase_start, erase_end = _sector_floor(offset), _sector_ceil(offset + size)
            total = size
        else:
            if size or num_blocks:
                # FLASH_BEGIN(0, 0), esptool's prelude to "run user code", touches no flash.
                self._require_attached()
            if offset % SECTOR_SIZE:
                raise _CommandError(
                    Failure.INVALID_PARAMETER,
                    f"ROM flash writes start on a sector boundary, not 0x{offset:x}",
                )
            erase_start, erase_end = offset, _sector_ceil(offset + size)
            total = size if compressed else max(size, num_blocks * block_size)
        self._check_flash_range(erase_start, erase_end - erase_start, Failure.FLASH_WRITE)
        if not self.stub_running:
            # The ROM erases the whole region before it acknowledges FLASH_BEGIN.
            self._erase(erase_start, erase_end - erase_start, events)
        self._flash_session = _FlashSession(
            offset=offset,
            size=total,
            num_blocks=num_blocks,
            block_size=block_size,
            compressed=compressed,
            erase_as_written=self.stub_running,
            erased_until=erase_start if self.stub_running else erase_end,
            inflater=zlib.decompressobj() if compressed else None,
            encrypted=bool(encrypted),
        )
        self._reply(op)

    def _cmd_flash_begin(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        self._begin_flash(op, data, compressed=False, events=events)

    def _cmd_flash_defl_begin(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        self._begin_flash(op, data, compressed=True, events=events)

    def _session_for(self, op: int, compressed: bool) -> _FlashSession:
        session = self._flash_session
        if session is None or session.compressed != compressed:
            begin = "FLASH_DEFL_BEGIN" if compressed else "FLASH_BEGIN"
            raise _CommandError(
                Failure.NOT_IN_FLASH_MODE, f"{OPCODE_NAMES[op]} without a {begin} first"
            )
        return session

    def _check_seq(self, session: _FlashSession | _MemSession, seq: int, op: int) -> bool:
        """True for the next block; False for a resend of the last one (already applied)."""
        if seq == session.next_seq and seq < session.num_blocks:
            return True
        if seq + 1 == session.next_seq:
            return False
        raise _CommandError(
            Failure.INVALID_PARAMETER,
            f"{OPCODE_NAMES[op]} seq {seq}, expected {session.next_seq} "
            f"of {session.num_blocks} blocks",
        )

    def _write_flash(
        self, session: _FlashSession, at: int, chunk: bytes, events: list[Event]
    ) -> None:
        if session.encrypted:
            # the XTS engine takes 16-byte units: hold a tail back until the next block
            data = session.pending + chunk
            at -= len(session.pending)
            keep = len(data) % 16
            session.pending = data[len(data) - keep :] if keep else b""
            chunk = data[: len(data) - keep]
            if not chunk:
                return
            assert self.efuses is not None
            self._check_flash_range(at, len(chunk), Failure.FLASH_WRITE)
            chunk = self.efuses.flash_encrypt(at, chunk)
        if not chunk:
            return
        self._check_flash_range(at, len(chunk), Failure.FLASH_WRITE)
        needed = _sector_ceil(at + len(chunk))
        if session.erase_as_written and needed > session.erased_until:
            self._erase(session.erased_until, needed - session.erased_until, events)
            session.erased_until = needed
        try:
            self.flash.write(at, chunk)
        except FlashError as exc:
            raise _CommandError(Failure.FLASH_WRITE, str(exc)) from None
        events.append(FlashWritten(at, len(chunk)))

    def _cmd_flash_data(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        session = self._session_for(op, compressed=False)
        seq, payload = self._data_block(data, chk, "FLASH_DATA")
        if len(payload) > session.block_size or (
            not self.stub_running and len(payload) != session.block_size
        ):
            raise _CommandError(
                Failure.BAD_LENGTH,
                f"FLASH_DATA block of {len(payload)} bytes, block size is {session.block_size}",
            )
        if self._check_seq(session, seq, op):
            at = session.offset + seq * session.block_size
            room = session.size - seq * session.block_size
            chunk = payload if not self.stub_running else payload[: max(0, room)]
            self._write_flash(session, at, chunk, events)
            session.written = max(session.written, seq * session.block_size + len(chunk))
            session.next_seq = seq + 1
        self._reply(op)

    def _cmd_flash_defl_data(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        session = self._session_for(op, compressed=True)
        seq, payload = self._data_block(data, chk, "FLASH_DEFL_DATA")
        if len(payload) > session.block_size:
            raise _CommandError(
                Failure.BAD_LENGTH,
                f"FLASH_DEFL_DATA block of {len(payload)} bytes, block size {session.block_size}",
            )
        if self._check_seq(session, seq, op):
            assert session.inflater is not None
            room = session.size - session.written
            try:
                # One byte over the room is enough to tell "too much" without inflating a bomb.
                out = session.inflater.decompress(payload, room + 1)
            except zlib.error as exc:
                self._flash_session = None
                raise _CommandError(Failure.DEFLATE, f"seq {seq}: {exc}") from None
            if len(out) > room or session.inflater.unconsumed_tail:
                self._flash_session = None
                raise _CommandError(
                    Failure.TOO_MUCH_DATA,
                    f"seq {seq}: stream inflates past the {session.size} bytes announced",
                )
            self._write_flash(session, session.offset + session.written, out, events)
            session.written += len(out)
            session.next_seq = seq + 1
        self._reply(op)

    def _end_flash(self, op: int, data: bytes, compressed: bool, events: list[Event]) -> None:
        (flag,) = self._words(data, (1,), OPCODE_NAMES[op])
        session = self._flash_session
        self._flash_session = None
        if (
            self.stub_running
            and session is not None
            and session.compressed == compressed
            and session.written < session.size
        ):
            raise _CommandError(
                Failure.NOT_ENOUGH_DATA,
                f"only {session.written} of {session.size} bytes arrived before the END",
            )
        if self.stub_running and session is None:
            raise _CommandError(
                Failure.NOT_IN_FLASH_MODE, f"{OPCODE_NAMES[op]} without a BEGIN first"
            )
        self._reply(op)
        if flag == 0:
            # "reboot": a software reset, which lands in download mode again (strap latched)
            self._enter_rom()
            events.append(Reset("software-reset"))
        elif not self.stub_running:
            self._enter_rom()
            events.append(RunUserCode())

    def _cmd_flash_end(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        self._end_flash(op, data, compressed=False, events=events)

    def _cmd_flash_defl_end(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        self._end_flash(op, data, compressed=True, events=events)

    def _cmd_md5(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        address, size, _, _ = self._words(data, (4,), "SPI_FLASH_MD5")
        if not self.stub_running:
            self._require_attached()
        self._check_flash_range(address, size, Failure.FLASH_READ)
        digest = hashlib.md5()
        for start in range(address, address + size, 0x10000):
            try:
                digest.update(self.flash.read(start, min(0x10000, address + size - start)))
            except FlashError as exc:
                raise _CommandError(Failure.FLASH_READ, str(exc)) from None
        answer = digest.digest() if self.stub_running else digest.hexdigest().encode("ascii")
        self._reply(op, data=answer)

    def _cmd_read_flash_slow(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        address, size = self._words(data, (2,), "READ_FLASH_SLOW")
        self._require_attached()
        if size > READ_FLASH_SLOW_MAX:
            raise _CommandError(
                Failure.READ_LENGTH, f"READ_FLASH_SLOW reads at most 64 bytes, asked {size}"
            )
        self._check_flash_range(address, size, Failure.FLASH_READ)
        try:
            chunk = self.flash.read(address, size)
        except FlashError as exc:
            raise _CommandError(Failure.FLASH_READ, str(exc)) from None
        # The ROM always answers its whole 64-byte buffer.
        self._reply(op, data=chunk + b"\x00" * (READ_FLASH_SLOW_MAX - size))

    def _cmd_mem_begin(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        size, num_blocks, block_size, offset = self._words(data, (4,), "MEM_BEGIN")
        self._mem_session = None
        if RamArea.region_of(offset, max(size, 1)) is None:
            raise _CommandError(
                Failure.RAM_ADDRESS, f"0x{offset:08x}+0x{size:x} is not in internal RAM"
            )
        if not 0 < block_size <= MAX_DATA_BLOCK or num_blocks * block_size < size:
            raise _CommandError(
                Failure.RAM_SIZE,
                f"{num_blocks} blocks of {block_size:#x} cannot carry {size:#x} bytes",
            )
        self._mem_session = _MemSession(offset, size, num_blocks, block_size)
        self._reply(op)

    def _cmd_mem_data(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        session = self._mem_session
        if session is None:
            raise _CommandError(Failure.NOT_IN_FLASH_MODE, "MEM_DATA without a MEM_BEGIN first")
        seq, payload = self._data_block(data, chk, "MEM_DATA")
        if self._check_seq(session, seq, op):
            start = seq * session.block_size
            if len(payload) > session.block_size or start + len(payload) > session.size:
                raise _CommandError(
                    Failure.RAM_SIZE,
                    f"MEM_DATA seq {seq} ({len(payload)} bytes) overruns the {session.size:#x}"
                    "-byte segment",
                )
            self.registers.ram.write(session.offset + start, payload)
            session.next_seq = seq + 1
        self._reply(op)

    def _cmd_mem_end(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        no_entry, entry = self._words(data, (2,), "MEM_END")
        self._mem_session = None
        self._reply(op)
        if no_entry:
            return
        is_stub = not self.stub_running and (
            self.stub_entries is None or entry in self.stub_entries
        )
        if is_stub:
            self._enter_rom()
            self.stub_running = True
            self.flash_attached = True  # the stub attaches the flash itself
            self._out += slip.encode(STUB_GREETING)
            events.append(StubStarted(entry))
        else:
            events.append(RamCodeStarted(entry))

    # -- stub-only commands -------------------------------------------------------

    def _cmd_erase_flash(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        if data:
            raise _CommandError(Failure.INVALID_MESSAGE, "ERASE_FLASH takes no data")
        self._erase(0, self.flash.size, events)
        self._reply(op)

    def _cmd_erase_region(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        offset, size = self._words(data, (2,), "ERASE_REGION")
        if offset % SECTOR_SIZE or size % SECTOR_SIZE:
            raise _CommandError(
                Failure.BAD_LENGTH,
                f"ERASE_REGION 0x{offset:x}+0x{size:x} is not whole 4 KiB sectors",
            )
        self._check_flash_range(offset, size, Failure.FLASH_WRITE)
        self._erase(offset, size, events)
        self._reply(op)

    def _cmd_read_flash(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        offset, length, packet_size, max_unacked = self._words(data, (4,), "READ_FLASH")
        if not 0 < packet_size <= MAX_DATA_BLOCK or max_unacked == 0:
            raise _CommandError(
                Failure.BAD_BLOCKSIZE,
                f"READ_FLASH packet size {packet_size:#x} / {max_unacked} in flight unusable",
            )
        self._check_flash_range(offset, length, Failure.FLASH_READ)
        self._reply(op)
        # esptool asks for 64 packets in flight; a hostile host cannot make us queue more
        # than READ_FLASH_MAX_IN_FLIGHT of them.
        in_flight = min(max_unacked, READ_FLASH_MAX_IN_FLIGHT)
        self._read_stream = _ReadStream(offset, length, packet_size, in_flight)
        self._finish_read()  # a zero-length read is over at once
        if self._read_stream is not None:
            self._pump_read(READ_AHEAD)

    def _pump_read(self, limit: int | None) -> None:
        """Encode stream packets until ``limit`` bytes are queued or the ack window is full."""
        stream = self._read_stream
        assert stream is not None
        window = stream.max_unacked * stream.packet_size
        while (
            stream.sent < stream.length
            and stream.sent - stream.acked < window
            and (limit is None or len(self._out) < limit)
        ):
            n = min(stream.packet_size, stream.length - stream.sent)
            chunk = self.flash.read(stream.offset + stream.sent, n)
            stream.md5.update(chunk)
            stream.sent += n
            self._out += slip.encode(chunk)

    def _finish_read(self) -> None:
        stream = self._read_stream
        if stream is not None and stream.acked >= stream.length:
            self._out += slip.encode(stream.md5.digest())
            self._read_stream = None

    def _handle_read_ack(self, acked: int) -> list[Event]:
        stream = self._read_stream
        assert stream is not None
        if not stream.acked <= acked <= stream.sent:
            return [
                ProtocolError(
                    f"READ_FLASH ack of {acked} bytes, {stream.acked}..{stream.sent} possible"
                )
            ]
        stream.acked = acked
        self._finish_read()
        if self._read_stream is not None:
            self._pump_read(READ_AHEAD)
        return []

    def _cmd_run_user_code(self, op: int, data: bytes, chk: int, events: list[Event]) -> None:
        # No reply: the stub jumps straight into the application.
        self._enter_rom()
        events.append(RunUserCode())

    _ROM_HANDLERS: ClassVar[dict[int, _Handler]]
    _STUB_HANDLERS: ClassVar[dict[int, _Handler]]


_COMMON_HANDLERS: dict[int, _Handler] = {
    SYNC: RomLoader._cmd_sync,
    READ_REG: RomLoader._cmd_read_reg,
    WRITE_REG: RomLoader._cmd_write_reg,
    SPI_ATTACH: RomLoader._cmd_spi_attach,
    SPI_SET_PARAMS: RomLoader._cmd_spi_set_params,
    CHANGE_BAUDRATE: RomLoader._cmd_change_baudrate,
    GET_SECURITY_INFO: RomLoader._cmd_security_info,
    FLASH_BEGIN: RomLoader._cmd_flash_begin,
    FLASH_DATA: RomLoader._cmd_flash_data,
    FLASH_END: RomLoader._cmd_flash_end,
    FLASH_DEFL_BEGIN: RomLoader._cmd_flash_defl_begin,
    FLASH_DEFL_DATA: RomLoader._cmd_flash_defl_data,
    FLASH_DEFL_END: RomLoader._cmd_flash_defl_end,
    SPI_FLASH_MD5: RomLoader._cmd_md5,
    MEM_BEGIN: RomLoader._cmd_mem_begin,
    MEM_DATA: RomLoader._cmd_mem_data,
    MEM_END: RomLoader._cmd_mem_end,
}
RomLoader._ROM_HANDLERS = {**_COMMON_HANDLERS, READ_FLASH_SLOW: RomLoader._cmd_read_flash_slow}
RomLoader._STUB_HANDLERS = {
    **_COMMON_HANDLERS,
    ERASE_FLASH: RomLoader._cmd_erase_flash,
    ERASE_REGION: RomLoader._cmd_erase_region,
    READ_FLASH: RomLoader._cmd_read_flash,
    RUN_USER_CODE: RomLoader._cmd_run_user_code,
}
