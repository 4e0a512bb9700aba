"""The emulator's eFuse key blocks, its flash-encryption engine and HMAC peripheral, and the
firmware port's key providers: checked against Espressif's own tools (espsecure's flash
encryption, the NVS generator's HMAC key derivation) and through the ROM loader."""

from __future__ import annotations

import io
import stat
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import espsecure
import pytest
from rom_wire import MAC, STUB_ENTRY, Host

from firmware_ref.nvs.encrypted import NvsKeysError, NvsSecurityKeys, parse_keys_partition
from firmware_ref.nvs.mount import nvs_flash_init, nvs_security_keys
from firmware_ref.nvs.sec_provider import keys_from_hmac
from firmware_ref.partitions import (
    DEFAULT_PARTITION_TABLE,
    FLAG_ENCRYPTED,
    SUBTYPE_DATA_NVS_KEYS,
    TYPE_DATA,
    Partition,
    PartitionTable,
    write_partition_table,
)
from rig.rom import protocol as p
from rig.rom.chip import EFUSE_BASE, ChipRegisters, EfuseBlock, SpiFlashChip
from rig.rom.protocol import RomLoader
from rig.sim.efuse import EfuseError, Efuses, KeyPurpose
from rig.sim.flash import MemoryFlash

KEY = bytes(range(0x40, 0x60))
PLAIN = bytes(range(256)) * 16


def test_flash_encryption_matches_espsecure_at_aligned_and_odd_offsets() -> None:
    efuses = Efuses()
    efuses.burn_key(0, KEY, KeyPurpose.XTS_AES_128_KEY)
    efuses.spi_boot_crypt_cnt = 1
    for address, length in ((0x110000, 4096), (0x9010, 0x70), (0x20000 + 0x30, 0x1A0)):
        data = PLAIN[:length]
        out = io.BytesIO()
        espsecure.encrypt_flash_data(io.BytesIO(KEY), out, address, 0, True, io.BytesIO(data))
        cipher = efuses.flash_encrypt(address, data)
        assert cipher == out.getvalue()
        assert efuses.flash_decrypt(address, cipher) == data
    # a unit encrypted in two 16-byte aligned pieces equals the whole (the ROM's buffering)
    whole = efuses.flash_encrypt(0x1000, PLAIN[:0x80])
    assert efuses.flash_encrypt(0x1000, PLAIN[:0x30]) + efuses.flash_encrypt(
        0x1030, PLAIN[0x30:0x80]
    ) == whole


def test_read_protected_key_reads_as_zeros_and_burns_once(tmp_path: Path) -> None:
    path = tmp_path / "efuse.json"
    efuses = Efuses(path)
    with pytest.raises(EfuseError, match="not enabled"):
        efuses.flash_encrypt(0, b"\x00" * 16)
    efuses.ensure_flash_encryption(lambda n: KEY)
    assert efuses.flash_encryption_enabled
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    regs = ChipRegisters(EfuseBlock(b"\x7c\xdf\xa1\x00\x00\x01"), SpiFlashChip(MemoryFlash()),
                         efuses)
    # purpose XTS_AES_128_KEY (4) in KEY_PURPOSE_0, CRYPT_CNT odd, RD_DIS bit 0
    assert (regs.read(EFUSE_BASE + 0x34) >> 24) & 0xF == 4
    assert (regs.read(EFUSE_BASE + 0x34) >> 18) & 0x7 == 1
    assert regs.read(EFUSE_BASE + 0x30) & 1
    words = b"".join(regs.read(EFUSE_BASE + 0x9C + 4 * i).to_bytes(4, "little")
                     for i in range(8))
    assert words == b"\x00" * 32
    # an unprotected user block reads back as burned
    efuses.burn_key(1, KEY, KeyPurpose.USER, read_protect=False)
    words = b"".join(regs.read(EFUSE_BASE + 0xBC + 4 * i).to_bytes(4, "little")
                     for i in range(8))
    assert words == KEY
    with pytest.raises(EfuseError, match="already burned"):
        efuses.burn_key(1, KEY, KeyPurpose.HMAC_UP)
    # the fuses survive a power cycle (the state directory's file)
    again = Efuses(path)
    assert again.flash_encryption_enabled
    assert again.flash_encrypt(0x100, PLAIN[:32]) == efuses.flash_encrypt(0x100, PLAIN[:32])
    assert KEY.hex() not in repr(again.blocks)


def test_damaged_efuse_file_is_refused_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "efuse.json"
    path.write_text("{not json")
    with pytest.raises(EfuseError, match="not this emulator's eFuse file"):
        Efuses(path)


