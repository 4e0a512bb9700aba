"""Micro-XRCE-DDS serial framing: 7E flag, 7D escaping, addresses, u16 length, CRC-16/ARC.

Sans-I/O: bytes in, frames out, and frames in, bytes out. It knows nothing of XRCE messages,
sessions, ports or time; the caller owns the serial port.

Wire layout (eProsima ``stream_framing_protocol.c``)::

    7E | src u8 | dst u8 | len u16 LE | payload[len] | crc u16 LE

Every byte after the flag that equals 7E or 7D travels as ``7D, byte ^ 0x20``. The CRC covers
the payload only and goes low byte first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum, auto

from crc import Calculator, Configuration

FRAMING_BEGIN_FLAG = 0x7E
FRAMING_ESC_FLAG = 0x7D
FRAMING_XOR_FLAG = 0x20

AGENT_ADDRESS = 0
FRAME_OVERHEAD = 7  # flag, src, dst, len x2, crc x2 (before escaping)
MAX_FRAME_PAYLOAD = 0xFFFF

CRC16_ARC = Configuration(
    width=16,
    polynomial=0x8005,
    init_value=0x0000,
    final_xor_value=0x0000,
    reverse_input=True,
    reverse_output=True,
)
_CALCULATOR = Calculator(CRC16_ARC, optimized=True)
# The crc package defines the algorithm; its per-call overhead (~7 us/byte) is too slow for a
# 921600-baud link, so the reflected lookup table is taken from it and stepped here.
# For a reflected CRC with init 0 and no final xor, table[i] is the checksum of the byte i.
_CRC_TABLE: tuple[int, ...] = tuple(_CALCULATOR.checksum(bytes([i])) for i in range(256))


def crc16_arc(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC of ``data`` (check value of b"123456789" is 0xBB3D); ``crc`` continues one."""
    table = _CRC_TABLE
    for byte in data:
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


def crc16_arc_reference(data: bytes) -> int:
    """The same CRC computed by the crc package itself (slow; used to cross-check the table)."""
    return int(_CALCULATOR.checksum(data))


class FramingError(ValueError):
    """A frame could not be built (payload too long, address out of range)."""


def _escape_into(out: bytearray, data: bytes) -> None:
    # 7D first, so the 7D that escapes a 7E is not escaped again.
    out += data.replace(b"\x7d", b"\x7d\x5d").replace(b"\x7e", b"\x7d\x5e")


def encode_frame(payload: bytes, src_addr: int, dst_addr: int) -> bytes:
    """One framed, escaped frame carrying ``payload`` from ``src_addr`` to ``dst_addr``."""
    if len(payload) > MAX_FRAME_PAYLOAD:
        raise FramingError(
            f"payload of {len(payload)} bytes exceeds the framing limit of {MAX_FRAME_PAYLOAD};"
            " split it into smaller messages"
        )
    for name, addr in (("source", src_addr), ("destination", dst_addr)):
        if not 0 <= addr <= 0xFF:
            raise FramingError(f"{name} address {addr} is not a byte; use 0..255")
    crc = crc16_arc(payload)
    length = len(payload)
    out = bytearray([FRAMING_BEGIN_FLAG])
    _escape_into(out, bytes([src_addr, dst_addr, length & 0xFF, length >> 8]))
    _escape_into(out, payload)
    _escape_into(out, bytes([crc & 0xFF, crc >> 8]))
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    """One frame that passed every check: addressed to us, within bounds, CRC good."""

    src_addr: int
    dst_addr: int
    payload: bytes


@dataclass
class FramingStats:
    """Counters a link reports (``rig uros stats``); bad frames are counted, never raised."""

    bytes_in: int = 0
    frames_ok: int = 0
    payload_bytes_ok: int = 0
    crc_errors: int = 0
    too_long: int = 0
    wrong_destination: int = 0
    truncated: int = 0  # a new flag arrived before the frame was complete
    bytes_discarded: int = 0  # bytes seen outside any frame (noise, resynchronisation)

    @property
    def bad_frames(self) -> int:
        return self.crc_errors + self.too_long + self.wrong_destination + self.truncated


