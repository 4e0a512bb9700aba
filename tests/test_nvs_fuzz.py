"""Fuzzing the NVS loader: random and corrupted pages give a store or a typed NvsError, never
another exception or a hang; and random operation sequences agree with a dict model."""

from __future__ import annotations

import random
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_ref.nvs import Nvs, NvsError, NvsNotFound
from firmware_ref.nvs.format import (
    ENTRY_SIZE,
    FIRST_ENTRY_OFFSET,
    NVS_VERSION_2,
    PAGE_SIZE,
    Entry,
    PageHeader,
    PageState,
)
from firmware_ref.nvs.image import BufferFlash, NvsImage, build_image, read_image

PAGES = 3

REFERENCE: NvsImage = {
    "security": {
        "dtls_id": ("string", "robot-AABBCCDDEEFF"),
        "dtls_psk": ("blob", bytes(range(32))),
    },
    "safety": {"speed_lim": ("u32", 1000), "relay_latch": ("u8", 1), "neg": ("i16", -300)},
    "wifi": {"ssid": ("string", "bench"), "password": ("string", "hunter22hunter22")},
    "big": {"blob": ("blob", bytes(i % 251 for i in range(4500)))},
}
REFERENCE_IMAGE = build_image(REFERENCE, PAGES * PAGE_SIZE)


def exercise(image: bytes) -> dict[tuple[str, str], object]:
    """Load, list, read every key and write one: only NvsError may escape."""
    values: dict[tuple[str, str], object] = {}
    try:
        nvs = Nvs(BufferFlash(image))
    except NvsError as exc:
        assert str(exc) and "\n" not in str(exc)
        return values
    for info in nvs.entries():
        try:
            values[(info.namespace, info.key)] = nvs.get(info.namespace, info.key)[1]
        except NvsError as exc:
            assert str(exc) and "\n" not in str(exc)
    nvs.stats()
    try:
        nvs.set_u8("fuzz", "after", 7)
        assert nvs.get_u8("fuzz", "after") == 7
    except NvsError as exc:
        assert str(exc)
    return values


def valid_header(state: PageState, seq: int) -> bytes:
    return PageHeader(state, seq, NVS_VERSION_2).to_bytes()


def _noise(seed: int, size: int) -> bytes:
    return random.Random(seed).randbytes(size)


def _sparse(seed: int, size: int) -> bytes:
    """Mostly erased flash with a few random bytes: the near-miss a half-write leaves."""
    rng = random.Random(seed)
    raw = bytearray(b"\xff" * size)
    for _ in range(rng.randrange(1, 40)):
        raw[rng.randrange(size)] = rng.randrange(256)
    return bytes(raw)


page_bytes = st.one_of(
    st.builds(_noise, st.integers(0, 2**32), st.just(PAGE_SIZE)),
    st.builds(_sparse, st.integers(0, 2**32), st.just(PAGE_SIZE)),
    st.just(b"\xff" * PAGE_SIZE),
    # a valid header over random or sparse entries and bitmap: reaches the recovery code
    st.builds(
        lambda state, seq, body: valid_header(state, seq) + body,
        st.sampled_from([PageState.ACTIVE, PageState.FULL, PageState.FREEING]),
        st.integers(0, 5),
        st.one_of(
            st.builds(_noise, st.integers(0, 2**32), st.just(PAGE_SIZE - 32)),
            st.builds(_sparse, st.integers(0, 2**32), st.just(PAGE_SIZE - 32)),
        ),
    ),
)


@pytest.mark.timeout(120)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(page_bytes, min_size=PAGES, max_size=PAGES))
def test_random_pages_load_or_fail_with_a_typed_error(pages: list[bytes]) -> None:
    exercise(b"".join(pages))


@st.composite
def entry_soup(draw: st.DrawFn) -> bytes:
    """A valid page header and bitmap, with entries that are valid CRC-wise but nonsense."""
    seq = draw(st.integers(0, 3))
    state = draw(st.sampled_from([PageState.ACTIVE, PageState.FULL, PageState.FREEING]))
    bitmap = draw(st.binary(min_size=32, max_size=32))
    body = bytearray(b"\xff" * (PAGE_SIZE - FIRST_ENTRY_OFFSET))
    for i in range(draw(st.integers(0, 20))):
        entry = Entry(
            ns=draw(st.integers(0, 4)),
            type=draw(st.sampled_from([0x01, 0x11, 0x21, 0x41, 0x42, 0x48, 0x08, 0x77])),
            span=draw(st.integers(0, 130)),
            chunk_index=draw(st.sampled_from([0x00, 0x01, 0x80, 0xFF])),
            key=draw(st.sampled_from([b"a", b"b", b"ns1", b"\x80\xfe"])),
            data=draw(st.binary(min_size=8, max_size=8)),
        )
        body[i * ENTRY_SIZE * 3 : i * ENTRY_SIZE * 3 + ENTRY_SIZE] = entry.to_bytes()
    return valid_header(state, seq) + bitmap + bytes(body)


