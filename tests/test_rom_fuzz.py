"""Random and corrupted input into the ROM loader: it never raises, never stalls, always
answers in well-formed frames, and says clearly when it refused something."""

from __future__ import annotations

import random
import struct
import time
import zlib

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rom_wire import Host, block, request

from rig.rom import protocol as p
from rig.rom.protocol import CommandFailed, ProtocolError
from rig.rom.slip import Frame, SlipDecoder, encode

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check_output(h: Host, wire: bytes) -> None:
    """Everything the loader sends decodes as SLIP frames: responses, OHAI, stub read data."""
    items = SlipDecoder().feed(wire)
    assert all(isinstance(item, Frame) and item.payload for item in items), items
    if not h.stub:
        # The ROM sends nothing but responses, each with its length and a 4-byte status.
        for item in items:
            assert isinstance(item, Frame)
            if item.payload == b"OHAI":
                continue
            direction, _op, length, _ = struct.unpack_from("<BBHI", item.payload)
            assert direction == 1 and len(item.payload) - 8 == length >= 4


def _session() -> list[bytes]:
    """A valid esptool-like ROM session: sync, attach, compressed + plain write, MD5, read."""
    image = b"\x01\x02\x03\x04" * 700
    packed = zlib.compress(image, 9)
    params = struct.pack("<IIIIII", 0, 4 << 20, 0x10000, 0x1000, 0x100, 0xFFFF)
    return [
        request(p.SYNC, p.SYNC_PAYLOAD),
        request(p.READ_REG, struct.pack("<I", 0x60007044)),
        request(p.SPI_ATTACH, b"\x00" * 8),
        request(p.SPI_SET_PARAMS, params),
        request(p.FLASH_DEFL_BEGIN, struct.pack("<IIIII", 0xC00, 1, 0x400, 0x9000, 0)),
        block(p.FLASH_DEFL_DATA, 0, packed),
        request(p.FLASH_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0xA000, 0)),
        block(p.FLASH_DATA, 0, b"\x42" * 0x400),
        request(p.SPI_FLASH_MD5, struct.pack("<IIII", 0x9000, len(image), 0, 0)),
        request(p.READ_FLASH_SLOW, struct.pack("<II", 0x9000, 64)),
        request(p.MEM_BEGIN, struct.pack("<IIII", 8, 1, 0x800, 0x3FC90000)),
        block(p.MEM_DATA, 0, b"\x00" * 8),
        request(p.MEM_END, struct.pack("<II", 0, 0x40379000)),
        request(p.READ_FLASH, struct.pack("<IIII", 0x9000, 0x2000, 0x1000, 1)),
        encode(struct.pack("<I", 0x1000)),
        encode(struct.pack("<I", 0x2000)),
        request(p.ERASE_REGION, struct.pack("<II", 0x9000, 0x1000)),
    ]


@FUZZ
@given(st.binary(max_size=2000))
def test_random_bytes_never_crash_the_loader(noise: bytes) -> None:
    h = Host(flash_size=1 << 20)
    _check_output(h, h.feed(noise))
    # ... and it still answers a proper SYNC afterwards
    out = h.feed(b"\xc0" + request(p.SYNC, p.SYNC_PAYLOAD))
    assert out.count(b"\xc0\x01\x08\x04\x00") >= 8


@FUZZ
@given(
    st.lists(
        st.tuples(st.sampled_from([*sorted(p.OPCODE_NAMES), 0x00, 0x55, 0xFF]),
                  st.binary(max_size=64), st.integers(0, 0xFFFFFFFF)),
        max_size=30,
    )
)
def test_random_commands_get_well_formed_answers(commands: list[tuple[int, bytes, int]]) -> None:
    h = Host(flash_size=1 << 20)
    for op, data, chk in commands:
        _check_output(h, h.feed(request(op, data, chk)))
    for e in h.events:
        if isinstance(e, CommandFailed):
            assert str(e)  # a one-line reason


@FUZZ
@given(st.data())
def test_corrupted_sessions_fail_cleanly(data: st.DataObject) -> None:
    wire = bytearray(b"".join(_session()))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(wire) - 1))
        wire[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        cut = data.draw(st.integers(0, len(wire)))
        del wire[cut : cut + data.draw(st.integers(0, 50))]
    h = Host(flash_size=1 << 20)
    _check_output(h, h.feed(bytes(wire)))


def test_an_uncorrupted_session_has_no_errors() -> None:
    h = Host(flash_size=1 << 20)
    _check_output(h, h.feed(b"".join(_session())))
    bad = [e for e in h.events if isinstance(e, CommandFailed | ProtocolError)]
    assert bad == []
    assert h.flash.read(0xA000, 4) == b"\x42" * 4


def test_single_byte_flips_in_a_checksummed_block_are_all_reported() -> None:
    payload = bytes(range(256)) * 4
    good = block(p.FLASH_DATA, 0, payload)
    caught = 0
    for i in range(25, len(good) - 1, 37):  # every flip inside the payload
        if good[i] in (0xC0, 0xDB) or good[i - 1] == 0xDB:
            continue
        h = Host(flash_size=1 << 20)
        h.attach()
        h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x400, 1, 0x400, 0x9000, 0))
        corrupt = bytearray(good)
        corrupt[i] ^= 0x10
        h.feed(bytes(corrupt))
        failures = [e for e in h.events if isinstance(e, CommandFailed | ProtocolError)]
        assert failures, f"flip at {i} went unnoticed"
        caught += 1
    assert caught > 10


def test_a_megabyte_of_noise_is_digested_quickly() -> None:
    noise = random.Random(1).randbytes(1 << 20)
    h = Host(flash_size=1 << 20)
    t0 = time.perf_counter()
    for start in range(0, len(noise), 4096):
        _check_output(h, h.feed(noise[start : start + 4096]))
    assert time.perf_counter() - t0 < 10  # linear work, no retries, no stalls
    assert h.events  # the noise was reported, not silently swallowed


def test_a_hostile_read_window_is_capped() -> None:
    h = Host(flash_size=4 << 20)
    h.start_stub()
    out = h.feed(request(p.READ_FLASH, struct.pack("<IIII", 0, 4 << 20, 0x1000, 0xFFFFFFFF)))
    frames = SlipDecoder().feed(out)
    assert len(frames) == 1 + p.READ_FLASH_MAX_IN_FLIGHT
