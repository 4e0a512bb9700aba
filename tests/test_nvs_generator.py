"""The NVS port against Espressif's esp-idf-nvs-partition-gen: read its images value for value,
and write the same bytes for the same content."""

from __future__ import annotations

import base64
import csv
import random
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_ref.nvs import ItemType, Nvs
from firmware_ref.nvs.format import (
    ENTRY_COUNT,
    NVS_VERSION_1,
    NVS_VERSION_2,
    PAGE_SIZE,
    Entry,
    EntryState,
    PageHeader,
    PageState,
    bitmap_get,
    entry_offset,
)
from firmware_ref.nvs.image import BufferFlash, NvsImage, build_image, read_image

Row = tuple[str, str, str, str]


def generate(tmp_path: Path, rows: list[Row], size: int = 0x6000, version: int = 2) -> bytes:
    """Run Espressif's generator on a CSV of ``rows`` (key, type, encoding, value)."""
    csv_path = tmp_path / "in.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["key", "type", "encoding", "value"])
        writer.writerows(rows)
    out = tmp_path / "out.bin"
    out.unlink(missing_ok=True)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "esp_idf_nvs_partition_gen",
            "generate",
            "--version",
            str(version),
            str(csv_path),
            str(out),
            hex(size),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=False,
    )
    assert out.exists(), f"generator failed: {result.stdout}{result.stderr}"
    image = out.read_bytes()
    assert len(image) == size
    return image


def expected_from_rows(rows: list[Row], base: Path) -> NvsImage:
    """What the CSV means, decoded independently of the port."""
    result: NvsImage = {}
    namespace = ""
    for key, kind, encoding, value in rows:
        if kind == "namespace":
            namespace = key
            result.setdefault(key, {})
            continue
        entry: tuple[str, int | str | bytes]
        if kind == "file":
            entry = ("blob", (base / value).read_bytes())
        elif encoding in ("u8", "i8", "u16", "i16", "u32", "i32", "u64", "i64"):
            entry = (encoding, int(value))
        elif encoding == "string":
            entry = ("string", value)
        elif encoding == "hex2bin":
            entry = ("blob", bytes.fromhex(value))
        elif encoding == "base64":
            entry = ("blob", base64.b64decode(value))
        else:
            raise AssertionError(encoding)
        result[namespace][key] = entry
    return result