def test_hmac_scheme_keys_match_the_generators_key_protect_hmac(tmp_path: Path) -> None:
    hmac_key = bytes(range(0xA0, 0xC0))
    (tmp_path / "hmac.bin").write_bytes(hmac_key)
    subprocess.run(
        [sys.executable, "-m", "esp_idf_nvs_partition_gen", "generate-key",
         "--key_protect_hmac", "--kp_hmac_inputkey", str(tmp_path / "hmac.bin"),
         "--keyfile", "k.bin", "--outdir", str(tmp_path)],
        check=True, capture_output=True,
    )  # fmt: skip
    from_generator = parse_keys_partition((tmp_path / "keys" / "k.bin").read_bytes())
    efuses = Efuses()
    efuses.burn_key(2, hmac_key, KeyPurpose.HMAC_UP)
    derived = keys_from_hmac(efuses, 2)
    assert derived == from_generator
    with pytest.raises(EfuseError, match="no HMAC_UP key"):
        efuses.hmac_upstream(0, b"x")


class _Engine:
    def __init__(self, flash: MemoryFlash, efuses: Efuses) -> None:
        self.flash, self.efuses = flash, efuses

    def read_decrypted(self, address: int, length: int) -> bytes:
        return self.efuses.flash_decrypt(address, self.flash.read(address, length))

    def read_raw(self, address: int, length: int) -> bytes:
        return self.flash.read(address, length)


def _table(flags: int) -> PartitionTable:
    return PartitionTable((*DEFAULT_PARTITION_TABLE.partitions,
                           Partition("nvs_key", TYPE_DATA, SUBTYPE_DATA_NVS_KEYS, 0x110000,
                                     0x1000, flags)))


def test_firmware_reads_its_keys_through_flash_encryption_only() -> None:
    flash = MemoryFlash()
    efuses = Efuses()
    efuses.ensure_flash_encryption(lambda n: KEY)
    keys = NvsSecurityKeys(b"\x11" * 32, b"\x22" * 32)
    write_partition_table(flash, _table(FLAG_ENCRYPTED))
    engine = _Engine(flash, efuses)
    # erased key partition: no keys (the board boots unprovisioned)
    with pytest.raises(NvsKeysError, match="erased"):
        nvs_security_keys(flash, engine)
    flash.write(0x110000, efuses.flash_encrypt(0x110000, keys.keys_partition()))
    assert keys.eky not in flash.read(0x110000, 4096)
    assert nvs_security_keys(flash, engine) == keys
    with pytest.raises(NvsKeysError, match="flash encryption is not enabled"):
        nvs_security_keys(flash, None)
    # no key partition and no HMAC key: plain NVS
    plain = MemoryFlash()
    write_partition_table(plain, DEFAULT_PARTITION_TABLE)
    assert nvs_security_keys(plain, engine) is None
    nvs_flash_init(plain, keys=None)


def test_a_key_partition_without_the_encrypted_flag_is_refused() -> None:
    flash = MemoryFlash()
    write_partition_table(flash, _table(0))
    efuses = Efuses()
    efuses.ensure_flash_encryption(lambda n: KEY)
    with pytest.raises(NvsKeysError, match="not flagged encrypted"):
        nvs_security_keys(flash, _Engine(flash, efuses))


def _loader_host(efuses: Efuses) -> Host:
    flash = MemoryFlash()
    return Host(RomLoader(flash, EfuseBlock(MAC), stub_entries={STUB_ENTRY}, efuses=efuses))


def test_rom_and_stub_encrypted_writes_go_through_the_engine() -> None:
    efuses = Efuses()
    efuses.ensure_flash_encryption(lambda n: KEY)
    data = PLAIN[:0x1000]
    # ROM loader: FLASH_BEGIN with the encrypt word set
    h = _loader_host(efuses)
    h.attach()
    assert h.call(p.FLASH_BEGIN, struct.pack("<IIIII", 0x1000, 1, 0x1000, 0x110000, 1)).ok
    assert h.call_block(p.FLASH_DATA, 0, data).ok
    raw = h.loader.flash.read(0x110000, 0x1000)
    assert raw == efuses.flash_encrypt(0x110000, data) and raw != data
    # stub: compressed, so the inflated pieces do not fall on 16-byte boundaries
    s = _loader_host(efuses)
    s.start_stub()
    packed = zlib.compress(data, 9)
    assert s.call(p.FLASH_DEFL_BEGIN,
                  struct.pack("<IIIII", len(data), 2, 0x400, 0x110000, 1)).ok
    halves = (packed[: len(packed) // 2 + 3], packed[len(packed) // 2 + 3 :])
    for seq, part in enumerate(halves):
        assert s.call_block(p.FLASH_DEFL_DATA, seq, part).ok
    assert s.call(p.FLASH_DEFL_END, struct.pack("<I", 1)).ok
    assert s.loader.flash.read(0x110000, 0x1000) == raw
    # without flash encryption the encrypt word is refused (invalid parameter)
    plain = _loader_host(Efuses())
    plain.attach()
    assert plain.call(p.FLASH_BEGIN,
                      struct.pack("<IIIII", 0x1000, 1, 0x1000, 0x110000, 1)).code == 0x01
