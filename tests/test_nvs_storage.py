"""The NVS store's API (typed get/set, erase, namespaces, listing, limits) and its targeted
recovery rules (duplicates, half-written entries, FREEING redo, orphan and mismatched blobs)."""

from __future__ import annotations

import struct

import pytest

from firmware_ref.nvs import (
    ItemType,
    Nvs,
    NvsInvalidName,
    NvsInvalidState,
    NvsInvalidValue,
    NvsKeyTooLong,
    NvsNoSpace,
    NvsNotFound,
    NvsTypeMismatch,
    NvsValueTooLong,
)
from firmware_ref.nvs.format import (
    BITMAP_OFFSET,
    CHUNK_ANY,
    ENTRY_COUNT,
    PAGE_SIZE,
    EntryState,
    PageState,
    bitmap_get,
    blob_index_entry,
    entry_offset,
    primitive_entry,
    varlen_entry,
)
from firmware_ref.nvs.image import BufferFlash
from firmware_ref.partitions import PartitionFlash, find_nvs_partition, write_partition_table
from rig.sim.flash import MemoryFlash, PowerCut


def fresh(pages: int = 3) -> tuple[BufferFlash, Nvs]:
    flash = BufferFlash(pages * PAGE_SIZE)
    return flash, Nvs(flash)


def test_every_integer_type_round_trips_and_checks_range() -> None:
    flash, nvs = fresh()
    cases = [
        ("u8", 255), ("i8", -128), ("u16", 65535), ("i16", -32768),
        ("u32", 2**32 - 1), ("i32", -(2**31)), ("u64", 2**64 - 1), ("i64", -(2**63)),
    ]  # fmt: skip
    for name, value in cases:
        nvs.set("t", name, name, value)
    again = Nvs(flash)
    for name, value in cases:
        assert again.get_typed("t", name, name) == value
    assert again.get_u8("t", "u8") == 255 and again.get_i64("t", "i64") == -(2**63)
    for name, bad in [("u8", 256), ("i8", 128), ("u16", -1), ("u64", 2**64), ("i64", 2**63)]:
        with pytest.raises(NvsInvalidValue, match="out of range"):
            nvs.set("t", name, name, bad)
    with pytest.raises(NvsInvalidValue):
        nvs.set_u8("t", "b", True)  # type: ignore[arg-type]


def test_type_mismatch_and_not_found() -> None:
    _, nvs = fresh()
    nvs.set_u16("ns", "k", 7)
    with pytest.raises(NvsTypeMismatch, match="u16, not a u32"):
        nvs.get_u32("ns", "k")
    with pytest.raises(NvsNotFound, match="ns/other"):
        nvs.get_u16("ns", "other")
    with pytest.raises(NvsNotFound, match="namespace 'nope'"):
        nvs.get_u16("nope", "k")


def test_a_key_holds_one_value_whatever_its_type() -> None:
    flash, nvs = fresh()
    nvs.set_u8("ns", "k", 1)
    nvs.set_str("ns", "k", "now a string")
    nvs.set_blob("ns", "k", b"now a blob" * 500)
    nvs.set_i8("ns", "k", -1)
    again = Nvs(flash)
    assert again.get("ns", "k") == (ItemType.I8, -1)
    assert [(e.key, e.type) for e in again.entries()] == [("k", "i8")]


def test_strings_limits_and_text() -> None:
    flash, nvs = fresh()
    nvs.set_str("s", "max", "z" * 3999)  # 4000 bytes with the NUL: ESP-IDF's limit
    assert Nvs(flash).get_str("s", "max") == "z" * 3999
    with pytest.raises(NvsValueTooLong, match="3999"):
        nvs.set_str("s", "over", "z" * 4000)
    with pytest.raises(NvsInvalidValue, match="NUL"):
        nvs.set_str("s", "nul", "a\x00b")
    nvs.set_str("s", "empty", "")
    assert Nvs(flash).get_str("s", "empty") == ""


def test_names_are_checked() -> None:
    _, nvs = fresh()
    with pytest.raises(NvsKeyTooLong, match="15"):
        nvs.set_u8("ns", "k" * 16, 1)
    with pytest.raises(NvsKeyTooLong):
        nvs.set_u8("n" * 16, "k", 1)
    with pytest.raises(NvsInvalidName):
        nvs.set_u8("ns", "", 1)
    nvs.set_u8("n" * 15, "k" * 15, 1)
    assert nvs.get_u8("n" * 15, "k" * 15) == 1