def page_structure(image: bytes) -> list[tuple[str, int | None, int | None]]:
    """(state, seq, version) of each page, checking every header and entry CRC on the way."""
    pages = []
    for p in range(len(image) // PAGE_SIZE):
        raw = image[p * PAGE_SIZE : (p + 1) * PAGE_SIZE]
        if raw == b"\xff" * PAGE_SIZE:
            pages.append(("EMPTY", None, None))
            continue
        header = PageHeader.from_bytes(raw)
        assert header.crc_ok, f"page {p} header CRC"
        bitmap = raw[32:64]
        i = 0
        while i < ENTRY_COUNT:
            state = bitmap_get(bitmap, i)
            if state == EntryState.EMPTY:
                # once empty, the rest of the page is empty and blank
                assert all(bitmap_get(bitmap, j) == EntryState.EMPTY for j in range(i, ENTRY_COUNT))
                assert raw[entry_offset(i) :] == b"\xff" * (PAGE_SIZE - entry_offset(i))
                break
            assert state == EntryState.WRITTEN
            entry = Entry.from_bytes(raw[entry_offset(i) : entry_offset(i) + 32])
            assert entry.is_consistent(i), f"page {p} entry {i}"
            i += entry.span
        pages.append((PageState(header.state).name, header.seq, header.version))
    return pages


INTEGER_ROWS: list[Row] = [("ints", "namespace", "", "")]
for _name, _lo, _hi in (
    ("u8", 0, 0xFF),
    ("i8", -0x80, 0x7F),
    ("u16", 0, 0xFFFF),
    ("i16", -0x8000, 0x7FFF),
    ("u32", 0, 0xFFFFFFFF),
    ("i32", -0x80000000, 0x7FFFFFFF),
    ("u64", 0, 0xFFFFFFFFFFFFFFFF),
    ("i64", -0x8000000000000000, 0x7FFFFFFFFFFFFFFF),
):
    INTEGER_ROWS += [
        (f"{_name}_min", "data", _name, str(_lo)),
        (f"{_name}_max", "data", _name, str(_hi)),
        (f"{_name}_one", "data", _name, "1"),
    ]
    if _lo < 0:
        INTEGER_ROWS.append((f"{_name}_neg1", "data", _name, "-1"))


def test_integers_of_every_width_and_sign_at_their_extremes(tmp_path: Path) -> None:
    image = generate(tmp_path, INTEGER_ROWS)
    assert read_image(image) == expected_from_rows(INTEGER_ROWS, tmp_path)
    nvs = Nvs(BufferFlash(image))
    assert nvs.get_i64("ints", "i64_min") == -(2**63)
    assert nvs.get_u64("ints", "u64_max") == 2**64 - 1
    assert nvs.get("ints", "i8_neg1") == (ItemType.I8, -1)
    assert build_image(read_image(image), 0x6000) == image


STRING_ROWS: list[Row] = [
    ("text", "namespace", "", ""),
    ("empty", "data", "string", ""),
    ("one", "data", "string", "x"),
    ("utf8", "data", "string", "Grüße, ロボット"),
    ("long", "data", "string", "".join(random.Random(3).choice("abcdef") for _ in range(3967))),
    ("after", "data", "string", "follows the long one"),
]


def test_strings_empty_one_char_and_the_longest(tmp_path: Path) -> None:
    image = generate(tmp_path, STRING_ROWS)
    values = read_image(image)
    assert values == expected_from_rows(STRING_ROWS, tmp_path)
    # 3968 bytes with its NUL: the longest string the generator fits on one page (its own
    # off-by-one rule, see docs/nvs-layout.md); the port itself takes up to 4000.
    assert len(str(values["text"]["long"][1])) == 3967
    pages = page_structure(image)
    # the long string took a page of its own
    assert [state for state, _, _ in pages[:4]] == ["FULL", "FULL", "ACTIVE", "EMPTY"]


def test_long_blobs_across_pages_in_every_encoding(tmp_path: Path) -> None:
    rng = random.Random(7)
    (tmp_path / "blob.bin").write_bytes(rng.randbytes(9500))
    rows: list[Row] = [
        ("blobs", "namespace", "", ""),
        ("small", "data", "hex2bin", "00ff10"),
        ("hex", "data", "hex2bin", rng.randbytes(5120).hex()),
        ("b64", "data", "base64", base64.b64encode(rng.randbytes(4500)).decode()),
        ("file", "file", "binary", "blob.bin"),
        ("tail", "data", "u8", "7"),
    ]
    image = generate(tmp_path, rows, size=0x8000)
    assert read_image(image) == expected_from_rows(rows, tmp_path)
    # Chunks span pages: the blob index entries are on a later page than their first chunk.
    chunk_pages = set()
    for p in range(8):
        raw = image[p * PAGE_SIZE : (p + 1) * PAGE_SIZE]
        for i in range(ENTRY_COUNT):
            if bitmap_get(raw[32:64], i) == EntryState.WRITTEN:
                e = Entry.from_bytes(raw[entry_offset(i) : entry_offset(i) + 32])
                if e.type == ItemType.BLOB_DATA and e.key == b"file" and e.is_consistent(i):
                    chunk_pages.add(p)
    assert len(chunk_pages) >= 3
    assert build_image(read_image(image), 0x8000) == image


def test_blob_edge_sizes(tmp_path: Path) -> None:
    rows: list[Row] = [
        ("edge", "namespace", "", ""),
        ("empty", "data", "hex2bin", ""),
        ("exact", "data", "hex2bin", "ab" * 32),
        ("page", "data", "hex2bin", "cd" * 4000),
    ]
    image = generate(tmp_path, rows)
    assert read_image(image) == expected_from_rows(rows, tmp_path)


def test_many_namespaces(tmp_path: Path) -> None:
    rows: list[Row] = []
    for n in range(60):
        rows.append((f"ns{n:02d}", "namespace", "", ""))
        rows.append(("value", "data", "u16", str(n * 1000)))
        rows.append(("name", "data", "string", f"namespace number {n}"))
    image = generate(tmp_path, rows)
    values = read_image(image)
    assert values == expected_from_rows(rows, tmp_path)
    assert len(values) == 60
    assert build_image(values, 0x6000) == image
    nvs = Nvs(BufferFlash(image))
    assert nvs.namespaces()["ns59"] == 60
    assert nvs.stats().namespace_count == 60


def test_full_partition(tmp_path: Path) -> None:
    # 5 usable pages x 126 entries = 630: the namespace entry plus 629 integers fill them all.
    rows: list[Row] = [("full", "namespace", "", "")]
    rows += [(f"k{n}", "data", "u32", str(n * 7919)) for n in range(629)]
    image = generate(tmp_path, rows)
    assert read_image(image) == expected_from_rows(rows, tmp_path)
    assert [s for s, _, _ in page_structure(image)] == ["FULL"] * 4 + ["ACTIVE", "EMPTY"]
    assert build_image(expected_from_rows(rows, tmp_path), 0x6000) == image
    nvs = Nvs(BufferFlash(image))
    assert nvs.stats().used_entries == 630
    # One more key cannot fit: nothing is erased, so there is nothing to reclaim.
    from firmware_ref.nvs import NvsNoSpace

    with pytest.raises(NvsNoSpace):
        nvs.set_u32("full", "one_more", 1)
    assert nvs.get_u32("full", "k628") == 628 * 7919
    # Overwriting an existing key still works once the old copies can be reclaimed.
    nvs2 = Nvs(BufferFlash(image))
    nvs2.erase_key("full", "k0")
    nvs2.set_u32("full", "one_more", 1)
    assert nvs2.get_u32("full", "one_more") == 1
    assert nvs2.get_u32("full", "k628") == 628 * 7919


def test_generator_wifi_keys(tmp_path: Path) -> None:
    rows: list[Row] = [
        ("nvs.net80211", "namespace", "", ""),
        ("sta.ssid", "data", "string", "bench-ap"),
        ("sta.pswd", "data", "string", "correct horse battery"),
    ]
    image = generate(tmp_path, rows)
    values = read_image(image)["nvs.net80211"]
    assert values["sta.ssid"] == ("string", "bench-ap")
    assert values["sta.pswd"] == ("string", "correct horse battery")
    # the extras the generator adds for the Wi-Fi driver
    assert values["sta.apinfo"] == ("blob", b"\xff" * 140)
    assert values["sta.pmk"] == ("blob", b"\x00" * 32)
    assert values["sta.apsw"] == ("blob", b"\x00\x00")


def test_version_1_image_with_legacy_blobs(tmp_path: Path) -> None:
    rows: list[Row] = [
        ("legacy", "namespace", "", ""),
        ("blob", "data", "hex2bin", "0102" * 500),
        ("num", "data", "i32", "-5"),
    ]
    image = generate(tmp_path, rows, version=1)
    assert page_structure(image)[0][2] == NVS_VERSION_1
    raw = image[entry_offset(1) : entry_offset(1) + 32]
    assert Entry.from_bytes(raw).type == ItemType.BLOB  # the legacy single-entry blob type
    assert read_image(image) == expected_from_rows(rows, tmp_path)
    # Updating a legacy blob writes the version-2 form and drops the legacy item.
    flash = BufferFlash(image)
    nvs = Nvs(flash)
    nvs.set_blob("legacy", "blob", b"new")
    assert Nvs(flash).get_blob("legacy", "blob") == b"new"
    assert [e.key for e in Nvs(flash).entries("legacy")] == ["num", "blob"]


def test_my_images_follow_the_generator_layout(tmp_path: Path) -> None:
    values: NvsImage = {
        "security": {"dtls_id": ("string", "robot-AABBCCDDEEFF"), "dtls_psk": ("blob", b"k" * 32)},
        "safety": {"speed_lim": ("u32", 1000), "relay_faults": ("u8", 0)},
        "big": {"b": ("blob", bytes(range(256)) * 30)},
    }
    mine = build_image(values, 0x6000)
    structure = page_structure(mine)
    used = [s for s in structure if s[0] != "EMPTY"]
    assert [s[0] for s in used] == ["FULL"] * (len(used) - 1) + ["ACTIVE"]
    assert [s[1] for s in used] == list(range(len(used)))  # seq numbers from 0, like ESP-IDF
    assert {s[2] for s in used} == {NVS_VERSION_2}
    assert structure[len(used) :] == [("EMPTY", None, None)] * (6 - len(used))
    rows: list[Row] = []
    for ns, keys in values.items():
        rows.append((ns, "namespace", "", ""))
        for key, (kind, value) in keys.items():
            if kind == "blob":
                assert isinstance(value, bytes)
                rows.append((key, "data", "hex2bin", value.hex()))
            else:
                rows.append((key, "data", "string" if kind == "string" else kind, str(value)))
    assert generate(tmp_path, rows) == mine


def test_documented_layout_difference_strings_ending_on_the_last_entry(tmp_path: Path) -> None:
    # The generator never lets an item end on a page's last entry; ESP-IDF (and this port)
    # does. Values still read the same both ways.
    rows: list[Row] = [("gap", "namespace", "", "")]
    rows += [(f"k{n}", "data", "u8", str(n)) for n in range(92)]
    rows.append(("s", "data", "string", "y" * 999))  # 1000 bytes: 1 + 32 entries, 93..125
    image = generate(tmp_path, rows)
    mine = build_image(expected_from_rows(rows, tmp_path), 0x6000)
    assert mine != image
    assert read_image(mine) == read_image(image) == expected_from_rows(rows, tmp_path)
    # the generator moved the string to page 1; the port kept it on page 0
    assert struct.unpack_from("<I", image, 0)[0] == PageState.FULL
    assert struct.unpack_from("<I", mine, 0)[0] == PageState.ACTIVE


def test_the_port_keeps_writing_into_generator_images(tmp_path: Path) -> None:
    image = generate(tmp_path, STRING_ROWS + INTEGER_ROWS)
    flash = BufferFlash(image)
    nvs = Nvs(flash)
    for n in range(300):  # forces page changes and reclaims of the generator's pages
        nvs.set_u32("text", "counter", n)
        nvs.set_str("text", "one", f"value {n}")
    reread = read_image(flash.snapshot())
    assert reread["text"]["counter"] == ("u32", 299)
    assert reread["text"]["long"] == dict(expected_from_rows(STRING_ROWS, tmp_path)["text"])["long"]
    assert reread["ints"] == expected_from_rows(INTEGER_ROWS, tmp_path)["ints"]


# -- property: random content through the generator's Python API and through the port ------

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_INT_RANGES = {
    "u8": (0, 2**8 - 1),
    "i8": (-(2**7), 2**7 - 1),
    "u16": (0, 2**16 - 1),
    "i16": (-(2**15), 2**15 - 1),
    "u32": (0, 2**32 - 1),
    "i32": (-(2**31), 2**31 - 1),
    "u64": (0, 2**64 - 1),
    "i64": (-(2**63), 2**63 - 1),
}
_names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=15)
_value = st.one_of(
    *[st.tuples(st.just(name), st.integers(lo, hi)) for name, (lo, hi) in _INT_RANGES.items()],
    st.tuples(st.just("string"), st.text(alphabet="xyz Ünicode", max_size=600)),
    st.tuples(st.just("blob"), st.binary(max_size=5000)),
)
_content = st.dictionaries(
    _names.filter(lambda n: not n.startswith(("sta.", "ap."))),
    st.dictionaries(_names.filter(lambda n: "." not in n), _value, min_size=1, max_size=6),
    min_size=1,
    max_size=4,
)


