"""Host side of the ROM loader wire for tests: builds esptool-shaped requests and parses
what the loader answers (a tiny, independent re-statement of esptool's framing)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from rig.rom import protocol as p
from rig.rom.chip import EfuseBlock
from rig.rom.protocol import Event, RomLoader
from rig.rom.slip import Frame, SlipDecoder, encode
from rig.sim.flash import MemoryFlash

MAC = bytes.fromhex("AABBCCDDEEFE")
STUB_ENTRY = 0x40379000


def xor_checksum(data: bytes) -> int:
    state = 0xEF
    for b in data:
        state ^= b
    return state


def request(op: int, data: bytes = b"", chk: int = 0) -> bytes:
    return encode(struct.pack("<BBHI", 0, op, len(data), chk) + data)


def block(op: int, seq: int, payload: bytes, chk: int | None = None) -> bytes:
    body = struct.pack("<IIII", len(payload), seq, 0, 0) + payload
    return request(op, body, xor_checksum(payload) if chk is None else chk)


@dataclass(frozen=True)
class Reply:
    op: int
    value: int
    data: bytes  # response data without the status bytes
    status: bytes

    @property
    def ok(self) -> bool:
        return self.status[0] == 0

    @property
    def code(self) -> int:
        """The error code esptool would show: ROM [1, code] -> code; stub [code, 0] -> code."""
        if len(self.status) == 4:
            return self.status[1]
        return self.status[0]


def parse_frames(wire: bytes) -> list[bytes]:
    frames = SlipDecoder().feed(wire)
    assert all(isinstance(f, Frame) for f in frames), frames
    return [f.payload for f in frames if isinstance(f, Frame)]


def parse_reply(frame: bytes, stub: bool) -> Reply:
    direction, op, length, value = struct.unpack_from("<BBHI", frame)
    assert direction == 1, frame.hex()
    body = frame[8:]
    assert len(body) == length
    n = 2 if stub else 4
    return Reply(op, value, body[:-n], body[-n:])


class Host:
    """Drives a loader the way esptool does, one request at a time."""

    def __init__(self, loader: RomLoader | None = None, flash_size: int = 4 << 20) -> None:
        self.flash = MemoryFlash(flash_size)
        self.loader = loader or RomLoader(
            self.flash, EfuseBlock(MAC), stub_entries={STUB_ENTRY}
        )
        self.events: list[Event] = []

    @property
    def stub(self) -> bool:
        return self.loader.stub_running

    def feed(self, wire: bytes) -> bytes:
        """Raw bytes in, raw bytes out (events recorded)."""
        self.events += self.loader.receive_data(wire)
        return self.loader.data_to_send()

    def send_raw(self, wire: bytes) -> list[bytes]:
        return parse_frames(self.feed(wire))

    def call(self, op: int, data: bytes = b"", chk: int = 0) -> Reply:
        stub = self.stub
        frames = self.send_raw(request(op, data, chk))
        assert len(frames) == 1, frames
        return parse_reply(frames[0], stub)

    def call_block(self, op: int, seq: int, payload: bytes, chk: int | None = None) -> Reply:
        stub = self.stub
        frames = self.send_raw(block(op, seq, payload, chk))
        assert len(frames) == 1, frames
        return parse_reply(frames[0], stub)

    def read_reg(self, address: int) -> int:
        r = self.call(p.READ_REG, struct.pack("<I", address))
        assert r.ok, r
        return r.value

    def write_reg(self, address: int, value: int, mask: int = 0xFFFFFFFF) -> Reply:
        return self.call(p.WRITE_REG, struct.pack("<IIII", address, value, mask, 0))

    def attach(self) -> None:
        arg = b"\x00" * (4 if self.stub else 8)
        assert self.call(p.SPI_ATTACH, arg).ok
        params = struct.pack("<IIIIII", 0, self.flash.size, 0x10000, 0x1000, 0x100, 0xFFFF)
        assert self.call(p.SPI_SET_PARAMS, params).ok

    def start_stub(self, image: bytes = b"\x00" * 0x900) -> None:
        """Upload a stand-in stub (its bytes never run) and start it, as esptool does."""
        assert self.call(p.MEM_BEGIN, struct.pack("<IIII", len(image), 2, 0x800, STUB_ENTRY)).ok
        for seq in range(2):
            assert self.call_block(p.MEM_DATA, seq, image[seq * 0x800 : (seq + 1) * 0x800]).ok
        frames = self.send_raw(request(p.MEM_END, struct.pack("<II", 0, STUB_ENTRY)))
        assert len(frames) == 2
        assert parse_reply(frames[0], stub=False).ok
        assert frames[1] == b"OHAI"
        assert self.stub
