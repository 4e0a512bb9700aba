"""Partition tables against bytes produced by ESP-IDF v5.4's gen_esp32part.py."""

from __future__ import annotations

import hashlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.hal import FlashError
from firmware_ref.partitions import (
    DEFAULT_PARTITION_TABLE,
    FLAG_ENCRYPTED,
    FLAG_READONLY,
    PARTITION_TABLE_MAX_LEN,
    PARTITION_TABLE_OFFSET,
    SUBTYPE_DATA_NVS,
    TYPE_APP,
    TYPE_DATA,
    Partition,
    PartitionError,
    PartitionFlash,
    PartitionInvalid,
    PartitionNotFound,
    PartitionTable,
    PartitionTableCorrupt,
    PartitionTableMissing,
    find_nvs_partition,
    find_partition,
    read_partition_table,
    write_partition_table,
)
from rig.sim.flash import MemoryFlash

# `gen_esp32part.py partitions_singleapp.csv out.bin` (ESP-IDF v5.4), FF padding stripped.
GEN_SINGLEAPP = bytes.fromhex(
    "aa50010200900000006000006e76730000000000000000000000000000000000"
    "aa50010100f00000001000007068795f696e6974000000000000000000000000"
    "aa5000000000010000001000666163746f727900000000000000000000000000"
    "ebebfffffffffffffffffffffffffffff4ad4f4538564b5d7435b62c75b69524"
)
GEN_SINGLEAPP_MD5_OF_FILE = "5d61d196adc3dba01928f264eb169be7"

# The same tool on an OTA layout with an encrypted nvs_keys and a readonly spiffs partition:
#   nvs,data,nvs,0x9000,0x4000 / otadata,data,ota,0xd000,0x2000 / phy_init,data,phy,0xf000,
#   0x1000 / ota_0,app,ota_0,0x10000,0x180000 / ota_1,app,ota_1,,0x180000 /
#   nvs_key,data,nvs_keys,,0x1000,encrypted / storage,data,spiffs,,0x10000,readonly
GEN_OTA_CSV = """\
# Name,   Type, SubType, Offset,  Size, Flags
nvs,      data, nvs,     0x9000,  0x4000,
otadata,  data, ota,     0xd000,  0x2000,
phy_init, data, phy,     0xf000,  0x1000,
ota_0,    app,  ota_0,   0x10000, 0x180000,
ota_1,    app,  ota_1,   ,        0x180000,
nvs_key,  data, nvs_keys,,        0x1000, encrypted
storage,  data, spiffs,  ,        0x10000, readonly
"""
GEN_OTA = bytes.fromhex(
    "aa50010200900000004000006e76730000000000000000000000000000000000"
    "aa50010000d00000002000006f74616461746100000000000000000000000000"
    "aa50010100f00000001000007068795f696e6974000000000000000000000000"
    "aa50001000000100000018006f74615f30000000000000000000000000000000"
    "aa50001100001900000018006f74615f31000000000000000000000000000000"
    "aa50010400003100001000006e76735f6b657900000000000000000001000000"
    "aa500182001031000000010073746f7261676500000000000000000002000000"
    "ebebffffffffffffffffffffffffffff45fa3d9b40edd1970a5b354e32ec8d97"
)


def _padded(body: bytes) -> bytes:
    return body + b"\xff" * (PARTITION_TABLE_MAX_LEN - len(body))


def test_default_table_is_byte_identical_to_gen_esp32part() -> None:
    image = DEFAULT_PARTITION_TABLE.to_binary()
    assert image == _padded(GEN_SINGLEAPP)
    assert hashlib.md5(image).hexdigest() == GEN_SINGLEAPP_MD5_OF_FILE


def test_default_table_has_nvs_at_0x9000() -> None:
    nvs = DEFAULT_PARTITION_TABLE.find("data", "nvs")
    assert (nvs.label, nvs.offset, nvs.size) == ("nvs", 0x9000, 0x6000)
    assert DEFAULT_PARTITION_TABLE.find(label="factory").offset == 0x10000


def test_csv_with_flags_and_auto_offsets_matches_gen_esp32part() -> None:
    table = PartitionTable.from_csv(GEN_OTA_CSV)
    assert table.to_binary() == _padded(GEN_OTA)
    parsed = PartitionTable.from_binary(_padded(GEN_OTA))
    assert parsed == table
    assert parsed.find(label="ota_1").offset == 0x190000
    assert parsed.find(label="nvs_key").flags == FLAG_ENCRYPTED
    assert parsed.find(label="storage").flags == FLAG_READONLY
    assert parsed.find(label="storage").readonly