class _State(Enum):
    HUNT = auto()
    SRC = auto()
    DST = auto()
    LEN_LO = auto()
    LEN_HI = auto()
    PAYLOAD = auto()
    CRC_LO = auto()
    CRC_HI = auto()


@dataclass
class FrameDecoder:
    """Incremental decoder: :meth:`feed` bytes as they arrive, get back complete good frames.

    Resynchronises on every unescaped 7E (a 7D followed by 7E also aborts the frame, as in
    eProsima's reader). ``local_addr=None`` accepts any destination (a sniffer).
    """

    local_addr: int | None = AGENT_ADDRESS
    max_payload: int = MAX_FRAME_PAYLOAD
    stats: FramingStats = field(default_factory=FramingStats)
    _state: _State = field(default=_State.HUNT, repr=False)
    _escaped: bool = field(default=False, repr=False)
    _src: int = field(default=0, repr=False)
    _dst: int = field(default=0, repr=False)
    _length: int = field(default=0, repr=False)
    _crc: int = field(default=0, repr=False)
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def _abort_in_frame(self) -> None:
        if self._state not in (_State.HUNT, _State.SRC):
            self.stats.truncated += 1

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        self.stats.bytes_in += len(data)
        i, n = 0, len(data)
        while i < n:
            if self._state is _State.PAYLOAD and not self._escaped:
                # Fast path: copy the run of payload bytes up to the next flag/escape at once.
                end = min(n, i + self._length - len(self._buf))
                stop = end
                for special in (b"\x7e", b"\x7d"):
                    k = data.find(special, i, stop)
                    if k >= 0:
                        stop = k
                if stop > i:
                    self._buf += data[i:stop]
                    i = stop
                    if len(self._buf) == self._length:
                        self._state = _State.CRC_LO
                    continue
            raw = data[i]
            i += 1
            if raw == FRAMING_BEGIN_FLAG:
                self._abort_in_frame()
                self._state = _State.SRC
                self._escaped = False
                continue
            if self._state is _State.HUNT:
                self.stats.bytes_discarded += 1
                continue
            if self._escaped:
                self._escaped = False
                byte = raw ^ FRAMING_XOR_FLAG
            elif raw == FRAMING_ESC_FLAG:
                self._escaped = True
                continue
            else:
                byte = raw
            frame = self._step(byte)
            if frame is not None:
                frames.append(frame)
        return frames

    def _step(self, byte: int) -> Frame | None:
        state = self._state
        if state is _State.PAYLOAD:
            self._buf.append(byte)
            if len(self._buf) == self._length:
                self._state = _State.CRC_LO
            return None
        if state is _State.SRC:
            self._src = byte
            self._state = _State.DST
        elif state is _State.DST:
            self._dst = byte
            if self.local_addr is not None and byte != self.local_addr:
                self.stats.wrong_destination += 1
                self._state = _State.HUNT
            else:
                self._state = _State.LEN_LO
        elif state is _State.LEN_LO:
            self._length = byte
            self._state = _State.LEN_HI
        elif state is _State.LEN_HI:
            self._length |= byte << 8
            if self._length > self.max_payload:
                self.stats.too_long += 1
                self._state = _State.HUNT
            else:
                self._buf = bytearray()
                self._state = _State.PAYLOAD if self._length else _State.CRC_LO
        elif state is _State.CRC_LO:
            self._crc = byte
            self._state = _State.CRC_HI
        elif state is _State.CRC_HI:
            self._crc |= byte << 8
            self._state = _State.HUNT
            payload = bytes(self._buf)
            if crc16_arc(payload) != self._crc:
                self.stats.crc_errors += 1
                return None
            self.stats.frames_ok += 1
            self.stats.payload_bytes_ok += len(payload)
            return Frame(self._src, self._dst, payload)
        return None
