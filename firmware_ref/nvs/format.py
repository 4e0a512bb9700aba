"""The ESP-IDF NVS on-flash format (version 2, as in ESP-IDF v5.4): pages, entries, their CRCs.

Pure byte codecs, no I/O: :mod:`firmware_ref.nvs.storage` owns the flash and the recovery
rules; the provisioning tool and the fuzzers use these codecs directly on bytes.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

from firmware_ref.nvs.errors import NvsInvalidName, NvsKeyTooLong

PAGE_SIZE = 4096
ENTRY_SIZE = 32
ENTRY_COUNT = 126
HEADER_SIZE = 32
BITMAP_OFFSET = 32
BITMAP_SIZE = 32
FIRST_ENTRY_OFFSET = 64
KEY_FIELD_SIZE = 16
MAX_KEY_LEN = KEY_FIELD_SIZE - 1
CHUNK_MAX_SIZE = ENTRY_SIZE * (ENTRY_COUNT - 1)  # 4000: one page of payload after the header
MAX_STRING_SIZE = CHUNK_MAX_SIZE  # includes the terminating NUL, as nvs_set_str counts it
NS_INDEX = 0  # entries in namespace 0 are the namespace table itself
NS_ANY = 0xFF
CHUNK_ANY = 0xFF
MAX_NAMESPACES = 254  # indices 1..254; 0 is the table and 255 means "any"
NVS_VERSION_2 = 0xFE  # multi-page blobs; ESP-IDF decrements the byte for each new format
NVS_VERSION_1 = 0xFF
# A blob's first chunk moves to a fresh page rather than start in less room than this.
BLOB_MIN_FIRST_CHUNK = CHUNK_MAX_SIZE // 10
VER_0_OFFSET = 0x00
VER_1_OFFSET = 0x80
MAX_BLOB_CHUNKS = (CHUNK_ANY - 1) // 2  # 127 chunks per blob version
MAX_BLOB_INDEX_SIZE = (0xFF // 2) * (ENTRY_COUNT - 1) * ENTRY_SIZE


def nvs_crc32(data: bytes) -> int:
    """``esp_rom_crc32_le(0xFFFFFFFF, data)``, the CRC every NVS field uses."""
    return zlib.crc32(data, 0xFFFFFFFF)


class PageState(IntEnum):
    """Page states; each transition only clears bits so it is one word write."""

    UNINITIALIZED = 0xFFFFFFFF
    ACTIVE = 0xFFFFFFFE
    FULL = 0xFFFFFFFC
    FREEING = 0xFFFFFFF8
    CORRUPT = 0xFFFFFFF0
    INVALID = 0  # in memory only: a flash operation on the page failed


class EntryState(IntEnum):
    EMPTY = 0b11
    WRITTEN = 0b10
    ERASED = 0b00
    ILLEGAL = 0b01


class ItemType(IntEnum):
    U8 = 0x01
    I8 = 0x11
    U16 = 0x02
    I16 = 0x12
    U32 = 0x04
    I32 = 0x14
    U64 = 0x08
    I64 = 0x18
    SZ = 0x21
    BLOB = 0x41  # legacy single-page blob (version-1 pages); read, never written
    BLOB_DATA = 0x42
    BLOB_IDX = 0x48
    ANY = 0xFF  # lookups only


# (struct format, minimum, maximum) of each integer type
INTEGER_TYPES: dict[ItemType, tuple[str, int, int]] = {
    ItemType.U8: ("<B", 0, 0xFF),
    ItemType.I8: ("<b", -0x80, 0x7F),
    ItemType.U16: ("<H", 0, 0xFFFF),
    ItemType.I16: ("<h", -0x8000, 0x7FFF),
    ItemType.U32: ("<I", 0, 0xFFFFFFFF),
    ItemType.I32: ("<i", -0x80000000, 0x7FFFFFFF),
    ItemType.U64: ("<Q", 0, 0xFFFFFFFFFFFFFFFF),
    ItemType.I64: ("<q", -0x8000000000000000, 0x7FFFFFFFFFFFFFFF),
}

VARIABLE_LENGTH_TYPES = frozenset({ItemType.SZ, ItemType.BLOB, ItemType.BLOB_DATA})
_KNOWN_TYPES = frozenset(ItemType) - {ItemType.ANY}

# The names `provision-keys inspect --json` prints (the contract).
TYPE_NAMES: dict[ItemType, str] = {
    ItemType.U8: "u8",
    ItemType.I8: "i8",
    ItemType.U16: "u16",
    ItemType.I16: "i16",
    ItemType.U32: "u32",
    ItemType.I32: "i32",
    ItemType.U64: "u64",
    ItemType.I64: "i64",
    ItemType.SZ: "string",
    ItemType.BLOB: "blob",
    ItemType.BLOB_DATA: "blob",
    ItemType.BLOB_IDX: "blob",
}
NAME_TYPES: dict[str, ItemType] = {
    **{name: t for t, name in TYPE_NAMES.items() if t in INTEGER_TYPES},
    "string": ItemType.SZ,
    "blob": ItemType.BLOB,
}

_HEADER = struct.Struct("<IIB19sI")
_ENTRY = struct.Struct("<BBBBI16s8s")
_VARLEN = struct.Struct("<HHI")
_BLOB_INDEX = struct.Struct("<IBBH")


@dataclass(frozen=True)
class PageHeader:
    state: int
    seq: int
    version: int
    crc_ok: bool = True

    def to_bytes(self) -> bytes:
        body = struct.pack("<IB19s", self.seq, self.version, b"\xff" * 19)
        return struct.pack("<I", self.state) + body + struct.pack("<I", nvs_crc32(body))

    @classmethod
    def from_bytes(cls, raw: bytes) -> PageHeader:
        state, seq, version, _reserved, crc = _HEADER.unpack(raw[:HEADER_SIZE])
        return cls(state, seq, version, crc == nvs_crc32(raw[4:28]))


@dataclass(frozen=True)
class Entry:
    """One 32-byte NVS entry header (an ESP-IDF ``Item``)."""

    ns: int
    type: int
    span: int
    chunk_index: int
    key: bytes  # the key's bytes without NUL padding
    data: bytes  # the 8-byte data field
    crc: int | None = None  # as stored; None = computed on encode

    def body_crc(self) -> int:
        raw = self._pack(0)
        return nvs_crc32(raw[0:4] + raw[8:32])

    def _pack(self, crc: int) -> bytes:
        key = self.key[:MAX_KEY_LEN].ljust(KEY_FIELD_SIZE, b"\x00")
        return _ENTRY.pack(self.ns, self.type, self.span, self.chunk_index, crc, key, self.data)

    def to_bytes(self) -> bytes:
        return self._pack(self.body_crc())

    @classmethod
    def from_bytes(cls, raw: bytes) -> Entry:
        ns, itype, span, chunk, crc, key, data = _ENTRY.unpack(raw)
        nul = key.find(b"\x00")
        key = key[: min(nul if nul >= 0 else MAX_KEY_LEN, MAX_KEY_LEN)]
        entry = cls(ns, itype, span, chunk, key, data, crc)
        return entry

    @property
    def key_str(self) -> str:
        return self.key.decode("utf-8", errors="backslashreplace")

    @property
    def item_type(self) -> ItemType:
        return ItemType(self.type)

    @property
    def is_variable_length(self) -> bool:
        return self.type in VARIABLE_LENGTH_TYPES

    # Variable-length data field: size, reserved, CRC of the payload.
    @property
    def data_size(self) -> int:
        return int(_VARLEN.unpack(self.data)[0])

    @property
    def data_crc(self) -> int:
        return int(_VARLEN.unpack(self.data)[2])

    # BLOB_IDX data field: total size, chunk count, chunk start (version offset).
    @property
    def blob_size(self) -> int:
        return int(_BLOB_INDEX.unpack(self.data)[0])

    @property
    def blob_chunk_count(self) -> int:
        return int(_BLOB_INDEX.unpack(self.data)[1])

    @property
    def blob_chunk_start(self) -> int:
        return int(_BLOB_INDEX.unpack(self.data)[2])

    def is_consistent(self, entry_index: int) -> bool:
        """ESP-IDF's ``checkHeaderConsistency``: CRC, known type, span fits type and page."""
        if self.crc != self.body_crc() or self.type not in _KNOWN_TYPES:
            return False
        if self.type in INTEGER_TYPES:
            return self.span == 1
        if self.type == ItemType.BLOB_IDX:
            return (
                self.span == 1
                and self.chunk_index == CHUNK_ANY
                and self.blob_size <= MAX_BLOB_INDEX_SIZE
            )
        # variable length
        if self.type == ItemType.BLOB_DATA and self.chunk_index == CHUNK_ANY:
            return False
        if self.data_size > (ENTRY_COUNT - entry_index - 1) * ENTRY_SIZE:
            return False
        if self.span > ENTRY_COUNT - entry_index:
            return False
        return self.span == span_for_size(self.data_size)


