"""The emulated ESP32-S3 eFuse controller: bits burned through PGM_DATA/CHECK_VALUE, CONF
and CMD only go from 0 to 1, show in the read registers after a reload, a write-protected
block takes nothing, a read-protected key block reads as zeros while the HMAC peripheral
still uses it, the RS code is checked; and the real espefuse burn-key over the ROM port."""

from __future__ import annotations

import hashlib
import hmac
import json
import stat
import struct
from collections.abc import Iterator
from pathlib import Path

import pytest

from rig.rom.chip import EFUSE_BASE, ChipRegisters, EfuseBlock, SpiFlashChip
from rig.rom.protocol import RomLoader
from rig.rom.server import RomServer, esptool_stub_entries
from rig.sim import efuse as efc
from rig.sim.efuse import EfuseError, Efuses, KeyPurpose, rs_check
from rig.sim.flash import MemoryFlash

MAC = bytes.fromhex("7CDFA1000001")
KEY = bytes(range(0x40, 0x60))
KEY2_BLOCK = efc.FIRST_KEY_BLOCK + 2  # BLOCK_KEY2 is the controller's block 6


def regs(efuses: Efuses) -> ChipRegisters:
    return ChipRegisters(EfuseBlock(MAC), SpiFlashChip(MemoryFlash()), efuses)


def burn(r: ChipRegisters, block: int, data: bytes, check: bytes | None = None,
         op_code: int = efc.WRITE_OP_CODE) -> None:
    """espefuse's register sequence for one block."""
    words = struct.unpack("<8I", data.ljust(32, b"\x00"))
    for i, w in enumerate(words):
        r.write(EFUSE_BASE + efc.PGM_DATA0 + 4 * i, w)
    if block:
        for i, w in enumerate(struct.unpack("<3I", rs_check(data) if check is None else check)):
            r.write(EFUSE_BASE + efc.PGM_CHECK_VALUE0 + 4 * i, w)
    r.write(EFUSE_BASE + efc.CONF, op_code)
    r.write(EFUSE_BASE + efc.CMD, efc.PGM_CMD | block << 2)
    assert r.read(EFUSE_BASE + efc.CMD) & efc.PGM_CMD == 0  # done
    for i in range(11):
        r.write(EFUSE_BASE + efc.PGM_DATA0 + 4 * i, 0)


def reload(r: ChipRegisters) -> None:
    r.write(EFUSE_BASE + efc.CONF, efc.READ_OP_CODE)
    r.write(EFUSE_BASE + efc.CMD, efc.READ_CMD)


def block_words(r: ChipRegisters, block: int) -> bytes:
    base = EFUSE_BASE + efc.RD_BLOCK_BASE[block]
    return b"".join(struct.pack("<I", r.read(base + 4 * i)) for i in range(8))


def block0(r: ChipRegisters, word: int) -> int:
    return r.read(EFUSE_BASE + efc.RD_WR_DIS + 4 * word)


def test_burned_bits_show_after_a_reload_and_never_clear() -> None:
    efuses = Efuses()
    r = regs(efuses)
    burn(r, KEY2_BLOCK, KEY)
    assert block_words(r, KEY2_BLOCK) == bytes(32)  # the read registers wait for READ_CMD
    reload(r)
    assert block_words(r, KEY2_BLOCK) == KEY
    # burning zeros clears nothing; the bits stay
    burn(r, KEY2_BLOCK, bytes(32), check=bytes(12))
    reload(r)
    assert block_words(r, KEY2_BLOCK) == KEY
    assert r.read(EFUSE_BASE + efc.RD_RS_ERR0) == 0
    # more bits ORed in: the block's RS code no longer matches, the controller says so
    burn(r, KEY2_BLOCK, b"\xff" * 32, check=bytes(12))
    reload(r)
    assert (r.read(EFUSE_BASE + efc.RD_RS_ERR0) >> 20) & 0x8  # BLOCK_KEY2's fail bit


def test_the_wrong_opcode_and_write_protection_burn_nothing() -> None:
    efuses = Efuses()
    r = regs(efuses)
    burn(r, KEY2_BLOCK, KEY, op_code=0x1234)
    reload(r)
    assert block_words(r, KEY2_BLOCK) == bytes(32) and efuses.key_block(2) is None
    # WR_DIS bit 19 + block: the block takes nothing afterwards
    burn(r, 0, struct.pack("<I", 1 << (efc.WR_DIS_BLOCK_BASE + KEY2_BLOCK)))
    burn(r, KEY2_BLOCK, KEY)
    reload(r)
    assert block_words(r, KEY2_BLOCK) == bytes(32)
    # KEY_PURPOSE_2's write-disable bit (8 + 2) freezes that field only
    burn(r, 0, struct.pack("<I", 1 << (efc.WR_DIS_KEY_PURPOSE0 + 2)))
    burn(r, 0, struct.pack("<4I", 0, 0, 0, 0x0F0F))  # purposes 2 and 4 to 0xF
    reload(r)
    assert block0(r, 3) & 0xFFFF == 0x0F00  # KEY_PURPOSE_4 took it, KEY_PURPOSE_2 did not
    # the factory's BLOCK1 (MAC) is write-protected
    assert block0(r, 0) >> (efc.WR_DIS_BLOCK_BASE + 1) & 1


