"""XCDR1 classic CDR: alignment to an origin, endianness, strings, bounds, round trips.

Layout rules follow eProsima Micro-CDR (``ucdr_serialize_*``: natural alignment relative to
the buffer origin, strings as u32 length including the NUL).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.xrce.cdr import CdrError, CdrReader, CdrWriter

pytestmark = pytest.mark.req("NET-UROS")


def test_alignment_is_relative_to_the_origin() -> None:
    w = CdrWriter()
    w.write_u8(1)
    w.write_u32(2)
    w.write_u8(3)
    w.write_f64(1.0)
    assert w.getvalue() == bytes.fromhex("01000000 02000000 03000000 00000000 000000000000f03f")
    # The same values starting 4 bytes after the origin: the u32 needs no pad after 3 bytes.
    w = CdrWriter(origin_offset=3)
    w.write_u8(1)
    w.write_u32(2)
    assert w.getvalue() == bytes.fromhex("01 02000000")


def test_big_endian() -> None:
    w = CdrWriter(little_endian=False)
    w.write_u16(0x0102)
    w.write_i32(-2)
    w.write_string("ab")
    data = w.getvalue()
    assert data == bytes.fromhex("0102 0000 fffffffe 00000003 616200")
    r = CdrReader(data, little_endian=False)
    assert (r.read_u16(), r.read_i32(), r.read_string()) == (0x0102, -2, "ab")


def test_string_layout_and_empty_string() -> None:
    w = CdrWriter()
    w.write_string("")
    w.write_string("esp32_node")
    # Fact sheet section 5: 0B 00 00 00 "esp32_node\0"
    assert (
        w.getvalue()
        == bytes.fromhex("01000000 00") + bytes(3) + bytes.fromhex("0b000000") + b"esp32_node\x00"
    )
    assert CdrReader(bytes(4)).read_string() == ""  # Fast-CDR's empty string


def test_reader_aligns_relative_to_its_origin() -> None:
    data = bytes.fromhex("aabb 01000000 0000")
    assert CdrReader(data, start=2, origin=2).read_u32() == 1  # aligned already
    assert CdrReader(data, start=2, origin=0).read_u32() == 0  # pads 2 first, reads at 4


def test_short_input_raises_typed_error() -> None:
    with pytest.raises(CdrError, match="needing 4"):
        CdrReader(b"\x01\x02").read_u32()
    with pytest.raises(CdrError):
        CdrReader(bytes.fromhex("05000000 6162")).read_string()


def test_malformed_strings_and_bools() -> None:
    with pytest.raises(CdrError, match="NUL"):
        CdrReader(bytes.fromhex("02000000 6162")).read_string()
    with pytest.raises(CdrError, match="UTF-8"):
        CdrReader(bytes.fromhex("02000000 ff00")).read_string()
    with pytest.raises(CdrError, match="boolean"):
        CdrReader(b"\x02").read_bool()
    with pytest.raises(CdrError, match="bound"):
        CdrReader(bytes.fromhex("04000000 61626300")).read_string(max_length=2)
    with pytest.raises(CdrError, match="NUL character"):
        CdrWriter().write_string("a\x00b")


def test_hostile_sequence_length_is_rejected_without_allocating() -> None:
    with pytest.raises(CdrError, match="cannot fit"):
        CdrReader(bytes.fromhex("ffff0000") + bytes(8)).read_sequence(lambda: 0)
    with pytest.raises(CdrError, match="exceeds its bound"):
        CdrReader(bytes.fromhex("ffffffff")).read_sequence(lambda: 0)
    with pytest.raises(CdrError, match="bound of 2"):
        CdrReader(bytes.fromhex("03000000 010203")).read_octets(max_length=2)


def test_out_of_range_value_is_a_cdr_error() -> None:
    with pytest.raises(CdrError, match="does not fit"):
        CdrWriter().write_u8(256)


_PRIMS = st.one_of(
    st.tuples(st.just("u8"), st.integers(0, 0xFF)),
    st.tuples(st.just("i8"), st.integers(-128, 127)),
    st.tuples(st.just("u16"), st.integers(0, 0xFFFF)),
    st.tuples(st.just("i16"), st.integers(-(2**15), 2**15 - 1)),
    st.tuples(st.just("u32"), st.integers(0, 2**32 - 1)),
    st.tuples(st.just("i32"), st.integers(-(2**31), 2**31 - 1)),
    st.tuples(st.just("u64"), st.integers(0, 2**64 - 1)),
    st.tuples(st.just("i64"), st.integers(-(2**63), 2**63 - 1)),
    st.tuples(st.just("f32"), st.floats(width=32, allow_nan=False)),
    st.tuples(st.just("f64"), st.floats(allow_nan=False)),
    st.tuples(st.just("bool"), st.booleans()),
    st.tuples(st.just("string"), st.text().filter(lambda s: "\x00" not in s)),
    st.tuples(st.just("octets"), st.binary(max_size=40)),
)


@settings(deadline=None)
@given(st.lists(_PRIMS, max_size=20), st.booleans(), st.integers(0, 7))
def test_round_trip_any_primitive_sequence(
    values: list[tuple[str, object]], little: bool, origin: int
) -> None:
    w = CdrWriter(little, origin_offset=origin)
    for kind, value in values:
        getattr(w, f"write_{kind}")(value)
    data = bytes(origin) + w.getvalue()
    r = CdrReader(data, little, start=origin)
    for kind, value in values:
        got = getattr(r, f"read_{kind}")()
        if isinstance(value, float) and math.isinf(value):
            assert got == value
        else:
            assert got == value
    assert r.at_end()


@settings(deadline=None)
@given(st.lists(st.integers(-(2**31), 2**31 - 1), max_size=30))
def test_sequence_round_trip(items: list[int]) -> None:
    w = CdrWriter()
    w.write_u8(7)
    w.write_sequence(items, w.write_i32)
    r = CdrReader(w.getvalue())
    assert r.read_u8() == 7
    assert r.read_sequence(r.read_i32) == items


@settings(deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_reader_raises_only_cdr_error(data: bytes) -> None:
    r = CdrReader(data)
    try:
        r.read_u8()
        r.read_string()
        r.read_sequence(r.read_f64)
        r.read_octets()
    except CdrError:
        pass