def generate_in_process(values: NvsImage, size: int) -> bytes:
    """Espressif's generator through its Python API (what provisioning uses), no CSV."""
    import io

    from esp_idf_nvs_partition_gen import nvs_partition_gen as gen

    out = io.BytesIO()
    nvs = gen.nvs_open(out, size - PAGE_SIZE, gen.Page.VERSION2)
    for namespace, keys in values.items():
        gen.write_entry(nvs, namespace, "namespace", "", "")
        for key, (kind, value) in keys.items():
            if kind == "blob":
                assert isinstance(value, bytes)
                gen.write_entry(nvs, key, "data", "hex2bin", value.hex())
            else:
                gen.write_entry(nvs, key, "data", kind, str(value))
    gen.nvs_close(nvs)
    return out.getvalue()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_content)
def test_random_content_reads_the_same_from_both_writers(values: NvsImage) -> None:
    size = 0x8000
    try:
        theirs = generate_in_process(values, size)
    except Exception:  # the generator's own size errors (it raises bare RuntimeErrors)
        theirs = None
    try:
        mine = build_image(values, size)
    except Exception as exc:
        from firmware_ref.nvs import NvsError

        assert isinstance(exc, NvsError)
        assert theirs is None or "full" in str(exc) or "room" in str(exc)
        return
    assert read_image(mine) == values
    if theirs is not None:
        assert len(theirs) == size
        assert read_image(theirs) == values