def test_a_read_protected_hmac_key_reads_as_zeros_but_the_hmac_peripheral_uses_it() -> None:
    efuses = Efuses()
    r = regs(efuses)
    burn(r, KEY2_BLOCK, KEY)
    burn(r, 0, struct.pack("<4I", 0, 0, 0, int(KeyPurpose.HMAC_UP)))  # KEY_PURPOSE_2
    burn(r, 0, struct.pack("<2I", 0, 1 << 2))  # RD_DIS bit 2
    reload(r)
    assert block_words(r, KEY2_BLOCK) == bytes(32)
    assert block0(r, 1) & 0x7F == 0b100 and block0(r, 3) & 0xF == 8
    msg = b"\x5a\x5a\xbe\xae" * 8
    assert efuses.hmac_upstream(2, msg) == hmac.new(KEY, msg, hashlib.sha256).digest()
    assert efuses.key_block(2) is not None and efuses.find(KeyPurpose.HMAC_UP) == 2


def test_burn_key_refuses_a_used_block_and_the_state_persists_0600(tmp_path: Path) -> None:
    path = tmp_path / "efuse.json"
    efuses = Efuses(path)
    efuses.burn_key(0, KEY, KeyPurpose.HMAC_UP)
    with pytest.raises(EfuseError, match="already burned"):
        efuses.burn_key(0, bytes(32), KeyPurpose.USER)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    again = Efuses(path)
    assert again.find(KeyPurpose.HMAC_UP) == 0 and again.free_block() == 1
    assert again.hmac_upstream(0, b"m") == efuses.hmac_upstream(0, b"m")
    # burned read-protected: the read registers show zeros for it after a restart too
    assert all(v == 0 for a, v in again.read_words().items()
               if efc.RD_BLOCK_BASE[4] <= a < efc.RD_BLOCK_BASE[5])
    again.spi_boot_crypt_cnt = 1
    with pytest.raises(EfuseError, match="never cleared"):
        again.spi_boot_crypt_cnt = 0
    assert Efuses(path).spi_boot_crypt_cnt == 1


def test_the_first_file_format_still_loads(tmp_path: Path) -> None:
    path = tmp_path / "efuse.json"
    path.write_text(json.dumps({"blocks": [{"data": KEY.hex(), "purpose": 4,
                                            "read_protected": True}, None, None, None, None,
                                           None], "spi_boot_crypt_cnt": 1}))
    efuses = Efuses(path)
    assert efuses.flash_encryption_enabled and efuses.find(KeyPurpose.XTS_AES_128_KEY) == 0
    block = efuses.key_block(0)
    assert block is not None and block.read_protected and block.data == KEY


@pytest.fixture(scope="module")
def rom() -> Iterator[tuple[str, Efuses]]:
    efuses = Efuses()
    loader = RomLoader(MemoryFlash(4 << 20), EfuseBlock(MAC),
                       stub_entries=esptool_stub_entries(), efuses=efuses)
    server = RomServer(loader)
    url = server.start()
    yield url, efuses
    server.stop()
    assert server.failure is None


@pytest.mark.slow
def test_the_real_espefuse_burns_an_hmac_key_and_refuses_a_second_burn(
    rom: tuple[str, Efuses]
) -> None:
    """Through provision-keys' own connection (EsptoolBoard: espefuse as a library)."""
    import esptool

    from provisioning.flasher import EsptoolBoard

    url, efuses = rom
    msg = b"\xa5\xa5\xde\xce" * 8
    with EsptoolBoard(url, stub=True) as board:
        assert all(b.unused for b in board.efuse_key_blocks())
        board.burn_hmac_key(3, KEY)
        assert efuses.hmac_upstream(3, msg) == hmac.new(KEY, msg, hashlib.sha256).digest()
        state = board.efuse_key_blocks()[3]
        assert state.purpose == "HMAC_UP" and state.read_protected and state.reads_as_zeros
        assert not state.unused
        with pytest.raises(esptool.FatalError, match="read-protected"):
            board.burn_hmac_key(3, bytes(range(32)))
    assert efuses.hmac_upstream(3, msg) == hmac.new(KEY, msg, hashlib.sha256).digest()