@pytest.mark.timeout(120)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(entry_soup(), min_size=PAGES, max_size=PAGES))
def test_crc_valid_nonsense_entries_are_handled(pages: list[bytes]) -> None:
    exercise(b"".join(pages))


@pytest.mark.timeout(120)
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(st.integers(0, PAGES * PAGE_SIZE - 1), st.integers(0, 255)),
        min_size=1,
        max_size=12,
    )
)
def test_corrupted_image_never_yields_a_wrong_value(damage: list[tuple[int, int]]) -> None:
    image = bytearray(REFERENCE_IMAGE)
    for offset, value in damage:
        image[offset] = value
    values = exercise(bytes(image))
    for (namespace, key), value in values.items():
        if (namespace, key) == ("fuzz", "after"):
            continue
        # a value is either the one written or (CRC-detected damage) missing
        assert namespace in REFERENCE and key in REFERENCE[namespace], (namespace, key)
        assert value == REFERENCE[namespace][key][1], (namespace, key)


def test_reference_image_reads_back() -> None:
    assert read_image(REFERENCE_IMAGE) == REFERENCE


def test_newer_format_version_is_refused_clearly() -> None:
    image = bytearray(REFERENCE_IMAGE)
    header = PageHeader(PageState.FULL, 0, 0xFD).to_bytes()
    image[0:32] = header
    with pytest.raises(NvsError, match="newer"):
        Nvs(BufferFlash(bytes(image)))


def test_wrong_sizes_are_refused_clearly() -> None:
    with pytest.raises(NvsError, match="whole number"):
        read_image(b"\xff" * 1000)
    with pytest.raises(NvsError, match="at least"):
        Nvs(BufferFlash(PAGE_SIZE))


def test_no_free_page_is_reported() -> None:
    # three ACTIVE/FULL pages and no free one: ESP-IDF's ESP_ERR_NVS_NO_FREE_PAGES
    pages = b""
    for seq in range(PAGES):
        pages += valid_header(PageState.FULL, seq) + b"\x00" * 32 + b"\xff" * (PAGE_SIZE - 64)
    with pytest.raises(NvsError, match="no free page"):
        Nvs(BufferFlash(pages))
    # ... but such an image can still be read
    assert read_image(pages) == {}


OPS = st.lists(
    st.tuples(
        st.sampled_from(["set", "set", "set", "erase", "reload"]),
        st.sampled_from([("a", "x"), ("a", "y"), ("b", "x"), ("b", "long"), ("c", "blob")]),
        st.one_of(
            st.tuples(st.just("u8"), st.integers(0, 255)),
            st.tuples(st.just("i64"), st.integers(-(2**63), 2**63 - 1)),
            st.tuples(st.just("string"), st.text(max_size=60)),
            st.tuples(st.just("blob"), st.binary(max_size=3000)),
        ),
    ),
    max_size=60,
)


@pytest.mark.timeout(120)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(OPS)
def test_operation_sequences_match_a_model(
    ops: list[tuple[str, tuple[str, str], tuple[str, object]]],
) -> None:
    flash = BufferFlash(4 * PAGE_SIZE)
    nvs = Nvs(flash)
    model: dict[tuple[str, str], object] = {}
    for op, (namespace, key), (type_name, value) in ops:
        if isinstance(value, str) and "\x00" in value:
            continue
        if op == "set":
            try:
                nvs.set(namespace, key, type_name, value)  # type: ignore[arg-type]
            except NvsError as exc:
                assert "no room" in str(exc) or "full" in str(exc)
                continue
            model[(namespace, key)] = value
        elif op == "erase":
            try:
                nvs.erase_key(namespace, key)
                del model[(namespace, key)]
            except NvsNotFound:
                assert (namespace, key) not in model
        else:
            nvs = Nvs(flash)
        for (ns, k), expected in model.items():
            assert nvs.get(ns, k)[1] == expected
    listed = {(e.namespace, e.key) for e in Nvs(flash).entries()}
    assert listed == set(model)


def test_struct_sanity() -> None:
    assert struct.calcsize("<BBBBI16s8s") == ENTRY_SIZE
