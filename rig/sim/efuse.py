"""The ESP32-S3 eFuse key blocks and the two hardware blocks that use them without ever
showing a key: the flash-encryption XTS engine and the HMAC peripheral.

Small on purpose: six 256-bit key blocks (BLOCK_KEY0..5), each with a purpose and a read
protection bit, and SPI_BOOT_CRYPT_CNT. A read-protected block reads as zeros through the
eFuse registers (what esptool and espefuse see over the ROM port); only the XTS engine (a
key of purpose XTS_AES_128_KEY) and the HMAC peripheral (HMAC_UP) use its bits. eFuse bits
only go from 0 to 1: a used key block cannot be burned again.

The flash-encryption transform is the chip's: AES-XTS over 128-byte units tweaked by the
unit's flash address, bytes reversed in and out (Espressif's hardware addressing scheme, as
``espsecure encrypt-flash-data --aes-xts`` does it; tests check that they agree). The cipher
is the ``cryptography`` package's.

What the emulated bootloader does with it (development-mode flash encryption, on the first
boot) is in :func:`Efuses.ensure_flash_encryption`; the state lives in a 0600 JSON file in
the emulator's state directory, as the chip's fuses survive power cycles.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac as hmac_mod
import json
import os
import secrets
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

KEY_BLOCKS = 6
KEY_BYTES = 32
XTS_UNIT = 0x80
ALIGN = 16


class KeyPurpose(IntEnum):
    """EFUSE_KEY_PURPOSE_n values (ESP32-S3 TRM, eFuse controller)."""

    USER = 0
    XTS_AES_256_KEY_1 = 2
    XTS_AES_256_KEY_2 = 3
    XTS_AES_128_KEY = 4
    HMAC_DOWN_ALL = 5
    HMAC_UP = 8


class EfuseError(Exception):
    """A burn the eFuse controller refuses, or a key operation with no key of that purpose."""


@dataclass
class KeyBlock:
    data: bytes = field(repr=False)
    purpose: KeyPurpose
    read_protected: bool


def _xts(key: bytes, address: int, data: bytes, decrypt: bool) -> bytes:
    """The chip's flash XTS transform of ``data`` at flash ``address`` (16-byte aligned)."""
    if address % ALIGN or len(data) % ALIGN:
        raise EfuseError("flash encryption works on 16-byte aligned, 16-byte multiple ranges")
    pad_left = address % XTS_UNIT
    padded = b"\x00" * pad_left + data
    padded += b"\x00" * (-len(padded) % XTS_UNIT)
    out = bytearray()
    unit_address = address - pad_left
    for at in range(0, len(padded), XTS_UNIT):
        tweak = struct.pack("<I", unit_address + at) + b"\x00" * 12
        cipher = Cipher(algorithms.AES(key), modes.XTS(tweak))
        op = cipher.decryptor() if decrypt else cipher.encryptor()
        block = padded[at : at + XTS_UNIT][::-1]
        out += (op.update(block) + op.finalize())[::-1]
    return bytes(out[pad_left : pad_left + len(data)])


