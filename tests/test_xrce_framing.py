"""Serial framing of Micro-XRCE-DDS: vectors, round trips, resynchronisation and fuzzing.

Vectors come from eProsima/Micro-XRCE-DDS-Client
``src/c/profile/transport/stream_framing/stream_framing_protocol.c`` (layout, escaping of every
byte after the flag, CRC over the payload only, low byte first) and from the fact sheet's
observed dump (shared/reference/xrce-dds.md section 1).
"""

from __future__ import annotations

import random
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.xrce.framing import (
    Frame,
    FrameDecoder,
    FramingError,
    crc16_arc,
    crc16_arc_reference,
    encode_frame,
)

pytestmark = pytest.mark.req("NET-UROS")

# Fact sheet section 1, "Observed ping frame from client address 1" (a CREATE_CLIENT login).
OBSERVED_LOGIN_FRAME = bytes.fromhex(
    "7E 01 00 18 00 80 00 00 00 00 01 10 00 58 52 43 45 01 00 01 0F AA AA BB BB 81 00 FC 01 3D 01"
)


def test_crc16_arc_check_value() -> None:
    # CRC-16/ARC catalogue check value; eProsima's crc16_table is the reflected 0x8005 table.
    assert crc16_arc(b"123456789") == 0xBB3D
    assert crc16_arc_reference(b"123456789") == 0xBB3D
    assert crc16_arc(b"") == 0


@settings(deadline=None)
@given(st.binary(max_size=300))
def test_fast_crc_matches_the_crc_package(data: bytes) -> None:
    assert crc16_arc(data) == crc16_arc_reference(data)


def test_crc_can_be_continued() -> None:
    assert crc16_arc(b"6789", crc16_arc(b"12345")) == 0xBB3D


def test_encode_matches_observed_login_frame() -> None:
    payload = OBSERVED_LOGIN_FRAME[5:-2]
    assert encode_frame(payload, src_addr=1, dst_addr=0) == OBSERVED_LOGIN_FRAME


def test_decode_observed_login_frame() -> None:
    dec = FrameDecoder(local_addr=0)
    frames = dec.feed(OBSERVED_LOGIN_FRAME)
    assert frames == [Frame(1, 0, OBSERVED_LOGIN_FRAME[5:-2])]
    assert dec.stats.frames_ok == 1 and dec.stats.bad_frames == 0


def test_escaping_covers_header_payload_and_crc() -> None:
    # Source address 0x7E, destination 0x7D and a payload holding both flags: every one of
    # them escaped as 7D, b ^ 0x20 (uxr_add_next_octet).
    frame = encode_frame(b"\x7e\x7d\x00", src_addr=0x7E, dst_addr=0x7D)
    crc = crc16_arc(b"\x7e\x7d\x00")
    expected = bytearray(b"\x7e\x7d\x5e\x7d\x5d\x03\x00\x7d\x5e\x7d\x5d\x00")
    for b in (crc & 0xFF, crc >> 8):
        expected += bytes([0x7D, b ^ 0x20]) if b in (0x7E, 0x7D) else bytes([b])
    assert frame == bytes(expected)
    assert 0x7E not in frame[1:]
    assert FrameDecoder(local_addr=0x7D).feed(frame) == [Frame(0x7E, 0x7D, b"\x7e\x7d\x00")]


def test_encode_rejects_oversize_payload_and_bad_address() -> None:
    with pytest.raises(FramingError, match="exceeds"):
        encode_frame(bytes(0x10000), 0, 0)
    with pytest.raises(FramingError, match="address"):
        encode_frame(b"x", 256, 0)


@settings(deadline=None)
@given(
    st.lists(st.tuples(st.binary(max_size=200), st.integers(0, 255)), max_size=8),
    st.randoms(use_true_random=False),
)
def test_round_trip_through_arbitrary_chunking(
    items: list[tuple[bytes, int]], rnd: random.Random
) -> None:
    stream = b"".join(encode_frame(p, src, 0) for p, src in items)
    dec = FrameDecoder(local_addr=0)
    got: list[Frame] = []
    pos = 0
    while pos < len(stream):
        step = rnd.randint(1, 17)
        got.extend(dec.feed(stream[pos : pos + step]))
        pos += step
    assert got == [Frame(src, 0, p) for p, src in items]
    assert dec.stats.bad_frames == 0


def test_wrong_destination_is_counted_and_dropped() -> None:
    dec = FrameDecoder(local_addr=0)
    frames = dec.feed(encode_frame(b"for someone else", 0, 5) + encode_frame(b"mine", 1, 0))
    assert frames == [Frame(1, 0, b"mine")]
    assert dec.stats.wrong_destination == 1


def test_sniffer_accepts_any_destination() -> None:
    dec = FrameDecoder(local_addr=None)
    assert dec.feed(encode_frame(b"x", 3, 9)) == [Frame(3, 9, b"x")]


def test_too_long_is_counted_and_resynchronises() -> None:
    dec = FrameDecoder(local_addr=0, max_payload=16)
    frames = dec.feed(encode_frame(bytes(17), 0, 0) + encode_frame(bytes(16), 0, 0))
    assert frames == [Frame(0, 0, bytes(16))]
    assert dec.stats.too_long == 1


def test_crc_error_is_counted_and_dropped() -> None:
    good = bytearray(encode_frame(b"hello", 0, 0))
    good[6] ^= 0x01  # flip a payload bit
    dec = FrameDecoder(local_addr=0)
    assert dec.feed(bytes(good) + encode_frame(b"after", 0, 0)) == [Frame(0, 0, b"after")]
    assert dec.stats.crc_errors == 1