def span_for_size(size: int) -> int:
    """Entries a variable-length item of ``size`` payload bytes occupies, header included."""
    return 1 + (size + ENTRY_SIZE - 1) // ENTRY_SIZE


def primitive_entry(ns: int, itype: ItemType, key: bytes, value: int) -> Entry:
    fmt, _lo, _hi = INTEGER_TYPES[itype]
    packed = struct.pack(fmt, value)
    return Entry(ns, itype, 1, CHUNK_ANY, key, packed + b"\xff" * (8 - len(packed)))


def decode_primitive(entry: Entry) -> int:
    fmt, _lo, _hi = INTEGER_TYPES[ItemType(entry.type)]
    size = struct.calcsize(fmt)
    return int(struct.unpack(fmt, entry.data[:size])[0])


def varlen_entry(ns: int, itype: ItemType, key: bytes, payload: bytes, chunk: int) -> Entry:
    data = _VARLEN.pack(len(payload), 0xFFFF, nvs_crc32(payload))
    return Entry(ns, itype, span_for_size(len(payload)), chunk, key, data)


def blob_index_entry(ns: int, key: bytes, size: int, chunk_count: int, chunk_start: int) -> Entry:
    data = _BLOB_INDEX.pack(size, chunk_count, chunk_start, 0xFFFF)
    return Entry(ns, ItemType.BLOB_IDX, 1, CHUNK_ANY, key, data)


