"""ESP-IDF partition tables: the binary table at 0x8000, the default layout, and partition lookup.

Pure data and byte codecs over a :class:`firmware_ref.hal.Flash` (or plain bytes); it knows
nothing of the bench, the emulator or the provisioning tool that also read it.

Format (ESP-IDF v5.4 ``gen_esp32part.py`` / ``esp_partition``): 32-byte little-endian entries
``magic AA 50, u8 type, u8 subtype, u32 offset, u32 size, 16-byte NUL-padded label, u32 flags``,
then optionally an MD5 entry (``EB EB`` + 14 x FF + the MD5 of every entry before it), then
0xFF up to 0xC00 bytes. An all-FF 32-byte row ends the table.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from firmware_ref.hal import Flash, FlashError

PARTITION_TABLE_OFFSET = 0x8000
PARTITION_TABLE_MAX_LEN = 0xC00  # ESP-IDF leaves the rest of the 4 KiB sector for a signature
PARTITION_TABLE_SECTOR = 0x1000
ENTRY_SIZE = 32
ENTRY_MAGIC = b"\xaa\x50"
MD5_MAGIC = b"\xeb\xeb"
_MD5_ROW_PREFIX = MD5_MAGIC + b"\xff" * 14
_END_ROW = b"\xff" * ENTRY_SIZE
_ENTRY = struct.Struct("<2sBBII16sI")
MAX_LABEL_LEN = 16  # the label field is 16 bytes; ESP-IDF does not require a NUL when full

TYPE_APP = 0x00
TYPE_DATA = 0x01
TYPE_BOOTLOADER = 0x02
TYPE_PARTITION_TABLE = 0x03

SUBTYPE_APP_FACTORY = 0x00
SUBTYPE_APP_OTA_MIN = 0x10
SUBTYPE_APP_TEST = 0x20
SUBTYPE_DATA_OTA = 0x00
SUBTYPE_DATA_PHY = 0x01
SUBTYPE_DATA_NVS = 0x02
SUBTYPE_DATA_COREDUMP = 0x03
SUBTYPE_DATA_NVS_KEYS = 0x04

FLAG_ENCRYPTED = 1 << 0
FLAG_READONLY = 1 << 1

TYPE_NAMES: dict[str, int] = {
    "app": TYPE_APP,
    "data": TYPE_DATA,
    "bootloader": TYPE_BOOTLOADER,
    "partition_table": TYPE_PARTITION_TABLE,
}

SUBTYPE_NAMES: dict[int, dict[str, int]] = {
    TYPE_APP: {
        "factory": SUBTYPE_APP_FACTORY,
        "test": SUBTYPE_APP_TEST,
        **{f"ota_{n}": SUBTYPE_APP_OTA_MIN + n for n in range(16)},
    },
    TYPE_DATA: {
        "ota": SUBTYPE_DATA_OTA,
        "phy": SUBTYPE_DATA_PHY,
        "nvs": SUBTYPE_DATA_NVS,
        "coredump": SUBTYPE_DATA_COREDUMP,
        "nvs_keys": SUBTYPE_DATA_NVS_KEYS,
        "efuse": 0x05,
        "undefined": 0x06,
        "esphttpd": 0x80,
        "fat": 0x81,
        "spiffs": 0x82,
        "littlefs": 0x83,
    },
    TYPE_BOOTLOADER: {"primary": 0x00, "ota": 0x01},
    TYPE_PARTITION_TABLE: {"primary": 0x00, "ota": 0x01},
}

FLAG_NAMES: dict[str, int] = {"encrypted": FLAG_ENCRYPTED, "readonly": FLAG_READONLY}


class PartitionError(Exception):
    """Base of every partition-table failure; messages say what was wrong and what to do."""


class PartitionTableMissing(PartitionError):
    """There is no partition table where one was expected (blank flash)."""


class PartitionTableCorrupt(PartitionError):
    """Bytes are present but do not form a valid table (bad magic, MD5, overlap, no end)."""


class PartitionNotFound(PartitionError):
    """The table is valid but holds no partition matching the request."""


class PartitionInvalid(PartitionError):
    """A partition definition cannot be encoded (label too long, misaligned, overlapping)."""


def _type_name(ptype: int) -> str:
    for name, value in TYPE_NAMES.items():
        if value == ptype:
            return name
    return f"0x{ptype:02x}"


def _subtype_name(ptype: int, subtype: int) -> str:
    for name, value in SUBTYPE_NAMES.get(ptype, {}).items():
        if value == subtype:
            return name
    return f"0x{subtype:02x}"


@dataclass(frozen=True)
class Partition:
    """One partition-table entry."""

    label: str
    type: int
    subtype: int
    offset: int
    size: int
    flags: int = 0

    @property
    def end(self) -> int:
        return self.offset + self.size

    @property
    def type_name(self) -> str:
        return _type_name(self.type)

    @property
    def subtype_name(self) -> str:
        return _subtype_name(self.type, self.subtype)

    @property
    def encrypted(self) -> bool:
        return bool(self.flags & FLAG_ENCRYPTED)

    @property
    def readonly(self) -> bool:
        return bool(self.flags & FLAG_READONLY)

    def check(self, strict: bool = True) -> None:
        """Raise :class:`PartitionInvalid` unless this entry can be encoded and used.

        ``strict`` adds gen_esp32part's alignment rule; tables read back from a chip are only
        held to what esp_partition itself needs.
        """
        label = self.label.encode()
        if not label or len(label) > MAX_LABEL_LEN or b"\x00" in label:
            raise PartitionInvalid(
                f"partition label {self.label!r} must be 1..{MAX_LABEL_LEN} bytes without NUL"
            )
        for name, value, limit in (
            ("type", self.type, 0xFE),
            ("subtype", self.subtype, 0xFF),
        ):
            if not 0 <= value <= limit:
                raise PartitionInvalid(f"partition {self.label}: {name} {value} is not 0..{limit}")
        if self.offset < 0 or self.size <= 0 or self.end > 0xFFFFFFFF:
            raise PartitionInvalid(
                f"partition {self.label}: offset 0x{self.offset:x} size 0x{self.size:x} "
                "is not a positive 32-bit range"
            )
        align = 0x10000 if self.type == TYPE_APP else PARTITION_TABLE_SECTOR
        if strict and self.offset % align:
            raise PartitionInvalid(
                f"partition {self.label}: offset 0x{self.offset:x} is not aligned to 0x{align:x}"
            )
        if not 0 <= self.flags <= 0xFFFFFFFF:
            raise PartitionInvalid(f"partition {self.label}: flags 0x{self.flags:x} not 32-bit")

    def to_binary(self) -> bytes:
        self.check()
        return _ENTRY.pack(
            ENTRY_MAGIC,
            self.type,
            self.subtype,
            self.offset,
            self.size,
            self.label.encode(),
            self.flags,
        )

    @classmethod
    def from_binary(cls, row: bytes) -> Partition:
        if len(row) != ENTRY_SIZE:
            raise PartitionTableCorrupt(f"partition entry is {len(row)} bytes, expected 32")
        magic, ptype, subtype, offset, size, raw_label, flags = _ENTRY.unpack(row)
        if magic != ENTRY_MAGIC:
            raise PartitionTableCorrupt(
                f"partition entry has magic {magic.hex()} instead of aa50: "
                "the table is damaged; rewrite it (e.g. rig rom-server recreates a blank flash)"
            )
        raw_label = raw_label.split(b"\x00", 1)[0]
        try:
            label = raw_label.decode()
        except UnicodeDecodeError:
            raise PartitionTableCorrupt(
                f"partition label {raw_label!r} is not UTF-8: the table is damaged"
            ) from None
        return cls(label, ptype, subtype, offset, size, flags)

    def to_csv(self) -> str:
        flags = ":".join(name for name, bit in FLAG_NAMES.items() if self.flags & bit)
        return ",".join(
            (
                self.label,
                self.type_name,
                self.subtype_name,
                f"0x{self.offset:x}",
                f"0x{self.size:x}",
                flags,
            )
        )


@dataclass(frozen=True)
class PartitionTable:
    """An ordered partition table, as ESP-IDF's bootloader and ``esp_partition_find`` see it."""

    partitions: tuple[Partition, ...]
    has_md5: bool = True

    def __iter__(self) -> Iterator[Partition]:
        return iter(self.partitions)

    def __len__(self) -> int:
        return len(self.partitions)

    def validate(self, table_offset: int | None = PARTITION_TABLE_OFFSET) -> None:
        """Raise :class:`PartitionInvalid` for bad entries, duplicate labels or overlaps.

        ``table_offset=None`` checks a table read back from flash: no alignment rule and no
        check against the table's own sector (its position is wherever it was read from).
        """
        labels: set[str] = set()
        for p in self.partitions:
            p.check(strict=table_offset is not None)
            if p.label in labels:
                raise PartitionInvalid(f"partition label {p.label!r} is used twice")
            labels.add(p.label)
        previous: Partition | None = None
        for p in sorted(self.partitions, key=lambda q: q.offset):
            if table_offset is not None and p.offset < table_offset + PARTITION_TABLE_SECTOR:
                end = table_offset + PARTITION_TABLE_SECTOR
                raise PartitionInvalid(
                    f"partition {p.label} at 0x{p.offset:x} overlaps the partition table "
                    f"(which ends at 0x{end:x})"
                )
            if previous is not None and p.offset < previous.end:
                raise PartitionInvalid(
                    f"partition {p.label} at 0x{p.offset:x} overlaps {previous.label} "
                    f"(0x{previous.offset:x}..0x{previous.end - 1:x})"
                )
            previous = p

    def to_binary(self) -> bytes:
        """The 0xC00-byte image ``gen_esp32part.py`` would write for this table."""
        self.validate()
        body = b"".join(p.to_binary() for p in self.partitions)
        if self.has_md5:
            body += _MD5_ROW_PREFIX + hashlib.md5(body).digest()
        if len(body) >= PARTITION_TABLE_MAX_LEN:
            raise PartitionInvalid(
                f"{len(self.partitions)} partitions do not fit in a 0x{PARTITION_TABLE_MAX_LEN:x}"
                "-byte table: remove some"
            )
        return body + b"\xff" * (PARTITION_TABLE_MAX_LEN - len(body))

    @classmethod
    def from_binary(cls, data: bytes, where: str = "the partition table") -> PartitionTable:
        """Parse a table; raise a typed error saying what is wrong with ``where``."""
        if len(data) < ENTRY_SIZE or data[:ENTRY_SIZE] == _END_ROW:
            raise PartitionTableMissing(
                f"no partition table in {where} (it is blank): flash a partition table "
                "(the default one, or your project's partitions.csv) first"
            )
        md5 = hashlib.md5()
        partitions: list[Partition] = []
        has_md5 = False
        limit = min(len(data), PARTITION_TABLE_MAX_LEN)
        for at in range(0, limit - limit % ENTRY_SIZE, ENTRY_SIZE):
            row = data[at : at + ENTRY_SIZE]
            if row == _END_ROW:
                table = cls(tuple(partitions), has_md5)
                try:
                    table.validate(table_offset=None)
                except PartitionInvalid as exc:
                    raise PartitionTableCorrupt(f"{where} is inconsistent: {exc}") from None
                return table
            if row[:2] == MD5_MAGIC:
                if row[16:] != md5.digest():
                    raise PartitionTableCorrupt(
                        f"{where} fails its MD5 check at entry {at // ENTRY_SIZE}: "
                        "the table is damaged; reflash it"
                    )
                has_md5 = True
                continue
            md5.update(row)
            try:
                partitions.append(Partition.from_binary(row))
            except PartitionTableCorrupt as exc:
                raise PartitionTableCorrupt(f"{where}, entry {at // ENTRY_SIZE}: {exc}") from None
        raise PartitionTableCorrupt(
            f"{where} has no end-of-table marker within 0x{PARTITION_TABLE_MAX_LEN:x} bytes: "
            "the table is damaged; reflash it"
        )

    def find(
        self,
        type: int | str | None = None,
        subtype: int | str | None = None,
        label: str | None = None,
    ) -> Partition:
        """The first partition matching every given criterion, like ``esp_partition_find_first``."""
        ptype = _parse_type(type) if type is not None else None
        psub: int | None = None
        if subtype is not None:
            if isinstance(subtype, str):
                if ptype is None:
                    raise PartitionNotFound(f"subtype {subtype!r} given by name needs a type")
                psub = _parse_subtype(ptype, subtype)
            else:
                psub = subtype
        for p in self.partitions:
            if ptype is not None and p.type != ptype:
                continue
            if psub is not None and p.subtype != psub:
                continue
            if label is not None and p.label != label:
                continue
            return p
        wanted = ", ".join(
            f"{k}={v}"
            for k, v in (("type", type), ("subtype", subtype), ("label", label))
            if v is not None
        )
        have = ", ".join(f"{p.label} ({p.type_name}/{p.subtype_name})" for p in self.partitions)
        raise PartitionNotFound(
            f"no partition with {wanted or 'any attributes'} in the table "
            f"(it has: {have or 'none'}): add one to the partition table"
        )

    def to_csv(self) -> str:
        rows = ["# Name, Type, SubType, Offset, Size, Flags"]
        rows += [p.to_csv() for p in self.partitions]
        return "\n".join(rows) + "\n"

    @classmethod
    def from_csv(cls, text: str, table_offset: int = PARTITION_TABLE_OFFSET) -> PartitionTable:
        """Parse ESP-IDF's partitions.csv, filling empty offsets the way gen_esp32part does."""
        rows: list[tuple[int, list[str]]] = []
        for line_no, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = [f.strip() for f in (line + ",,,,").split(",")]
            rows.append((line_no, fields))
        partitions: list[Partition] = []
        next_free = table_offset + PARTITION_TABLE_SECTOR
        for line_no, fields in rows:
            try:
                ptype = _parse_type(fields[1])
                psub = (
                    _parse_subtype(ptype, fields[2])
                    if fields[2]
                    else SUBTYPE_NAMES[TYPE_DATA]["undefined"]
                )
                size = _parse_size(fields[4])
                if fields[3]:
                    offset = _parse_size(fields[3])
                else:
                    align = 0x10000 if ptype == TYPE_APP else PARTITION_TABLE_SECTOR
                    offset = -(-next_free // align) * align
                flags = 0
                for flag in filter(None, fields[5].split(":")):
                    if flag not in FLAG_NAMES:
                        raise PartitionInvalid(f"unknown flag {flag!r}")
                    flags |= FLAG_NAMES[flag]
            except (PartitionError, ValueError) as exc:
                raise PartitionInvalid(f"partitions.csv line {line_no}: {exc}") from None
            if size < 0:  # a negative size means "up to this end offset"
                size = -size - offset
            partitions.append(Partition(fields[0], ptype, psub, offset, size, flags))
            next_free = offset + size
        table = cls(tuple(partitions))
        table.validate(table_offset)
        return table


def _parse_type(value: int | str) -> int:
    if isinstance(value, int):
        return value
    if value in TYPE_NAMES:
        return TYPE_NAMES[value]
    try:
        return int(value, 0)
    except ValueError:
        raise PartitionInvalid(
            f"unknown partition type {value!r} (known: {', '.join(TYPE_NAMES)})"
        ) from None


def _parse_subtype(ptype: int, value: str) -> int:
    names = SUBTYPE_NAMES.get(ptype, {})
    if value in names:
        return names[value]
    try:
        return int(value, 0)
    except ValueError:
        raise PartitionInvalid(
            f"unknown subtype {value!r} for type {_type_name(ptype)} (known: {', '.join(names)})"
        ) from None


def _parse_size(value: str) -> int:
    if not value:
        raise PartitionInvalid("size can't be empty")
    lowered = value.lower()
    for suffix, multiplier in (("k", 1024), ("m", 1024 * 1024)):
        if lowered.endswith(suffix):
            return _parse_size(value[:-1]) * multiplier
    return int(value, 0)


DEFAULT_NVS_OFFSET = 0x9000
DEFAULT_NVS_SIZE = 0x6000

# ESP-IDF's "Single factory app, no OTA" table (partitions_singleapp.csv).
DEFAULT_PARTITION_TABLE = PartitionTable(
    (
        Partition("nvs", TYPE_DATA, SUBTYPE_DATA_NVS, DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE),
        Partition("phy_init", TYPE_DATA, SUBTYPE_DATA_PHY, 0xF000, 0x1000),
        Partition("factory", TYPE_APP, SUBTYPE_APP_FACTORY, 0x10000, 0x100000),
    )
)


def read_partition_table(
    source: Flash | bytes, table_offset: int = PARTITION_TABLE_OFFSET
) -> PartitionTable:
    """Read the table from a flash chip or a whole-flash image (bytes starting at address 0).

    Bytes shorter than ``table_offset`` are taken to be the table itself (a partitions.bin).
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
        if len(data) > table_offset:
            data = data[table_offset : table_offset + PARTITION_TABLE_MAX_LEN]
            where = f"the image at 0x{table_offset:x}"
        else:
            where = "the partition table image"
    else:
        if source.size < table_offset + PARTITION_TABLE_MAX_LEN:
            raise PartitionTableMissing(
                f"the {source.size:#x}-byte flash is too small to hold a partition table "
                f"at 0x{table_offset:x}: use a flash of 1 MB or more"
            )
        try:
            data = source.read(table_offset, PARTITION_TABLE_MAX_LEN)
        except FlashError as exc:
            raise PartitionTableCorrupt(f"cannot read the partition table: {exc}") from None
        where = f"flash at 0x{table_offset:x}"
    return PartitionTable.from_binary(data, where)


def find_partition(
    source: Flash | bytes,
    type: int | str | None = None,
    subtype: int | str | None = None,
    label: str | None = None,
    table_offset: int = PARTITION_TABLE_OFFSET,
) -> Partition:
    """Read the table from ``source`` and return the first matching partition."""
    return read_partition_table(source, table_offset).find(type, subtype, label)


def find_nvs_partition(source: Flash | bytes, label: str | None = "nvs") -> Partition:
    """The NVS partition (data/nvs, labelled ``label`` unless None), as nvs_flash_init finds it."""
    return find_partition(source, TYPE_DATA, SUBTYPE_DATA_NVS, label)


def write_partition_table(
    flash: Flash,
    table: PartitionTable = DEFAULT_PARTITION_TABLE,
    table_offset: int = PARTITION_TABLE_OFFSET,
) -> None:
    """Erase the table's sector and write ``table`` there."""
    image = table.to_binary()
    for p in table:
        if p.end > flash.size:
            raise PartitionInvalid(
                f"partition {p.label} ends at 0x{p.end:x}, beyond the {flash.size:#x}-byte flash"
            )
    flash.erase(table_offset, PARTITION_TABLE_SECTOR)
    flash.write(table_offset, image)


class PartitionFlash:
    """A :class:`~firmware_ref.hal.Flash` window onto one partition (offsets are relative).

    Like ``esp_partition_write``, accesses beyond the partition are refused rather than
    spilling into the neighbour.
    """

    def __init__(self, flash: Flash, partition: Partition | tuple[int, int]) -> None:
        offset, size = (
            (partition.offset, partition.size) if isinstance(partition, Partition) else partition
        )
        self.SECTOR_SIZE = flash.SECTOR_SIZE
        if offset % self.SECTOR_SIZE or size % self.SECTOR_SIZE or size <= 0:
            raise PartitionInvalid(
                f"partition 0x{offset:x}+0x{size:x} is not a whole number of "
                f"{self.SECTOR_SIZE}-byte sectors"
            )
        if offset + size > flash.size:
            raise PartitionInvalid(
                f"partition 0x{offset:x}+0x{size:x} runs past the {flash.size:#x}-byte flash"
            )
        self._flash = flash
        self.offset = offset
        self._size = size

    @property
    def size(self) -> int:
        return self._size

    def _check(self, offset: int, length: int) -> None:
        if offset < 0 or length < 0 or offset + length > self._size:
            raise FlashError(
                f"access 0x{offset:x}+0x{length:x} is outside the 0x{self._size:x}-byte partition"
            )

    def read(self, offset: int, length: int) -> bytes:
        self._check(offset, length)
        return self._flash.read(self.offset + offset, length)

    def write(self, offset: int, data: bytes) -> None:
        self._check(offset, len(data))
        self._flash.write(self.offset + offset, data)

    def erase(self, offset: int, length: int) -> None:
        self._check(offset, length)
        self._flash.erase(self.offset + offset, length)
