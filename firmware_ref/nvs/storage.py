"""The NVS store over a flash partition: ESP-IDF v5.4's load/recovery rules, reads and writes.

It sees only a :class:`firmware_ref.hal.Flash` window whose offset 0 is the partition's first
page; partition tables, the bench and what the settings mean are someone else's business.

Write order follows ESP-IDF so that a power cut at any single word write or sector erase
leaves the old or the new value: an entry's bytes are written first and only then marked
written in the page's bitmap; an update writes the new item before erasing the old one; a
blob's index is written after all its chunks; a page being reclaimed is marked FREEING
before its live entries are copied and it is erased. :meth:`Nvs.load` repairs whatever a
cut left behind (half-written entries, duplicates, an interrupted reclaim, orphan chunks).

Where this port deliberately differs from ESP-IDF v5.4 (each makes recovery stricter,
never changes the format), see docs/nvs-layout.md: a half-written entry is detected from
all its 32 bytes, not only the first word; duplicates are resolved by (namespace, key,
chunk) whatever their types, also across pages; a key holds one value whatever its type.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from firmware_ref.hal import Flash, FlashError
from firmware_ref.nvs.errors import (
    NvsCorrupt,
    NvsInvalidState,
    NvsInvalidValue,
    NvsNewVersion,
    NvsNoFreePages,
    NvsNoSpace,
    NvsNotFound,
    NvsTypeMismatch,
    NvsValueTooLong,
)
from firmware_ref.nvs.format import (
    BITMAP_OFFSET,
    BLOB_MIN_FIRST_CHUNK,
    CHUNK_ANY,
    CHUNK_MAX_SIZE,
    ENTRY_COUNT,
    ENTRY_SIZE,
    INTEGER_TYPES,
    MAX_BLOB_CHUNKS,
    MAX_NAMESPACES,
    MAX_STRING_SIZE,
    NAME_TYPES,
    NS_INDEX,
    NVS_VERSION_2,
    PAGE_SIZE,
    TYPE_NAMES,
    VER_0_OFFSET,
    VER_1_OFFSET,
    Entry,
    EntryState,
    ItemType,
    PageHeader,
    PageState,
    bitmap_get,
    bitmap_set,
    bitmap_states,
    bitmap_word_offset,
    blob_index_entry,
    decode_primitive,
    encode_key,
    entry_offset,
    nvs_crc32,
    primitive_entry,
    varlen_entry,
)

NvsValue = int | str | bytes
_EMPTY_ENTRY = b"\xff" * ENTRY_SIZE
_EMPTY_PAGE = b"\xff" * PAGE_SIZE


class _PageFull(Exception):
    """ESP_ERR_NVS_PAGE_FULL: internal, the storage layer moves on to a new page."""


class _Page:
    """One 4096-byte sector: its header, bitmap mirror and the item headers on it."""

    def __init__(self, flash: Flash, number: int) -> None:
        self.flash = flash
        self.number = number
        self.base = number * PAGE_SIZE
        self.state = PageState.INVALID
        self.seq: int | None = None
        self.version = NVS_VERSION_2
        self._reset()

    def _reset(self) -> None:
        self.bitmap = bytearray(b"\xff" * 32)
        self.next_free = ENTRY_COUNT
        self.first_used: int | None = None
        self.used = 0
        self.erased = 0
        # item headers by entry index, ascending (writes and copies only ever append)
        self.items: dict[int, Entry] = {}
        # (ns, key, chunk) -> indices holding it, ascending (two only between write and erase)
        self._by_key: dict[tuple[int, bytes, int], list[int]] = {}

    def add(self, index: int, entry: Entry) -> None:
        self.items[index] = entry
        self._by_key.setdefault((entry.ns, entry.key, entry.chunk_index), []).append(index)

    def _remove(self, index: int) -> Entry | None:
        entry = self.items.pop(index, None)
        if entry is not None:
            slot = (entry.ns, entry.key, entry.chunk_index)
            indices = self._by_key[slot]
            indices.remove(index)
            if not indices:
                del self._by_key[slot]
        return entry

    def __repr__(self) -> str:
        return f"<page {self.number} {self.state.name} seq={self.seq} used={self.used}>"

    # -- flash primitives (any failure leaves the page INVALID, like ESP-IDF) ---------------

    def _write(self, offset: int, data: bytes) -> None:
        try:
            self.flash.write(self.base + offset, data)
        except FlashError:
            self.state = PageState.INVALID
            raise

    def _write_bitmap_word(self, index: int) -> None:
        word = bitmap_word_offset(index)
        self._write(BITMAP_OFFSET + word, bytes(self.bitmap[word : word + 4]))

    def alter_entry_state(self, index: int, state: EntryState) -> None:
        bitmap_set(self.bitmap, index, state)
        self._write_bitmap_word(index)

    def alter_entry_range_state(self, begin: int, end: int, state: EntryState) -> None:
        # Last entry first, one word write per bitmap word touched (ESP-IDF's order).
        for i in range(end - 1, begin - 1, -1):
            bitmap_set(self.bitmap, i, state)
            if i == begin or bitmap_word_offset(i - 1) != bitmap_word_offset(i):
                self._write_bitmap_word(i)

    def alter_page_state(self, state: PageState) -> None:
        self._write(0, struct.pack("<I", state))
        self.state = state

    def erase(self) -> None:
        try:
            self.flash.erase(self.base, PAGE_SIZE)
        except FlashError:
            self.state = PageState.INVALID
            raise
        self._reset()
        self.state = PageState.UNINITIALIZED
        self.seq = None
        self.version = NVS_VERSION_2

    def read_entries(self, index: int, count: int) -> bytes:
        return self.flash.read(self.base + entry_offset(index), count * ENTRY_SIZE)

    # -- load ----------------------------------------------------------------------------

    def load(self) -> None:
        self._reset()
        self.seq = None
        raw = self.flash.read(self.base, PAGE_SIZE)
        state_word = struct.unpack_from("<I", raw)[0]
        if state_word == PageState.UNINITIALIZED:
            self.state = PageState.UNINITIALIZED if raw == _EMPTY_PAGE else PageState.CORRUPT
            return
        header = PageHeader.from_bytes(raw)
        if not header.crc_ok or state_word not in (
            PageState.ACTIVE,
            PageState.FULL,
            PageState.FREEING,
        ):
            self.state = PageState.CORRUPT
            return
        if header.version < NVS_VERSION_2:
            raise NvsNewVersion(
                f"NVS page {self.number} has format version 0x{header.version:02x}, newer than "
                "this port's 0xfe: erase the partition or read it with newer tools"
            )
        self.state = PageState(state_word)
        self.seq = header.seq
        self.version = header.version
        self._load_entry_table(raw)

    def _entry_at(self, raw: bytes, index: int) -> bytes:
        at = entry_offset(index)
        return raw[at : at + ENTRY_SIZE]

    def _load_entry_table(self, raw: bytes) -> None:
        self.bitmap = bytearray(raw[BITMAP_OFFSET : BITMAP_OFFSET + 32])
        states = bitmap_states(self.bitmap)
        self.used = states.count(EntryState.WRITTEN)
        self.erased = states.count(EntryState.ERASED)
        if self.used:
            self.first_used = states.index(EntryState.WRITTEN)
        if self.state == PageState.ACTIVE:
            self._load_active(raw)
        else:
            self._load_full(raw)

    def _load_active(self, raw: bytes) -> None:
        self.next_free = ENTRY_COUNT
        for i in range(ENTRY_COUNT):
            if bitmap_get(self.bitmap, i) == EntryState.EMPTY:
                self.next_free = i
                break
        # Power may have failed after an entry's bytes were written but before its bitmap
        # state was: such entries look empty in the bitmap but are not all 0xFF.
        while self.next_free < ENTRY_COUNT and self._entry_at(raw, self.next_free) != _EMPTY_ENTRY:
            old = bitmap_get(self.bitmap, self.next_free)
            self.alter_entry_state(self.next_free, EntryState.ERASED)
            if old == EntryState.WRITTEN:
                self.used -= 1
            if old != EntryState.ERASED:
                self.erased += 1
            self.next_free += 1
        # Stricter than ESP-IDF: anything past that point that is not blank, or not marked
        # empty (a half-written item whose payload held a whole 0xFF entry, a range of data
        # states cut half way), would be ANDed into the next write: retire it now.
        dirty = [
            j
            for j in range(self.next_free, ENTRY_COUNT)
            if bitmap_get(self.bitmap, j) != EntryState.EMPTY
            or self._entry_at(raw, j) != _EMPTY_ENTRY
        ]
        if dirty:
            end = dirty[-1] + 1
            self.erased += sum(
                1
                for j in range(self.next_free, end)
                if bitmap_get(self.bitmap, j) != EntryState.ERASED
            )
            self.used -= sum(
                1
                for j in range(self.next_free, end)
                if bitmap_get(self.bitmap, j) == EntryState.WRITTEN
            )
            self.alter_entry_range_state(self.next_free, end, EntryState.ERASED)
            self.next_free = end

        i = 0
        while i < self.next_free:
            state = bitmap_get(self.bitmap, i)
            if state != EntryState.WRITTEN:
                if state == EntryState.ILLEGAL:
                    self.erase_entry_and_span(i)
                i += 1
                continue
            entry = Entry.from_bytes(self._entry_at(raw, i))
            if not entry.is_consistent(i):
                self.erase_entry_and_span(i)
                i += 1
                continue
            if entry.is_variable_length and not self._span_written(i, entry.span):
                # A string or chunk whose data never got marked written: drop it whole.
                self.add(i, entry)
                self.erase_entry_and_span(i)
                i += entry.span
                continue
            duplicate = self.find(entry.ns, entry.key, entry.chunk_index)
            self.add(i, entry)
            if duplicate is not None:
                # The later copy is the newer one: the cut came between write and erase.
                self.erase_entry_and_span(duplicate)
            i += entry.span

    def _load_full(self, raw: bytes) -> None:
        self.next_free = ENTRY_COUNT
        i = self.first_used if self.first_used is not None else ENTRY_COUNT
        while i < ENTRY_COUNT:
            if bitmap_get(self.bitmap, i) != EntryState.WRITTEN:
                i += 1
                continue
            entry = Entry.from_bytes(self._entry_at(raw, i))
            if not entry.is_consistent(i):
                self.erase_entry_and_span(i)
                i += 1
                continue
            self.add(i, entry)
            if entry.is_variable_length and not self._span_written(i, entry.span):
                self.erase_entry_and_span(i)
            i += entry.span

    def _span_written(self, index: int, span: int) -> bool:
        return all(
            bitmap_get(self.bitmap, j) == EntryState.WRITTEN for j in range(index, index + span)
        )

    # -- entries -------------------------------------------------------------------------

    def find(self, ns: int, key: bytes, chunk: int) -> int | None:
        """The lowest entry index holding (ns, key, chunk), like ESP-IDF's hash-list lookup."""
        indices = self._by_key.get((ns, key, chunk))
        return indices[0] if indices else None

    def erase_entry_and_span(self, index: int) -> None:
        state = bitmap_get(self.bitmap, index)
        span = 1
        entry = self._remove(index)
        if state == EntryState.WRITTEN and entry is not None:
            span = entry.span
            for j in range(index, index + span):
                if bitmap_get(self.bitmap, j) == EntryState.WRITTEN:
                    self.used -= 1
                if bitmap_get(self.bitmap, j) != EntryState.ERASED:
                    self.erased += 1
            if span == 1:
                self.alter_entry_state(index, EntryState.ERASED)
            else:
                self.alter_entry_range_state(index, index + span, EntryState.ERASED)
        else:
            if state == EntryState.WRITTEN:
                self.used -= 1
            if state != EntryState.ERASED:
                self.erased += 1
            self.alter_entry_state(index, EntryState.ERASED)
        if index == self.first_used:
            self._update_first_used(index + span)
        if self.state == PageState.ACTIVE and index + span > self.next_free:
            self.next_free = index + span

    def _update_first_used(self, start: int) -> None:
        self.first_used = None
        for i in range(start, min(self.next_free, ENTRY_COUNT)):
            if bitmap_get(self.bitmap, i) == EntryState.WRITTEN:
                self.first_used = i
                return

    def initialize(self) -> None:
        if self.seq is None:
            raise NvsInvalidState("an NVS page was initialised without a sequence number")
        self.state = PageState.ACTIVE
        self._write(0, PageHeader(PageState.ACTIVE, self.seq, self.version).to_bytes())
        self.next_free = 0
        self.bitmap = bytearray(b"\xff" * 32)

    def _write_entry(self, raw: bytes) -> None:
        index = self.next_free
        self._write(entry_offset(index), raw)
        self.alter_entry_state(index, EntryState.WRITTEN)
        if self.first_used is None:
            self.first_used = index
        self.used += 1
        self.next_free += 1

    def _write_entry_data(self, data: bytes) -> None:
        count = len(data) // ENTRY_SIZE
        index = self.next_free
        self._write(entry_offset(index), data)
        self.alter_entry_range_state(index, index + count, EntryState.WRITTEN)
        self.used += count
        self.next_free += count

    def write_item(self, entry: Entry, payload: bytes | None = None) -> int:
        """Append one item (header, then its data entries); return its entry index."""
        if self.state == PageState.INVALID:
            raise NvsInvalidState("an NVS page failed a flash operation: reload the store")
        if self.state == PageState.UNINITIALIZED:
            self.initialize()
        if self.state != PageState.ACTIVE:
            raise _PageFull
        count = entry.span
        if self.next_free + count > ENTRY_COUNT:
            raise _PageFull
        index = self.next_free
        self._write_entry(entry.to_bytes())
        self.add(index, entry)
        if payload:
            whole = len(payload) - len(payload) % ENTRY_SIZE
            if whole:
                self._write_entry_data(payload[:whole])
            if whole < len(payload):
                self._write_entry(payload[whole:].ljust(ENTRY_SIZE, b"\xff"))
        return index

    def read_payload(self, index: int, entry: Entry) -> bytes | None:
        """A variable-length item's data, or None (and the item erased) if its CRC fails."""
        payload = self.read_entries(index + 1, entry.span - 1)[: entry.data_size]
        if entry.data_crc != nvs_crc32(payload):
            self.erase_entry_and_span(index)
            return None
        return payload

    def copy_items(self, other: _Page) -> None:
        """Copy every live item to ``other`` (a reclaim, or its redo after a power cut)."""
        if self.first_used is None:
            return
        if other.state == PageState.UNINITIALIZED:
            other.initialize()
        raw = self.flash.read(self.base + entry_offset(0), ENTRY_COUNT * ENTRY_SIZE)
        for index, entry in list(self.items.items()):
            other.add(other.next_free, entry)
            for j in range(index, index + entry.span):
                other._write_entry(raw[j * ENTRY_SIZE : (j + 1) * ENTRY_SIZE])

    def mark_full(self) -> None:
        if self.state == PageState.ACTIVE:
            self.alter_page_state(PageState.FULL)

    def mark_freeing(self) -> None:
        if self.state not in (PageState.FULL, PageState.ACTIVE):
            raise NvsInvalidState(f"NVS page {self.number} cannot be freed from {self.state.name}")
        self.alter_page_state(PageState.FREEING)

    def var_data_tailroom(self) -> int:
        if self.state == PageState.UNINITIALIZED:
            return CHUNK_MAX_SIZE
        if self.state != PageState.ACTIVE:
            return 0
        return (
            (ENTRY_COUNT - self.next_free - 1) * ENTRY_SIZE
            if self.next_free < ENTRY_COUNT - 1
            else 0
        )


