"""SLIP framing of the ROM loader: escapes, resynchronisation, limits."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from rig.rom.slip import Frame, FramingError, SlipDecoder, encode


def test_encode_escapes_end_and_esc_bytes() -> None:
    assert encode(b"\x01\xc0\x02\xdb\x03") == b"\xc0\x01\xdb\xdc\x02\xdb\xdd\x03\xc0"


def test_back_to_back_frames_decode_and_empty_frames_are_skipped() -> None:
    d = SlipDecoder()
    wire = encode(b"one") + encode(b"two") + b"\xc0\xc0"
    assert d.feed(wire) == [Frame(b"one"), Frame(b"two")]


def test_noise_before_the_first_delimiter_is_counted_not_framed() -> None:
    d = SlipDecoder()
    assert d.feed(b"boot noise" + encode(b"x")) == [Frame(b"x")]
    assert d.noise_bytes == len(b"boot noise")


def test_invalid_escape_drops_the_frame_and_the_next_one_still_decodes() -> None:
    d = SlipDecoder()
    events = d.feed(b"\xc0ab\xdb\x00cd\xc0" + encode(b"ok"))
    assert isinstance(events[0], FramingError) and "escape" in events[0].reason
    assert events[1:] == [Frame(b"ok")]
    assert isinstance(d.feed(b"\xc0ab\xdb\xc0")[0], FramingError)  # escape cut by the end


def test_oversized_frame_is_dropped_without_buffering_it() -> None:
    d = SlipDecoder(max_frame=16)
    events = d.feed(b"\xc0" + b"A" * 10)
    assert events == []
    events = d.feed(b"A" * 1000 + b"\xc0" + encode(b"fine"))
    assert isinstance(events[0], FramingError) and "longer" in events[0].reason
    assert events[1:] == [Frame(b"fine")]


def test_reset_forgets_a_partial_frame() -> None:
    d = SlipDecoder()
    d.feed(b"\xc0half")
    d.reset()
    assert d.feed(b"rest\xc0" + encode(b"new")) == [Frame(b"new")]


@given(st.lists(st.binary(min_size=1, max_size=300), max_size=8), st.data())
def test_any_frames_survive_any_split_of_the_stream(
    frames: list[bytes], data: st.DataObject
) -> None:
    wire = b"".join(encode(f) for f in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=10)))
    d = SlipDecoder()
    out = []
    last = 0
    for cut in [*cuts, len(wire)]:
        out += d.feed(wire[last:cut])
        last = cut
    assert out == [Frame(f) for f in frames]