def test_blob_limits() -> None:
    flash, nvs = fresh(4)
    big = bytes(range(256)) * 46  # 11776 bytes: three pages' worth of chunks
    nvs.set_blob("b", "big", big)
    assert Nvs(flash).get_blob("b", "big") == big
    with pytest.raises(NvsValueTooLong, match="at most 12000"):
        nvs.set_blob("b", "huge", b"x" * 12001)
    nvs.set_blob("b", "empty", b"")
    assert Nvs(flash).get_blob("b", "empty") == b""


def test_unchanged_value_writes_nothing() -> None:
    flash = MemoryFlash(3 * PAGE_SIZE)
    nvs = Nvs(flash)
    nvs.set_u32("ns", "n", 5)
    nvs.set_str("ns", "s", "same")
    nvs.set_blob("ns", "b", b"blob" * 1000)
    before = flash.words_written
    nvs.set_u32("ns", "n", 5)
    nvs.set_str("ns", "s", "same")
    nvs.set_blob("ns", "b", b"blob" * 1000)
    assert flash.words_written == before


def test_erase_key_and_erase_namespace() -> None:
    flash, nvs = fresh()
    nvs.set_u8("a", "x", 1)
    nvs.set_blob("a", "blob", b"b" * 5000)
    nvs.set_u8("b", "x", 2)
    nvs.erase_key("a", "blob")
    with pytest.raises(NvsNotFound):
        nvs.erase_key("a", "blob")
    assert Nvs(flash).entries("a")[0].key == "x"
    nvs.erase_namespace("a")
    again = Nvs(flash)
    assert [(e.namespace, e.key) for e in again.entries()] == [("b", "x")]
    assert "a" in again.namespaces()  # nvs_erase_all keeps the namespace itself
    # no BLOB_DATA chunk survives the erase
    assert all(e.type != ItemType.BLOB_DATA for p in again._page_list for e in p.items.values())


def test_stats_and_reclaim_keep_one_free_page() -> None:
    flash, nvs = fresh(3)
    for n in range(2000):  # far more writes than entries: reclaim must keep up
        nvs.set_u32("c", "counter", n)
        nvs.set_u8("c", f"k{n % 10}", n % 256)
        assert len(nvs._free) >= 1
    stats = Nvs(flash).stats()
    assert stats.total_entries == 3 * ENTRY_COUNT
    assert stats.used_entries == 12  # namespace + counter + 10 keys
    assert stats.namespace_count == 1
    assert Nvs(flash).get_u32("c", "counter") == 1999


def test_namespace_limit() -> None:
    _, nvs = fresh(6)
    for n in range(254):
        nvs.set_u8(f"n{n}", "k", 1)
    with pytest.raises(NvsNoSpace, match="254"):
        nvs.set_u8("one_too_many", "k", 1)


def test_store_is_unusable_after_a_flash_failure() -> None:
    flash = MemoryFlash(3 * PAGE_SIZE)
    nvs = Nvs(flash)
    flash.fail_after(2)
    with pytest.raises(PowerCut):
        nvs.set_str("ns", "k", "value that needs several words")
    flash.fail_after(None)
    with pytest.raises(NvsInvalidState, match="reboot"):
        nvs.get_str("ns", "k")
    Nvs(flash)  # a reboot works


def test_read_only_store_refuses_writes() -> None:
    flash, nvs = fresh()
    nvs.set_u8("ns", "k", 1)
    ro = Nvs(flash, read_only=True)
    assert ro.get_u8("ns", "k") == 1
    with pytest.raises(NvsInvalidState, match="read-only"):
        ro.set_u8("ns", "k", 2)


def test_inside_the_default_partition_table() -> None:
    flash = MemoryFlash(4 * 1024 * 1024)
    write_partition_table(flash)
    window = PartitionFlash(flash, find_nvs_partition(flash))
    nvs = Nvs(window)
    nvs.set_str("security", "dtls_id", "robot-AABBCCDDEEFF")
    assert flash.read(0x9000, 4) == struct.pack("<I", PageState.ACTIVE)
    assert (
        Nvs(PartitionFlash(flash, find_nvs_partition(flash.snapshot()))).get_str(
            "security", "dtls_id"
        )
        == "robot-AABBCCDDEEFF"
    )


# -- targeted recovery cases, built entry by entry -------------------------------------------