def test_csv_round_trip() -> None:
    table = PartitionTable.from_csv(GEN_OTA_CSV)
    assert PartitionTable.from_csv(table.to_csv()) == table


def test_find_partition_in_flash_and_in_whole_image() -> None:
    flash = MemoryFlash(4 * 1024 * 1024)
    write_partition_table(flash)
    assert find_nvs_partition(flash).offset == 0x9000
    image = flash.snapshot()
    assert find_partition(image, TYPE_DATA, SUBTYPE_DATA_NVS).size == 0x6000
    assert find_partition(_padded(GEN_SINGLEAPP), TYPE_APP, "factory").label == "factory"


def test_table_without_md5_is_read() -> None:
    body = GEN_SINGLEAPP[: 3 * 32]
    table = PartitionTable.from_binary(_padded(body))
    assert not table.has_md5
    assert len(table) == 3
    assert PartitionTable(table.partitions, has_md5=False).to_binary() == _padded(body)


def test_blank_flash_says_table_is_missing() -> None:
    with pytest.raises(PartitionTableMissing, match="blank"):
        read_partition_table(MemoryFlash(1024 * 1024))


def test_bad_md5_is_corrupt() -> None:
    damaged = bytearray(_padded(GEN_SINGLEAPP))
    damaged[12] ^= 0x01  # flip a bit inside the nvs entry
    with pytest.raises(PartitionTableCorrupt, match="MD5"):
        PartitionTable.from_binary(bytes(damaged))


def test_bad_magic_is_corrupt() -> None:
    damaged = bytearray(_padded(GEN_SINGLEAPP))
    damaged[32] = 0x00
    with pytest.raises(PartitionTableCorrupt, match="entry 1"):
        PartitionTable.from_binary(bytes(damaged))


def test_missing_end_marker_is_corrupt() -> None:
    rows = DEFAULT_PARTITION_TABLE.partitions[0].to_binary() * (PARTITION_TABLE_MAX_LEN // 32)
    with pytest.raises(PartitionTableCorrupt, match="end-of-table"):
        PartitionTable.from_binary(rows)


def test_overlap_and_bad_labels_are_refused() -> None:
    with pytest.raises(PartitionInvalid, match="overlaps"):
        PartitionTable(
            (
                Partition("a", TYPE_DATA, 2, 0x9000, 0x2000),
                Partition("b", TYPE_DATA, 1, 0xA000, 0x1000),
            )
        ).to_binary()
    with pytest.raises(PartitionInvalid, match="label"):
        Partition("x" * 17, TYPE_DATA, 2, 0x9000, 0x1000).to_binary()
    with pytest.raises(PartitionInvalid, match="aligned"):
        Partition("app", TYPE_APP, 0, 0x11000, 0x1000).to_binary()
    with pytest.raises(PartitionInvalid, match="line 1"):
        PartitionTable.from_csv("nvs, data, bogus, 0x9000, 0x6000\n")


def test_not_found_lists_what_exists() -> None:
    with pytest.raises(PartitionNotFound, match=r"nvs \(data/nvs\)"):
        DEFAULT_PARTITION_TABLE.find("data", "spiffs")


def test_partition_window_is_bounded() -> None:
    flash = MemoryFlash(1024 * 1024)
    window = PartitionFlash(flash, DEFAULT_PARTITION_TABLE.find(label="nvs"))
    window.write(0, b"\x00\x00\x00\x00")
    assert flash.read(0x9000, 4) == b"\x00" * 4
    window.erase(0, 0x1000)
    assert flash.read(0x9000, 4) == b"\xff" * 4
    with pytest.raises(FlashError, match="outside"):
        window.read(0x6000 - 2, 4)
    with pytest.raises(PartitionInvalid):
        PartitionFlash(flash, (0x9000, 0x100))


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=PARTITION_TABLE_MAX_LEN))
def test_random_bytes_give_a_table_or_a_typed_error(data: bytes) -> None:
    try:
        PartitionTable.from_binary(data)
    except PartitionError as exc:
        assert str(exc)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, PARTITION_TABLE_MAX_LEN - 1), st.integers(0, 255))
def test_single_byte_damage_is_detected_or_harmless(at: int, value: int) -> None:
    damaged = bytearray(_padded(GEN_OTA))
    damaged[at] = value
    try:
        table = PartitionTable.from_binary(bytes(damaged))
    except PartitionError:
        return
    # Accepted only if the damage left every entry as it was (e.g. in the FF tail).
    assert table == PartitionTable.from_binary(_padded(GEN_OTA))


def test_table_offset_constant() -> None:
    assert PARTITION_TABLE_OFFSET == 0x8000