def pad_payload(payload: bytes) -> bytes:
    """The payload as whole entries, its last one padded with 0xFF like the generator does."""
    rest = len(payload) % ENTRY_SIZE
    return payload + b"\xff" * ((ENTRY_SIZE - rest) % ENTRY_SIZE)


def bitmap_get(bitmap: bytes | bytearray, index: int) -> int:
    """Entry ``index``'s 2-bit state (compare with :class:`EntryState`; a plain int for speed)."""
    return (bitmap[index // 4] >> (2 * (index % 4))) & 0b11


def bitmap_states(bitmap: bytes | bytearray) -> list[int]:
    """All 126 entry states at once."""
    return [(bitmap[i >> 2] >> ((i & 3) << 1)) & 0b11 for i in range(ENTRY_COUNT)]


def bitmap_set(bitmap: bytearray, index: int, state: EntryState) -> None:
    shift = 2 * (index % 4)
    byte = bitmap[index // 4]
    bitmap[index // 4] = (byte & ~(0b11 << shift) & 0xFF) | (int(state) << shift)


def bitmap_word_offset(index: int) -> int:
    """Byte offset inside the bitmap of the 32-bit word that holds ``index``'s state."""
    return (index // 16) * 4


def entry_offset(index: int) -> int:
    return FIRST_ENTRY_OFFSET + index * ENTRY_SIZE


def encode_key(key: str, what: str = "key") -> bytes:
    """A key or namespace name as its NVS bytes (1..15 UTF-8 bytes, no NUL)."""
    raw = key.encode("utf-8")
    if not raw:
        raise NvsInvalidName(f"NVS {what} must not be empty")
    if b"\x00" in raw:
        raise NvsInvalidName(f"NVS {what} {key!r} contains a NUL byte: remove it")
    if len(raw) > MAX_KEY_LEN:
        raise NvsKeyTooLong(
            f"NVS {what} {key!r} is {len(raw)} bytes; at most {MAX_KEY_LEN} fit: shorten it"
        )
    return raw