class PageBuilder:
    """Writes raw entries into page ``n`` of a BufferFlash, like an interrupted writer would."""

    def __init__(self, flash: BufferFlash, number: int, state: PageState, seq: int) -> None:
        from firmware_ref.nvs.format import NVS_VERSION_2, PageHeader

        self.flash = flash
        self.base = number * PAGE_SIZE
        self.next = 0
        flash.write(self.base, PageHeader(state, seq, NVS_VERSION_2).to_bytes())

    def mark(self, index: int, state: EntryState) -> None:
        word_at = self.base + BITMAP_OFFSET + (index // 16) * 4
        word = int.from_bytes(self.flash.read(word_at, 4), "little")
        shift = 2 * (index % 16)
        word = (word & ~(0b11 << shift)) | (int(state) << shift)
        self.flash.write(word_at, (word & 0xFFFFFFFF).to_bytes(4, "little"))

    def put(self, raw: bytes, written: bool = True) -> int:
        index = self.next
        self.flash.write(self.base + entry_offset(index), raw)
        for i in range(len(raw) // 32):
            if written:
                self.mark(index + i, EntryState.WRITTEN)
        self.next += len(raw) // 32
        return index

    def namespace(self, name: bytes, index: int) -> None:
        self.put(primitive_entry(0, ItemType.U8, name, index).to_bytes())

    def u8(self, ns: int, key: bytes, value: int, written: bool = True) -> int:
        return self.put(primitive_entry(ns, ItemType.U8, key, value).to_bytes(), written)

    def varlen(self, ns: int, itype: ItemType, key: bytes, payload: bytes, chunk: int = CHUNK_ANY,
               data_written: bool = True) -> int:  # fmt: skip
        entry = varlen_entry(ns, itype, key, payload, chunk)
        index = self.put(entry.to_bytes())
        padded = payload + b"\xff" * (-len(payload) % 32)
        self.put(padded, written=data_written)
        return index


def test_duplicate_on_the_active_page_later_wins() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    page.u8(1, b"k", 1)
    page.u8(1, b"k", 2)  # cut came between writing this and erasing the first
    nvs = Nvs(flash)
    assert nvs.get_u8("ns", "k") == 2
    assert bitmap_get(flash.read(BITMAP_OFFSET, 32), 1) == EntryState.ERASED


def test_duplicate_across_pages_newest_page_wins() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    old = PageBuilder(flash, 1, PageState.FULL, 4)
    old.namespace(b"ns", 1)
    old.u8(1, b"k", 1)
    new = PageBuilder(flash, 0, PageState.ACTIVE, 5)
    new.varlen(1, ItemType.SZ, b"k", b"typed anew\x00")  # a type change, cut before the erase
    nvs = Nvs(flash)
    assert nvs.get_str("ns", "k") == "typed anew"
    assert [e.key for e in nvs.entries()] == ["k"]


def test_half_written_entry_is_erased_and_not_reused() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    page.u8(1, b"k", 1, written=False)  # bytes written, bitmap not yet
    nvs = Nvs(flash)
    with pytest.raises(NvsNotFound):
        nvs.get_u8("ns", "k")
    assert bitmap_get(flash.read(BITMAP_OFFSET, 32), 1) == EntryState.ERASED
    nvs.set_u8("ns", "k", 9)
    assert Nvs(flash).get_u8("ns", "k") == 9


def test_string_whose_data_was_never_marked_is_dropped() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    page.varlen(1, ItemType.SZ, b"s", b"x" * 100 + b"\x00", data_written=False)
    nvs = Nvs(flash)
    with pytest.raises(NvsNotFound):
        nvs.get_str("ns", "s")
    nvs.set_str("ns", "s", "fine")
    assert Nvs(flash).get_str("ns", "s") == "fine"


def test_blank_entry_inside_a_half_written_payload_is_not_reused() -> None:
    # A payload with a whole 0xFF entry in the middle, cut before the bitmap was updated:
    # ESP-IDF checks only the first word and would write over the garbage after it.
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    payload = b"a" * 32 + b"\xff" * 32 + b"b" * 32
    page.varlen(1, ItemType.BLOB_DATA, b"b", payload, chunk=0, data_written=False)
    nvs = Nvs(flash)
    nvs.set_str("ns", "after", "y" * 100)
    assert Nvs(flash).get_str("ns", "after") == "y" * 100


def test_interrupted_reclaim_is_redone() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    freeing = PageBuilder(flash, 0, PageState.FREEING, 0)
    freeing.namespace(b"ns", 1)
    freeing.u8(1, b"kept", 7)
    freeing.u8(1, b"gone", 1)
    freeing.mark(2, EntryState.ERASED)
    partial = PageBuilder(flash, 1, PageState.ACTIVE, 1)
    partial.namespace(b"ns", 1)  # the copy got this far
    nvs = Nvs(flash)
    assert nvs.get_u8("ns", "kept") == 7
    with pytest.raises(NvsNotFound):
        nvs.get_u8("ns", "gone")
    states = [p.state for p in nvs._pages]
    assert PageState.FREEING not in states
    assert sum(p.state == PageState.UNINITIALIZED for p in nvs._pages) >= 1


def test_orphan_chunks_and_mismatched_indexes_are_erased() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    page.varlen(1, ItemType.BLOB_DATA, b"good", b"G" * 40, chunk=0)
    page.put(blob_index_entry(1, b"good", 40, 1, 0).to_bytes())
    page.varlen(1, ItemType.BLOB_DATA, b"orphan", b"O" * 40, chunk=0x80)  # no index
    page.varlen(1, ItemType.BLOB_DATA, b"short", b"S" * 40, chunk=0)
    page.put(blob_index_entry(1, b"short", 80, 2, 0).to_bytes())  # claims 2 chunks, 80 bytes
    nvs = Nvs(flash)
    assert nvs.get_blob("ns", "good") == b"G" * 40
    assert [e.key for e in nvs.entries()] == ["good"]
    keys = {e.key for p in nvs._page_list for e in p.items.values()}
    assert keys == {b"ns", b"good"}


def test_illegal_bitmap_state_and_bad_crc_entries_are_erased() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    index = page.u8(1, b"bad", 1)
    flash.write(entry_offset(index) + 24, b"\x00")  # damage the value: CRC fails
    index2 = page.u8(1, b"ill", 1)
    page.mark(index2, EntryState.ILLEGAL)
    page.u8(1, b"ok", 3)
    nvs = Nvs(flash)
    assert [e.key for e in nvs.entries()] == ["ok"]
    bitmap = flash.read(BITMAP_OFFSET, 32)
    assert bitmap_get(bitmap, index) == bitmap_get(bitmap, index2) == EntryState.ERASED


def test_damaged_string_data_is_erased_on_read_like_esp_idf() -> None:
    flash, nvs = fresh()
    nvs.set_str("ns", "s", "hello")
    flash.write(entry_offset(2), b"\x00")  # the string's data entry (after ns + header)
    again = Nvs(flash)
    with pytest.raises(NvsNotFound, match="damaged"):
        again.get_str("ns", "s")
    assert Nvs(flash).entries() == []


def test_corrupt_page_is_erased_when_it_is_next_used() -> None:
    flash = BufferFlash(3 * PAGE_SIZE)
    flash.write(PAGE_SIZE + 100, b"\x00")  # page 1 not blank but no header: CORRUPT
    nvs = Nvs(flash)
    assert nvs._pages[1].state == PageState.CORRUPT
    for n in range(130):
        nvs.set_u8("ns", f"k{n}", n % 256)  # fills page 0, moves on to page 1
    assert Nvs(flash).get_u8("ns", "k129") == 129


def test_nvs_flash_init_finds_mounts_and_recovers() -> None:
    from firmware_ref.nvs import NvsNoFreePages
    from firmware_ref.nvs.format import NVS_VERSION_2, PageHeader
    from firmware_ref.nvs.mount import nvs_flash_init
    from firmware_ref.partitions import PartitionTableMissing

    flash = MemoryFlash(2 * 1024 * 1024)
    with pytest.raises(PartitionTableMissing):
        nvs_flash_init(flash)
    write_partition_table(flash)
    nvs_flash_init(flash).set_u8("ns", "k", 1)
    assert nvs_flash_init(flash).get_u8("ns", "k") == 1
    # every page FULL, none free: ESP_ERR_NVS_NO_FREE_PAGES, erased by the app template
    for page in range(6):
        at = 0x9000 + page * PAGE_SIZE
        flash.erase(at, PAGE_SIZE)
        flash.write(at, PageHeader(PageState.FULL, page, NVS_VERSION_2).to_bytes())
    with pytest.raises(NvsNoFreePages):
        nvs_flash_init(flash, erase_if_unusable=False)
    nvs = nvs_flash_init(flash)
    assert nvs.entries() == []
    assert flash.read(0x8000, 2) == b"\xaa\x50"  # the table itself is untouched


def test_marked_entries_past_the_first_empty_one_are_retired() -> None:
    # Bitmap states beyond the first empty entry (a data range marked last-first and cut):
    # writing over them would AND the new item into an ERASED or garbage slot.
    flash = BufferFlash(3 * PAGE_SIZE)
    page = PageBuilder(flash, 0, PageState.ACTIVE, 0)
    page.namespace(b"ns", 1)
    page.mark(5, EntryState.ERASED)
    page.mark(9, EntryState.WRITTEN)
    nvs = Nvs(flash)
    assert nvs._pages[0].next_free == 10
    nvs.set_str("ns", "s", "x" * 300)  # would have spanned entries 1..11
    assert Nvs(flash).get_str("ns", "s") == "x" * 300