class Efuses:
    """The key blocks and SPI_BOOT_CRYPT_CNT of one chip, optionally kept in a file."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.blocks: list[KeyBlock | None] = [None] * KEY_BLOCKS
        self.spi_boot_crypt_cnt = 0
        if path is not None and path.exists():
            self._load(path)

    # -- persistence ---------------------------------------------------------------------
    def _load(self, path: Path) -> None:
        try:
            doc = json.loads(path.read_text())
            for n, raw in enumerate(doc["blocks"][:KEY_BLOCKS]):
                if raw is not None:
                    self.blocks[n] = KeyBlock(
                        bytes.fromhex(raw["data"]), KeyPurpose(raw["purpose"]),
                        bool(raw["read_protected"]),
                    )
            self.spi_boot_crypt_cnt = int(doc["spi_boot_crypt_cnt"]) & 0x7
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise EfuseError(
                f"{path} is not this emulator's eFuse file ({type(exc).__name__}): move it "
                "away to start with blank eFuses"
            ) from None

    def save(self) -> None:
        if self.path is None:
            return
        doc = {
            "blocks": [
                None if b is None else
                {"data": b.data.hex(), "purpose": int(b.purpose),
                 "read_protected": b.read_protected}
                for b in self.blocks
            ],
            "spi_boot_crypt_cnt": self.spi_boot_crypt_cnt,
        }
        # the chip's keys: 0600, written whole then renamed
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    # -- the eFuse controller ------------------------------------------------------------
    def burn_key(
        self, block: int, data: bytes, purpose: KeyPurpose, read_protect: bool = True
    ) -> None:
        if not 0 <= block < KEY_BLOCKS:
            raise EfuseError(f"BLOCK_KEY{block} does not exist (0..{KEY_BLOCKS - 1})")
        if len(data) != KEY_BYTES:
            raise EfuseError(f"an eFuse key block holds {KEY_BYTES} bytes, not {len(data)}")
        if self.blocks[block] is not None:
            raise EfuseError(f"BLOCK_KEY{block} is already burned: eFuse bits cannot be reset")
        self.blocks[block] = KeyBlock(bytes(data), purpose, read_protect)
        self.save()

    def free_block(self) -> int:
        for n, b in enumerate(self.blocks):
            if b is None:
                return n
        raise EfuseError("every eFuse key block is used")

    def find(self, purpose: KeyPurpose) -> int | None:
        for n, b in enumerate(self.blocks):
            if b is not None and b.purpose == purpose:
                return n
        return None

    @property
    def flash_encryption_enabled(self) -> bool:
        # an odd number of bits set in SPI_BOOT_CRYPT_CNT means enabled
        return bin(self.spi_boot_crypt_cnt).count("1") % 2 == 1

    def ensure_flash_encryption(self, random: Callable[[int], bytes] = secrets.token_bytes) -> None:
        """What the bootloader does on the first boot with flash encryption configured:
        generate an XTS-AES-128 key on the chip, burn it read-protected, set CRYPT_CNT."""
        if self.flash_encryption_enabled and self.find(KeyPurpose.XTS_AES_128_KEY) is not None:
            return
        if self.find(KeyPurpose.XTS_AES_128_KEY) is None:
            self.burn_key(self.free_block(), random(KEY_BYTES), KeyPurpose.XTS_AES_128_KEY)
        self.spi_boot_crypt_cnt |= 0b001
        self.save()

    # -- hardware users of the keys (never return a key) ---------------------------------
    def _flash_key(self) -> bytes:
        n = self.find(KeyPurpose.XTS_AES_128_KEY)
        if n is None or not self.flash_encryption_enabled:
            raise EfuseError("flash encryption is not enabled on this chip (no XTS key)")
        block = self.blocks[n]
        assert block is not None
        return block.data

    def flash_encrypt(self, address: int, data: bytes) -> bytes:
        return _xts(self._flash_key(), address, data, decrypt=False)

    def flash_decrypt(self, address: int, data: bytes) -> bytes:
        return _xts(self._flash_key(), address, data, decrypt=True)

    def hmac_upstream(self, block: int, message: bytes) -> bytes:
        """The HMAC peripheral in upstream mode: HMAC-SHA256 with an HMAC_UP key block."""
        key = self.blocks[block] if 0 <= block < KEY_BLOCKS else None
        if key is None or key.purpose != KeyPurpose.HMAC_UP:
            raise EfuseError(f"BLOCK_KEY{block} holds no HMAC_UP key")
        return hmac_mod.new(key.data, message, hashlib.sha256).digest()

    # -- what READ_REG sees -------------------------------------------------------------
    def words(self, efuse_base: int) -> dict[int, int]:
        """The eFuse read registers for these fields (esptool's targets/esp32s3.py offsets):
        RD_REPEAT_DATA0 holds RD_DIS [6:0]; DATA1 SPI_BOOT_CRYPT_CNT [20:18] and the purposes
        of KEY0 [27:24] and KEY1 [31:28]; DATA2 those of KEY2..5 [15:0]; the key blocks'
        data words from 0x09C, 0x20 apart, read as zeros when read-protected."""
        rd_dis = 0
        purposes = [int(b.purpose) if b is not None else 0 for b in self.blocks]
        for n, b in enumerate(self.blocks):
            if b is not None and b.read_protected:
                rd_dis |= 1 << n
        w = {
            efuse_base + 0x030: rd_dis,
            efuse_base + 0x034: (self.spi_boot_crypt_cnt & 0x7) << 18
            | purposes[0] << 24 | purposes[1] << 28,
            efuse_base + 0x038: purposes[2] | purposes[3] << 4 | purposes[4] << 8
            | purposes[5] << 12,
        }
        for n, b in enumerate(self.blocks):
            if b is None or b.read_protected:
                continue
            for i, (word,) in enumerate(struct.iter_unpack("<I", b.data)):
                w[efuse_base + 0x09C + 0x20 * n + 4 * i] = word
        return w