def test_flag_mid_frame_aborts_and_restarts() -> None:
    cut = encode_frame(b"0123456789", 0, 0)[:9]
    dec = FrameDecoder(local_addr=0)
    assert dec.feed(cut + encode_frame(b"ok", 0, 0)) == [Frame(0, 0, b"ok")]
    assert dec.stats.truncated == 1


def test_escaped_flag_aborts_like_eprosima() -> None:
    # uxr_get_next_octet: 7D followed by 7E is not data; the 7E starts a new frame.
    frame = encode_frame(b"ok", 0, 0)
    dec = FrameDecoder(local_addr=0)
    assert dec.feed(b"\x7e\x00\x00\x05\x7d" + frame) == [Frame(0, 0, b"ok")]


def test_garbage_between_frames_is_discarded() -> None:
    dec = FrameDecoder(local_addr=0)
    frames = dec.feed(b"\x01\x02\x03" + encode_frame(b"a", 0, 0) + b"zz" + encode_frame(b"b", 0, 0))
    assert [f.payload for f in frames] == [b"a", b"b"]
    assert dec.stats.bytes_discarded == 5


def test_empty_payload_frame() -> None:
    assert FrameDecoder(local_addr=0).feed(encode_frame(b"", 2, 0)) == [Frame(2, 0, b"")]


@settings(deadline=None, max_examples=300)
@given(st.binary(max_size=2000))
def test_fuzz_random_bytes_never_crash(data: bytes) -> None:
    dec = FrameDecoder(local_addr=0, max_payload=512)
    for frame in dec.feed(data):
        # Anything accepted really did pass the CRC and the bounds.
        assert len(frame.payload) <= 512
        assert frame.dst_addr == 0
    assert dec.stats.bytes_in == len(data)


def test_fuzz_noise_around_good_frames_recovers_every_untouched_frame() -> None:
    rng = random.Random(5)
    payloads = [rng.randbytes(rng.randint(1, 120)) for _ in range(300)]
    stream = bytearray()
    clean: list[bytes] = []
    for p in payloads:
        stream += rng.randbytes(rng.randint(0, 20)).replace(b"\x7e", b"")  # noise, no flags
        stream += encode_frame(p, 1, 0)
        clean.append(p)
    dec = FrameDecoder(local_addr=0)
    start = time.perf_counter()
    got = [f.payload for f in dec.feed(bytes(stream))]
    assert time.perf_counter() - start < 2.0  # linear time, no hang
    assert got == clean


def test_fuzz_corruption_is_counted_never_delivered_wrong() -> None:
    rng = random.Random(11)
    payloads = [rng.randbytes(rng.randint(1, 60)) for _ in range(400)]
    stream = bytearray(b"".join(encode_frame(p, 1, 0) for p in payloads))
    for _ in range(200):
        stream[rng.randrange(len(stream))] ^= 1 << rng.randrange(8)
    dec = FrameDecoder(local_addr=0)
    got = [f.payload for f in dec.feed(bytes(stream))]
    sent = set(payloads)
    # CRC-16 lets through about 1 in 65536 corrupted frames; with ~200 hits none should pass.
    assert all(p in sent for p in got)
    assert len(got) < len(payloads)
    assert dec.stats.bad_frames > 0
    assert dec.stats.frames_ok == len(got)


def _reference_decode(data: bytes, local: int, max_payload: int) -> list[Frame]:
    """A deliberately naive decoder: split on flags, unescape, then check each candidate."""
    frames: list[Frame] = []
    # A 7D right before a flag (an escape broken by the flag) just ends the chunk, which is
    # eProsima's "7D 7E aborts" rule.
    for chunk in data.split(b"\x7e")[1:]:
        out = bytearray()
        esc = False
        for b in chunk:
            if esc:
                out.append(b ^ 0x20)
                esc = False
            elif b == 0x7D:
                esc = True
            else:
                out.append(b)
        if len(out) < 4 or out[1] != local:
            continue
        length = out[2] | (out[3] << 8)
        if length > max_payload or len(out) < 6 + length:
            continue
        payload = bytes(out[4 : 4 + length])
        crc = out[4 + length] | (out[5 + length] << 8)
        if crc == crc16_arc(payload):
            frames.append(Frame(out[0], out[1], payload))
    return frames


@settings(deadline=None, max_examples=300)
@given(
    st.lists(
        st.one_of(
            st.tuples(st.just("frame"), st.binary(max_size=80), st.integers(0, 2)),
            st.tuples(st.just("noise"), st.binary(max_size=12), st.just(0)),
        ),
        max_size=12,
    ),
    st.lists(st.integers(0, 10_000), max_size=4),
)
def test_decoder_agrees_with_a_naive_reference(
    parts: list[tuple[str, bytes, int]], flips: list[int]
) -> None:
    stream = bytearray()
    for kind, data, dst in parts:
        stream += encode_frame(data, 1, dst) if kind == "frame" else data
    for f in flips:
        if stream:
            stream[f % len(stream)] ^= 1 << (f % 8)
    got = FrameDecoder(local_addr=0, max_payload=64).feed(bytes(stream))
    # The reference ignores bytes after a frame's CRC up to the next flag; so does ours.
    assert got == _reference_decode(bytes(stream), 0, 64)