@dataclass(frozen=True)
class NvsEntryInfo:
    """One key as ``nvs_entry_find`` lists it (type by its contract name: u8 .. blob)."""

    namespace: str
    key: str
    type: str


@dataclass(frozen=True)
class NvsStats:
    """``nvs_get_stats``: entry counts over the whole partition."""

    used_entries: int
    free_entries: int
    available_entries: int
    total_entries: int
    namespace_count: int


def _item_type(type_: ItemType | str) -> ItemType:
    if isinstance(type_, ItemType):
        return type_
    try:
        return NAME_TYPES[type_]
    except KeyError:
        raise NvsInvalidValue(
            f"unknown NVS type {type_!r}: use one of {', '.join(NAME_TYPES)}"
        ) from None


class Nvs:
    """An NVS partition, loaded (and repaired) like ``nvs_flash_init_partition``.

    ``flash`` is the partition window (e.g. :class:`firmware_ref.partitions.PartitionFlash`).
    After a flash failure (a power cut in tests) the object refuses further use: build a
    new one, which is what a reboot does. ``read_only`` refuses the write API and accepts a
    partition with no free page, but loading still repairs ``flash`` as ESP-IDF does (erased
    half-written entries, a redone reclaim): give it a copy to keep the original bytes.
    """

    def __init__(self, flash: Flash, read_only: bool = False) -> None:
        if flash.size % PAGE_SIZE or flash.size < PAGE_SIZE * (1 if read_only else 2):
            raise NvsCorrupt(
                f"an NVS partition of {flash.size:#x} bytes is not usable: it must be a "
                f"multiple of {PAGE_SIZE:#x} and at least {2 * PAGE_SIZE:#x} bytes"
            )
        self._flash = flash
        self.read_only = read_only
        self._valid = False
        self._pages = [_Page(flash, n) for n in range(flash.size // PAGE_SIZE)]
        self._page_list: list[_Page] = []
        self._free: list[_Page] = []
        self._seq = 0
        self._namespaces: dict[bytes, int] = {}
        self.load()

    # -- loading (PageManager::load + Storage::init) -------------------------------------

    def load(self) -> None:
        """Read the partition from flash again and repair what a power cut left."""
        self._valid = False
        self._namespaces = {}
        for page in self._pages:
            page.load()
        self._page_list = sorted(
            (p for p in self._pages if p.seq is not None), key=lambda p: p.seq or 0
        )
        self._free = [p for p in self._pages if p.seq is None]
        if not self._page_list:
            self._seq = 0
            self._activate_page()
        else:
            self._seq = (self._page_list[-1].seq or 0) + 1
            self._resolve_cross_page_duplicate()
            self._redo_freeing()
            if not self._free and not self.read_only:
                raise NvsNoFreePages(
                    "the NVS partition has no free page (full or damaged): erase it "
                    "(esptool erase-region) and provision the board again"
                )
        self._load_namespaces()
        self._clean_blobs()
        self._valid = True

    def _resolve_cross_page_duplicate(self) -> None:
        # Only the newest write can have an older copy on an earlier page.
        last = self._page_list[-1]
        if not last.items:
            return
        entry = last.items[max(last.items)]
        for page in self._page_list[:-1]:
            if page.state == PageState.FREEING:
                continue
            index = page.find(entry.ns, entry.key, entry.chunk_index)
            if index is not None:
                page.erase_entry_and_span(index)
                return

    def _redo_freeing(self) -> None:
        for page in list(self._page_list):
            if page.state != PageState.FREEING:
                continue
            newest = self._page_list[-1]
            if newest is not page and newest.state == PageState.ACTIVE:
                # A partial copy of the page being freed: start the copy again.
                newest.erase()
                self._page_list.remove(newest)
                self._free.append(newest)
            self._activate_page()
            page.copy_items(self._page_list[-1])
            page.erase()
            self._page_list.remove(page)
            self._free.append(page)
            return

    def _load_namespaces(self) -> None:
        for page in self._page_list:
            for entry in page.items.values():
                if entry.ns == NS_INDEX and entry.type == ItemType.U8:
                    self._namespaces.setdefault(entry.key, decode_primitive(entry))

    def _clean_blobs(self) -> None:
        indexes = [
            (page, index, entry)
            for page in self._page_list
            for index, entry in page.items.items()
            if entry.type == ItemType.BLOB_IDX
        ]
        chunks = [
            (page, index, entry)
            for page in self._page_list
            for index, entry in page.items.items()
            if entry.type == ItemType.BLOB_DATA
        ]
        # An index whose chunks do not add up (size or count) is dropped, then every chunk
        # that no surviving index claims is erased.
        live = []
        for page, index, idx in indexes:
            start = idx.blob_chunk_start
            family_end = VER_1_OFFSET if start == VER_0_OFFSET else CHUNK_ANY
            seen = [
                c
                for _, _, c in chunks
                if c.ns == idx.ns and c.key == idx.key and start <= c.chunk_index < family_end
            ]
            if sum(c.data_size for c in seen) != idx.blob_size or len(seen) != idx.blob_chunk_count:
                page.erase_entry_and_span(index)
            else:
                live.append(idx)
        for page, index, chunk in chunks:
            if (
                not any(
                    idx.ns == chunk.ns
                    and idx.key == chunk.key
                    and idx.blob_chunk_start
                    <= chunk.chunk_index
                    < idx.blob_chunk_start + idx.blob_chunk_count
                    for idx in live
                )
                and page.items.get(index) is chunk
            ):
                page.erase_entry_and_span(index)

    # -- page management -------------------------------------------------------------------

    def _activate_page(self) -> None:
        if not self._free:
            raise NvsNoSpace("the NVS partition is full: erase keys or enlarge the partition")
        page = self._free.pop(0)
        if page.state == PageState.CORRUPT:
            page.erase()
        page.seq = self._seq
        page.version = NVS_VERSION_2
        self._seq += 1
        self._page_list.append(page)

    def _request_new_page(self) -> None:
        if not self._free:
            raise NvsNoSpace("the NVS partition is full: erase keys or enlarge the partition")
        if len(self._free) >= 2:
            self._activate_page()
            return
        victim: _Page | None = None
        most_unused = 0
        for page in self._page_list:
            unused = ENTRY_COUNT - page.used
            if unused > most_unused:
                victim, most_unused = page, unused
        if victim is None:
            raise NvsNoSpace(
                "the NVS partition is full (no erased entries to reclaim): erase keys or "
                "enlarge the partition"
            )
        self._activate_page()
        new_page = self._page_list[-1]
        victim.mark_freeing()
        victim.copy_items(new_page)
        victim.erase()
        self._page_list.remove(victim)
        self._free.append(victim)

    @property
    def _current(self) -> _Page:
        return self._page_list[-1]

    # -- lookups --------------------------------------------------------------------------

    def _check_usable(self, writing: bool = False) -> None:
        if not self._valid:
            raise NvsInvalidState(
                "the NVS store is unusable after a flash failure: load it again (reboot)"
            )
        if writing and self.read_only:
            raise NvsInvalidState("this NVS store was opened read-only")

    def _find(self, ns: int, key: bytes, chunk: int = CHUNK_ANY) -> tuple[_Page, int, Entry] | None:
        for page in self._page_list:
            index = page.find(ns, key, chunk)
            if index is not None:
                return page, index, page.items[index]
        return None

    def _ns_index(self, namespace: str, create: bool) -> int:
        name = encode_key(namespace, "namespace name")
        index = self._namespaces.get(name)
        if index is not None:
            return index
        if not create:
            raise NvsNotFound(f"NVS namespace {namespace!r} does not exist")
        used = set(self._namespaces.values())
        free = next((n for n in range(1, MAX_NAMESPACES + 1) if n not in used), None)
        if free is None:
            raise NvsNoSpace(f"all {MAX_NAMESPACES} NVS namespaces are in use: erase the partition")
        self._write_item(NS_INDEX, ItemType.U8, name, free)
        self._namespaces[name] = free
        return free

    def namespaces(self) -> dict[str, int]:
        """Namespace names and their indices."""
        self._check_usable()
        return {k.decode("utf-8", "backslashreplace"): v for k, v in self._namespaces.items()}

    def entries(self, namespace: str | None = None) -> list[NvsEntryInfo]:
        """Every key (of one namespace, or all), oldest page first, like ``nvs_entry_find``."""
        self._check_usable()
        names = {v: k.decode("utf-8", "backslashreplace") for k, v in self._namespaces.items()}
        wanted = None if namespace is None else self._ns_index(namespace, create=False)
        found = []
        for page in self._page_list:
            for entry in page.items.values():
                if entry.ns == NS_INDEX or entry.type == ItemType.BLOB_DATA:
                    continue
                if wanted is not None and entry.ns != wanted:
                    continue
                ns_name = names.get(entry.ns, f"ns#{entry.ns}")
                found.append(NvsEntryInfo(ns_name, entry.key_str, TYPE_NAMES[entry.item_type]))
        return found

    def stats(self) -> NvsStats:
        self._check_usable()
        used = free = 0
        for page in self._page_list:
            if page.state in (PageState.ACTIVE, PageState.FULL):
                used += page.used
                free += ENTRY_COUNT - page.used
            else:
                free += ENTRY_COUNT
        free += len(self._free) * ENTRY_COUNT
        total = len(self._pages) * ENTRY_COUNT
        available = free - ENTRY_COUNT if free >= ENTRY_COUNT else 0
        return NvsStats(used, free, available, total, len(self._namespaces))

    # -- reads ----------------------------------------------------------------------------

    def get(self, namespace: str, key: str) -> tuple[ItemType, NvsValue]:
        """The value stored under ``namespace``/``key`` and its type (blobs as ItemType.BLOB)."""
        self._check_usable()
        try:
            return self._get(namespace, key)
        except FlashError:
            self._valid = False
            raise

    def _get(self, namespace: str, key: str) -> tuple[ItemType, NvsValue]:
        ns = self._ns_index(namespace, create=False)
        raw_key = encode_key(key)
        found = self._find(ns, raw_key)
        if found is None:
            raise NvsNotFound(f"NVS key {namespace}/{key} does not exist")
        page, index, entry = found
        itype = entry.item_type
        if itype in INTEGER_TYPES:
            return itype, decode_primitive(entry)
        if itype == ItemType.BLOB_IDX:
            return ItemType.BLOB, self._read_blob(ns, raw_key, entry, f"{namespace}/{key}")
        payload = page.read_payload(index, entry)
        if payload is None:
            raise NvsNotFound(
                f"NVS key {namespace}/{key} was damaged (data CRC) and has been erased"
            )
        if itype == ItemType.SZ:
            return itype, payload.split(b"\x00", 1)[0].decode("utf-8", "replace")
        return ItemType.BLOB, payload

    def _read_blob(self, ns: int, key: bytes, index: Entry, name: str) -> bytes:
        parts: list[bytes] = []
        start = index.blob_chunk_start
        for n in range(index.blob_chunk_count):
            chunk = self._find(ns, key, (start + n) & 0xFF)
            payload = None
            if chunk is not None and chunk[2].type == ItemType.BLOB_DATA:
                payload = chunk[0].read_payload(chunk[1], chunk[2])
            if payload is None:
                parts = []
                break
            parts.append(payload)
        data = b"".join(parts)
        if not parts or len(data) != index.blob_size:
            if index.blob_chunk_count == 0 and index.blob_size == 0:
                return b""
            if not self.read_only:
                self._erase_blob(ns, key, None)
            raise NvsNotFound(f"NVS blob {name} was incomplete or damaged and has been erased")
        return data

    def get_typed(self, namespace: str, key: str, itype: ItemType | str) -> NvsValue:
        wanted = _item_type(itype)
        found, value = self.get(namespace, key)
        if found != wanted:
            raise NvsTypeMismatch(
                f"NVS key {namespace}/{key} holds a {TYPE_NAMES[found]}, not a {TYPE_NAMES[wanted]}"
            )
        return value

    def get_int(self, namespace: str, key: str, itype: ItemType | str) -> int:
        value = self.get_typed(namespace, key, itype)
        assert isinstance(value, int)
        return value

    def get_u8(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.U8)

    def get_i8(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.I8)

    def get_u16(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.U16)

    def get_i16(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.I16)

    def get_u32(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.U32)

    def get_i32(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.I32)

    def get_u64(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.U64)

    def get_i64(self, namespace: str, key: str) -> int:
        return self.get_int(namespace, key, ItemType.I64)

    def get_str(self, namespace: str, key: str) -> str:
        value = self.get_typed(namespace, key, ItemType.SZ)
        assert isinstance(value, str)
        return value

    def get_blob(self, namespace: str, key: str) -> bytes:
        value = self.get_typed(namespace, key, ItemType.BLOB)
        assert isinstance(value, bytes)
        return value

    # -- writes ---------------------------------------------------------------------------

    def set(self, namespace: str, key: str, itype: ItemType | str, value: NvsValue) -> None:
        """Store ``value`` as ``itype`` (``"u8"`` .. ``"string"``, ``"blob"``)."""
        self._check_usable(writing=True)
        wanted = _item_type(itype)
        raw_key = encode_key(key)
        payload = _validate(wanted, value, f"{namespace}/{key}")
        try:
            ns = self._ns_index(namespace, create=True)
            if wanted == ItemType.BLOB:
                assert isinstance(payload, bytes)
                self._write_blob(ns, raw_key, payload)
            else:
                self._write_item(ns, wanted, raw_key, payload)
        except FlashError:
            self._valid = False
            raise

    def set_u8(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.U8, value)

    def set_i8(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.I8, value)

    def set_u16(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.U16, value)

    def set_i16(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.I16, value)

    def set_u32(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.U32, value)

    def set_i32(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.I32, value)

    def set_u64(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.U64, value)

    def set_i64(self, namespace: str, key: str, value: int) -> None:
        self.set(namespace, key, ItemType.I64, value)

    def set_str(self, namespace: str, key: str, value: str) -> None:
        self.set(namespace, key, ItemType.SZ, value)

    def set_blob(self, namespace: str, key: str, value: bytes) -> None:
        self.set(namespace, key, ItemType.BLOB, value)

    def _write_item(self, ns: int, itype: ItemType, key: bytes, value: int | bytes) -> None:
        """Storage::writeItem for one-page items: write the new copy, then erase the old."""
        old = self._find(ns, key)
        if old is not None and old[2].type == itype and self._same(old, itype, value):
            return  # unchanged: writing would only wear the flash
        if isinstance(value, int):
            entry = primitive_entry(ns, itype, key, value)
            payload = None
        else:
            entry = varlen_entry(ns, itype, key, value, CHUNK_ANY)
            payload = value
        page = self._current
        try:
            index = page.write_item(entry, payload)
        except _PageFull:
            page.mark_full()
            self._request_new_page()
            page = self._current
            try:
                index = page.write_item(entry, payload)
            except _PageFull:
                raise NvsNoSpace(
                    "no NVS page has room for this item: erase keys or enlarge the partition"
                ) from None
        self._erase_others(ns, key, keep=(page, index))

    def _same(self, old: tuple[_Page, int, Entry], itype: ItemType, value: int | bytes) -> bool:
        page, index, entry = old
        if isinstance(value, int):
            return (
                entry.data == primitive_entry(ns=entry.ns, itype=itype, key=b"", value=value).data
            )
        if entry.data_size != len(value):
            return False
        stored = page.read_entries(index + 1, entry.span - 1)[: entry.data_size]
        return stored == value

    def _erase_others(self, ns: int, key: bytes, keep: tuple[_Page, int]) -> None:
        """Erase every other value of ``key`` (the old copy, or one of another type)."""
        while True:
            for page in self._page_list:
                index = next(
                    (
                        i
                        for i, e in page.items.items()
                        if e.ns == ns
                        and e.key == key
                        and e.chunk_index == CHUNK_ANY
                        and (page, i) != keep
                    ),
                    None,
                )
                if index is not None:
                    entry = page.items[index]
                    if entry.type == ItemType.BLOB_IDX:
                        self._erase_blob(ns, key, entry.blob_chunk_start, only=(page, index))
                    else:
                        page.erase_entry_and_span(index)
                    break
            else:
                return

    def _write_blob(self, ns: int, key: bytes, data: bytes) -> None:
        old = self._find(ns, key)
        if old is not None and old[2].type == ItemType.BLOB_IDX and old[2].blob_size == len(data):
            try:
                if self._read_blob(ns, key, old[2], "") == data:
                    return  # unchanged
            except NvsNotFound:
                pass  # it was damaged and is gone now: write it afresh
            old = self._find(ns, key)
        start = VER_0_OFFSET
        if old is not None and old[2].type == ItemType.BLOB_IDX:
            # The new version's chunks use the other half of the chunk-index space.
            start = VER_1_OFFSET if old[2].blob_chunk_start == VER_0_OFFSET else VER_0_OFFSET
        page, index = self._write_multi_page_blob(ns, key, data, start)
        self._erase_others(ns, key, keep=(page, index))

    def _write_multi_page_blob(
        self, ns: int, key: bytes, data: bytes, start: int
    ) -> tuple[_Page, int]:
        max_pages = min(len(self._pages) - 1, MAX_BLOB_CHUNKS)
        if len(data) > max_pages * CHUNK_MAX_SIZE:
            raise NvsValueTooLong(
                f"a {len(data)}-byte blob does not fit this partition (at most "
                f"{max_pages * CHUNK_MAX_SIZE} bytes): shorten it or enlarge the partition"
            )
        count = 0
        offset = 0
        remaining = len(data)
        try:
            while True:
                page = self._current
                tailroom = page.var_data_tailroom()
                if (
                    count == 0
                    and (tailroom < len(data) or (tailroom == 0 and not data))
                    and tailroom < BLOB_MIN_FIRST_CHUNK
                ):
                    page.mark_full()
                    self._request_new_page()
                    if self._current.var_data_tailroom() == tailroom:
                        raise NvsNoSpace("no NVS page has room to start this blob: erase keys")
                    continue
                if tailroom == 0:
                    raise NvsNoSpace("the NVS partition has no room left for this blob: erase keys")
                size = min(remaining, tailroom)
                remaining -= size
                chunk = data[offset : offset + size]
                page.write_item(
                    varlen_entry(ns, ItemType.BLOB_DATA, key, chunk, start + count), chunk
                )
                count += 1
                if remaining or tailroom - size < ENTRY_SIZE:
                    page.mark_full()
                    self._request_new_page()
                offset += size
                if not remaining:
                    index_page = self._current
                    index = index_page.write_item(
                        blob_index_entry(ns, key, len(data), count, start)
                    )
                    return index_page, index
        except NvsNoSpace:
            # Leave no orphan chunks of the failed write behind (load would erase them too).
            self._erase_chunks(ns, key, start, start + count)
            raise
        except _PageFull:
            self._erase_chunks(ns, key, start, start + count)
            raise NvsNoSpace(
                "the NVS partition has no room for this blob: erase keys or enlarge the partition"
            ) from None

    def _erase_chunks(self, ns: int, key: bytes, low: int, high: int) -> None:
        for page in self._page_list:
            for index, entry in list(page.items.items()):
                if (
                    entry.type == ItemType.BLOB_DATA
                    and entry.ns == ns
                    and entry.key == key
                    and low <= entry.chunk_index < high
                    and page.items.get(index) is entry
                ):
                    page.erase_entry_and_span(index)

    def _erase_blob(
        self, ns: int, key: bytes, start: int | None, only: tuple[_Page, int] | None = None
    ) -> None:
        """Erase a blob version: its index first (so chunks become orphans), then the chunks."""
        if only is not None:
            only[0].erase_entry_and_span(only[1])
        else:
            for page in self._page_list:
                for index, entry in list(page.items.items()):
                    if (
                        entry.type == ItemType.BLOB_IDX
                        and entry.ns == ns
                        and entry.key == key
                        and (start is None or entry.blob_chunk_start == start)
                    ):
                        page.erase_entry_and_span(index)
        if start is None:
            low, high = VER_0_OFFSET, CHUNK_ANY
        elif start == VER_0_OFFSET:
            low, high = VER_0_OFFSET, VER_1_OFFSET
        else:
            low, high = VER_1_OFFSET, CHUNK_ANY
        self._erase_chunks(ns, key, low, high)

    def erase_key(self, namespace: str, key: str) -> None:
        """``nvs_erase_key``: remove one key (all chunks of a blob)."""
        self._check_usable(writing=True)
        ns = self._ns_index(namespace, create=False)
        raw_key = encode_key(key)
        found = self._find(ns, raw_key)
        if found is None:
            raise NvsNotFound(f"NVS key {namespace}/{key} does not exist")
        try:
            page, index, entry = found
            if entry.type == ItemType.BLOB_IDX:
                self._erase_blob(ns, raw_key, None)
            else:
                page.erase_entry_and_span(index)
        except FlashError:
            self._valid = False
            raise

    def erase_namespace(self, namespace: str) -> None:
        """``nvs_erase_all``: remove every key of a namespace (the namespace itself stays)."""
        self._check_usable(writing=True)
        ns = self._ns_index(namespace, create=False)
        try:
            for page in self._page_list:
                for index, entry in list(page.items.items()):
                    if entry.ns == ns and page.items.get(index) is entry:
                        page.erase_entry_and_span(index)
        except FlashError:
            self._valid = False
            raise

    def items(self, namespace: str | None = None) -> Iterator[tuple[NvsEntryInfo, NvsValue]]:
        """Every readable key with its value (damaged ones are skipped, as ESP-IDF drops them)."""
        for info in self.entries(namespace):
            try:
                _, value = self.get(info.namespace, info.key)
            except (NvsNotFound, NvsInvalidValue):
                continue
            yield info, value


def _validate(itype: ItemType, value: NvsValue, name: str) -> int | bytes:
    """The value as the writer stores it (an int, or the payload bytes); never echo it back."""
    if itype in INTEGER_TYPES:
        if not isinstance(value, int) or isinstance(value, bool):
            raise NvsInvalidValue(f"NVS key {name}: a {TYPE_NAMES[itype]} needs an integer")
        _fmt, low, high = INTEGER_TYPES[itype]
        if not low <= value <= high:
            raise NvsInvalidValue(
                f"NVS key {name}: value out of range for {TYPE_NAMES[itype]} ({low}..{high})"
            )
        return value
    if itype == ItemType.SZ:
        if not isinstance(value, str):
            raise NvsInvalidValue(f"NVS key {name}: a string value must be text")
        raw = value.encode("utf-8")
        if b"\x00" in raw:
            raise NvsInvalidValue(f"NVS key {name}: strings cannot contain NUL; use a blob")
        raw += b"\x00"
        if len(raw) > MAX_STRING_SIZE:
            raise NvsValueTooLong(
                f"NVS key {name}: a string is at most {MAX_STRING_SIZE - 1} bytes "
                f"(got {len(raw) - 1}); store it as a blob"
            )
        return raw
    if itype == ItemType.BLOB:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise NvsInvalidValue(f"NVS key {name}: a blob value must be bytes")
        return bytes(value)
    raise NvsInvalidValue(f"NVS key {name}: type {itype.name} cannot be written directly")
