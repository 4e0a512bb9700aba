"""The ESP32-S3 eFuses as bits that only go from 0 to 1, the eFuse controller that burns
them, and the two hardware blocks that use key blocks without ever showing a key: the
flash-encryption XTS engine and the HMAC peripheral.

What is modelled (ESP32-S3 TRM "eFuse Controller"; the register map and field positions of
esptool's ``espefuse`` for the ESP32-S3, which talks to it over the ROM port):

* BLOCK0's six words (WR_DIS, RD_REPEAT_DATA0..4) with the fields the security features
  use: RD_DIS, SPI_BOOT_CRYPT_CNT, KEY_PURPOSE_0..5 and their write-disable bits in WR_DIS
  (other BLOCK0 bits are stored as burned, without per-field write protection);
* BLOCK3..BLOCK10 (user data, BLOCK_KEY0..5, SYS_DATA2): 256 data bits and the 96 bits of
  their Reed-Solomon RS(44,32) code, checked at every reload (RD_RS_ERR0/1);
  BLOCK1/BLOCK2 (MAC, chip revision) are the factory's and write-protected here
  (:class:`rig.rom.chip.EfuseBlock` answers their words);
* the programming sequence: EFUSE_PGM_DATA0..7 and EFUSE_PGM_CHECK_VALUE0..2, then
  EFUSE_CONF = 0x5A5A and EFUSE_CMD = PGM_CMD | block << 2 burns those bits into the block
  (ORed in: a burned bit never clears; a write-protected block or field takes nothing);
  EFUSE_CONF = 0x5AA5 and EFUSE_CMD = READ_CMD reloads the read registers, which show the
  burned bits only from then on (and from every chip reset), as on the chip;
* a read-protected key block (RD_DIS) reads as zeros through the registers; only the XTS
  engine (purpose XTS_AES_128_KEY) and the HMAC peripheral (HMAC_UP) use its bits.

The flash-encryption transform is the chip's: AES-XTS over 128-byte units tweaked by the
unit's flash address, bytes reversed in and out (Espressif's hardware addressing scheme, as
``espsecure encrypt-flash-data --aes-xts`` does it; tests check that they agree). The cipher
is the ``cryptography`` package's, the RS code ``reedsolo``'s (what espefuse encodes with).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import reedsolo
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

KEY_BLOCKS = 6
KEY_BYTES = 32
XTS_UNIT = 0x80
ALIGN = 16

# Block numbers as the controller counts them (EFUSE_CMD's BLK_NUM): BLOCK_KEYn is 4 + n
FIRST_KEY_BLOCK = 4
FIRST_RS_BLOCK = 3  # BLOCK3 (user data) .. BLOCK10 (SYS_DATA2) are burned here
LAST_BLOCK = 10
FACTORY_BLOCKS = (1, 2)
BLOCK0_WORDS = 6
RS_CHECK_BYTES = 12

# Register offsets from the eFuse controller's base (esptool's esp32s3 mem_definition.py)
PGM_DATA0 = 0x000
PGM_CHECK_VALUE0 = 0x020
RD_WR_DIS = 0x02C  # BLOCK0's first read word; the other blocks' read words follow
RD_BLOCK_BASE = {0: 0x02C, 1: 0x044, 2: 0x05C, 3: 0x07C, 4: 0x09C, 5: 0x0BC, 6: 0x0DC,
                 7: 0x0FC, 8: 0x11C, 9: 0x13C, 10: 0x15C}
RD_REPEAT_ERR = (0x17C, 0x180, 0x184, 0x188, 0x190)
RD_RS_ERR0 = 0x1C0
RD_RS_ERR1 = 0x1C4
CLK = 0x1C8
CONF = 0x1CC
STATUS = 0x1D0
CMD = 0x1D4
DAC_CONF = 0x1E8
RD_TIM_CONF = 0x1EC
WR_TIM_CONF1 = 0x1F4
WR_TIM_CONF2 = 0x1F8
DATE = 0x1FC
WRITE_OP_CODE = 0x5A5A
READ_OP_CODE = 0x5AA5
READ_CMD = 0x1
PGM_CMD = 0x2
DATE_VALUE = 0x02101150
CONTROL_REGISTERS = (CLK, CONF, CMD, DAC_CONF, RD_TIM_CONF, WR_TIM_CONF1, WR_TIM_CONF2)

# WR_DIS bits (espefuse's efuse_defs/esp32s3.yaml): fields of BLOCK0 and whole blocks
WR_DIS_RD_DIS = 0
WR_DIS_SPI_BOOT_CRYPT_CNT = 4
WR_DIS_KEY_PURPOSE0 = 8  # + n for KEY_PURPOSE_n
WR_DIS_BLOCK_BASE = 19  # + block number for BLOCK1..BLOCK10

# RD_RS_ERR nibbles: (register, shift) per block; errors in [shift, shift+3), fail at +3
_RS_ERR_NIBBLE = {1: (0, 0), 2: (0, 4), 3: (0, 8), 4: (0, 12), 5: (0, 16), 6: (0, 20),
                  7: (0, 24), 8: (0, 28), 9: (1, 0), 10: (1, 4)}


def _bits(word: int, shift: int, width: int) -> int:
    return (word >> shift) & ((1 << width) - 1)


# Field -> (BLOCK0 word, shift, width)
_RD_DIS = (1, 0, 7)
_SPI_BOOT_CRYPT_CNT = (2, 18, 3)


def _purpose_field(n: int) -> tuple[int, int, int]:
    return (2, 24 + 4 * n, 4) if n < 2 else (3, 4 * (n - 2), 4)


def _field_mask(spec: tuple[int, int, int]) -> tuple[int, int]:
    word, shift, width = spec
    return word, ((1 << width) - 1) << shift


def _protected_fields(wr_dis: int) -> list[tuple[int, int]]:
    """The (word, mask) of each BLOCK0 field whose write-disable bit is burned."""
    out = []
    if wr_dis >> WR_DIS_RD_DIS & 1:
        out.append(_field_mask(_RD_DIS))
    if wr_dis >> WR_DIS_SPI_BOOT_CRYPT_CNT & 1:
        out.append(_field_mask(_SPI_BOOT_CRYPT_CNT))
    for n in range(KEY_BLOCKS):
        if wr_dis >> (WR_DIS_KEY_PURPOSE0 + n) & 1:
            out.append(_field_mask(_purpose_field(n)))
    return out


_RS = reedsolo.RSCodec(RS_CHECK_BYTES)  # built once: its tables cost more than a block


def rs_check(data: bytes) -> bytes:
    """The 12 RS check bytes of a 32-byte block, as espefuse writes them to PGM_CHECK_VALUE."""
    return bytes(_RS.encode(data)[len(data):])


class KeyPurpose(IntEnum):
    """EFUSE_KEY_PURPOSE_n values (ESP32-S3 TRM, eFuse controller)."""

    USER = 0
    XTS_AES_256_KEY_1 = 2
    XTS_AES_256_KEY_2 = 3
    XTS_AES_128_KEY = 4
    HMAC_DOWN_ALL = 5
    HMAC_DOWN_JTAG = 6
    HMAC_DOWN_DIGITAL_SIGNATURE = 7
    HMAC_UP = 8
    SECURE_BOOT_DIGEST0 = 9
    SECURE_BOOT_DIGEST1 = 10
    SECURE_BOOT_DIGEST2 = 11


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


@dataclass
class _Burned:
    """The fuse bits themselves (what survives power cycles)."""

    block0: list[int] = field(default_factory=lambda: [0] * BLOCK0_WORDS)
    # BLOCK3..BLOCK10: 32 data bytes + 12 RS check bytes each
    data: dict[int, bytes] = field(default_factory=dict, repr=False)
    check: dict[int, bytes] = field(default_factory=dict, repr=False)

    def block_data(self, block: int) -> bytes:
        return self.data.get(block, bytes(KEY_BYTES))

    def block_check(self, block: int) -> bytes:
        return self.check.get(block, bytes(RS_CHECK_BYTES))


def _decode(data: bytes, check: bytes) -> tuple[bytes, int, bool]:
    """What the controller's RS decoder reads from a block: (data, errors corrected, fail)."""
    if rs_check(data) == check:
        return data, 0, False
    try:
        fixed, _full, errata = _RS.decode(data + check)
    except reedsolo.ReedSolomonError:
        return data, 7, True
    return bytes(fixed), min(len(errata), 7), False


class Efuses:
    """The eFuses of one chip, optionally kept in a file."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self._burned = _Burned()
        # BLOCK1/BLOCK2 are written and write-protected at the factory
        for b in FACTORY_BLOCKS:
            self._burned.block0[0] |= 1 << (WR_DIS_BLOCK_BASE + b)
        if path is not None and path.exists():
            self._load(path)
        self._read: dict[int, int] = {}
        self.reload()

    # -- persistence ---------------------------------------------------------------------
    def _load(self, path: Path) -> None:
        try:
            doc = json.loads(path.read_text())
            if doc.get("format") == 2:
                words = [int(w) & 0xFFFFFFFF for w in doc["block0"]]
                if len(words) != BLOCK0_WORDS:
                    raise ValueError("block0")
                self._burned.block0 = words
                for name, raw in doc["blocks"].items():
                    n = int(name)
                    data, check = bytes.fromhex(raw["data"]), bytes.fromhex(raw["check"])
                    if not FIRST_RS_BLOCK <= n <= LAST_BLOCK or len(data) != KEY_BYTES or len(
                        check
                    ) != RS_CHECK_BYTES:
                        raise ValueError("block")
                    self._burned.data[n], self._burned.check[n] = data, check
                return
            # the first format: whole key blocks (as the bootloader burns them)
            for n, raw in enumerate(doc["blocks"][:KEY_BLOCKS]):
                if raw is not None:
                    self._write_key(n, bytes.fromhex(raw["data"]), KeyPurpose(raw["purpose"]),
                                    bool(raw["read_protected"]))
            self._burned.block0[2] |= (int(doc["spi_boot_crypt_cnt"]) & 0x7) << 18
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise EfuseError(
                f"{path} is not this emulator's eFuse file ({type(exc).__name__}): move it "
                "away to start with blank eFuses"
            ) from None

    def save(self) -> None:
        if self.path is None:
            return
        doc = {
            "format": 2,
            "block0": self._burned.block0,
            "blocks": {
                str(n): {"data": self._burned.block_data(n).hex(),
                         "check": self._burned.block_check(n).hex()}
                for n in sorted(set(self._burned.data) | set(self._burned.check))
            },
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
    def _field(self, spec: tuple[int, int, int]) -> int:
        word, shift, width = spec
        return _bits(self._burned.block0[word], shift, width)

    def _write_protected(self, block: int) -> bool:
        return bool(self._burned.block0[0] >> (WR_DIS_BLOCK_BASE + block) & 1)

    def program(self, block: int, words: Sequence[int]) -> None:
        """EFUSE_CMD = PGM_CMD | block << 2 with ``words`` in PGM_DATA0..7, CHECK_VALUE0..2:
        the bits set there are burned into ``block`` (never cleared; a write-protected
        block or BLOCK0 field takes nothing). The read registers change at :meth:`reload`."""
        words = [int(w) & 0xFFFFFFFF for w in words] + [0] * (11 - len(words))
        if block == 0:
            new = list(words[:BLOCK0_WORDS])
            for word, mask in _protected_fields(self._burned.block0[0]):
                new[word] &= ~mask
            self._burned.block0 = [old | w for old, w in zip(self._burned.block0, new,
                                                             strict=True)]
        elif FIRST_RS_BLOCK <= block <= LAST_BLOCK and not self._write_protected(block):
            data = struct.pack("<8I", *words[:8])
            check = struct.pack("<3I", *words[8:11])
            self._burned.data[block] = bytes(
                a | b for a, b in zip(self._burned.block_data(block), data, strict=True))
            self._burned.check[block] = bytes(
                a | b for a, b in zip(self._burned.block_check(block), check, strict=True))
        else:
            return  # a factory block, or no such block: the controller burns nothing
        self.save()

    def reload(self) -> None:
        """EFUSE_CMD = READ_CMD (and every reset): the read registers take the burned bits."""
        base = self._burned.block0
        rd_dis = self._field(_RD_DIS)
        regs: dict[int, int] = {RD_BLOCK_BASE[0] + 4 * i: w for i, w in enumerate(base)}
        errors = [0, 0]
        for block in range(FIRST_RS_BLOCK, LAST_BLOCK + 1):
            data, count, fail = _decode(self._burned.block_data(block),
                                        self._burned.block_check(block))
            reg, shift = _RS_ERR_NIBBLE[block]
            errors[reg] |= (count | (8 if fail else 0)) << shift
            hidden = block >= FIRST_KEY_BLOCK and rd_dis >> (block - FIRST_KEY_BLOCK) & 1
            if hidden or data == bytes(KEY_BYTES):
                continue  # read-protected blocks read as zeros
            for i, (word,) in enumerate(struct.iter_unpack("<I", data)):
                regs[RD_BLOCK_BASE[block] + 4 * i] = word
        regs[RD_RS_ERR0], regs[RD_RS_ERR1] = errors
        self._read = regs

    def read_words(self) -> dict[int, int]:
        """The read registers (offsets from the controller's base) as last reloaded."""
        return self._read

    # -- what on-chip software (the bootloader, esp_efuse_write_key) does ----------------
    def key_block(self, n: int) -> KeyBlock | None:
        """Key block ``n`` as burned, or None while it is unused (ESP-IDF's
        esp_efuse_key_block_unused: purpose USER, no bit set, no protection burned)."""
        if not 0 <= n < KEY_BLOCKS:
            raise EfuseError(f"BLOCK_KEY{n} does not exist (0..{KEY_BLOCKS - 1})")
        block = FIRST_KEY_BLOCK + n
        data, _count, _fail = _decode(self._burned.block_data(block),
                                      self._burned.block_check(block))
        purpose = self._field(_purpose_field(n))
        read_protected = bool(self._field(_RD_DIS) >> n & 1)
        wr_dis = self._burned.block0[0]
        protected = bool(wr_dis >> (WR_DIS_BLOCK_BASE + block) & 1
                         or wr_dis >> (WR_DIS_KEY_PURPOSE0 + n) & 1)
        if purpose == KeyPurpose.USER and data == bytes(KEY_BYTES) and not (
            read_protected or protected
        ):
            return None
        try:
            kind = KeyPurpose(purpose)
        except ValueError:
            kind = KeyPurpose.USER
        return KeyBlock(data, kind, read_protected)

    @property
    def blocks(self) -> list[KeyBlock | None]:
        return [self.key_block(n) for n in range(KEY_BLOCKS)]

    def _write_key(self, n: int, data: bytes, purpose: KeyPurpose, read_protect: bool) -> None:
        block = FIRST_KEY_BLOCK + n
        self.program(block, [*struct.unpack("<8I", data), *struct.unpack("<3I", rs_check(data))])
        b0 = [0] * BLOCK0_WORDS
        word, shift, _width = _purpose_field(n)
        b0[word] |= int(purpose) << shift
        self.program(0, b0)
        # protection last, as espefuse and esp_efuse_write_key burn it
        b0 = [0] * BLOCK0_WORDS
        b0[0] = 1 << (WR_DIS_BLOCK_BASE + block) | 1 << (WR_DIS_KEY_PURPOSE0 + n)
        if read_protect:
            b0[1] = 1 << n
        self.program(0, b0)

    def burn_key(
        self, block: int, data: bytes, purpose: KeyPurpose, read_protect: bool = True
    ) -> None:
        """esp_efuse_write_key: burn an unused key block, its purpose and protection."""
        if not 0 <= block < KEY_BLOCKS:
            raise EfuseError(f"BLOCK_KEY{block} does not exist (0..{KEY_BLOCKS - 1})")
        if len(data) != KEY_BYTES:
            raise EfuseError(f"an eFuse key block holds {KEY_BYTES} bytes, not {len(data)}")
        if self.key_block(block) is not None:
            raise EfuseError(f"BLOCK_KEY{block} is already burned: eFuse bits cannot be reset")
        self._write_key(block, data, purpose, read_protect)
        self.reload()

    def free_block(self) -> int:
        for n in range(KEY_BLOCKS):
            if self.key_block(n) is None:
                return n
        raise EfuseError("every eFuse key block is used")

    def find(self, purpose: KeyPurpose) -> int | None:
        for n in range(KEY_BLOCKS):
            if self._field(_purpose_field(n)) == purpose:
                return n
        return None

    @property
    def spi_boot_crypt_cnt(self) -> int:
        return self._field(_SPI_BOOT_CRYPT_CNT)

    @spi_boot_crypt_cnt.setter
    def spi_boot_crypt_cnt(self, value: int) -> None:
        if value & 0x7 & self.spi_boot_crypt_cnt != self.spi_boot_crypt_cnt:
            raise EfuseError("SPI_BOOT_CRYPT_CNT bits can only be burned, never cleared")
        b0 = [0] * BLOCK0_WORDS
        b0[2] = (value & 0x7) << 18
        self.program(0, b0)
        self.reload()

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
        self.spi_boot_crypt_cnt = self.spi_boot_crypt_cnt | 0b001

    # -- hardware users of the keys (never return a key) ---------------------------------
    def _key_of(self, n: int) -> bytes:
        block = FIRST_KEY_BLOCK + n
        data, _count, fail = _decode(self._burned.block_data(block),
                                     self._burned.block_check(block))
        if fail:
            raise EfuseError(f"BLOCK_KEY{n} fails its RS check: the key is damaged")
        return data

    def _flash_key(self) -> bytes:
        n = self.find(KeyPurpose.XTS_AES_128_KEY)
        if n is None or not self.flash_encryption_enabled:
            raise EfuseError("flash encryption is not enabled on this chip (no XTS key)")
        return self._key_of(n)

    def flash_encrypt(self, address: int, data: bytes) -> bytes:
        return _xts(self._flash_key(), address, data, decrypt=False)

    def flash_decrypt(self, address: int, data: bytes) -> bytes:
        return _xts(self._flash_key(), address, data, decrypt=True)

    def hmac_upstream(self, block: int, message: bytes) -> bytes:
        """The HMAC peripheral in upstream mode: HMAC-SHA256 with an HMAC_UP key block."""
        if not 0 <= block < KEY_BLOCKS or self._field(_purpose_field(block)) != KeyPurpose.HMAC_UP:
            raise EfuseError(f"BLOCK_KEY{block} holds no HMAC_UP key")
        return hmac_mod.new(self._key_of(block), message, hashlib.sha256).digest()

    # -- what READ_REG sees -------------------------------------------------------------
    def words(self, efuse_base: int) -> dict[int, int]:
        """The read registers at their bus addresses (esptool's targets/esp32s3.py and
        espefuse's offsets): BLOCK0 from 0x02C (RD_DIS in RD_REPEAT_DATA0 [6:0],
        SPI_BOOT_CRYPT_CNT in DATA1 [20:18], KEY_PURPOSE_0/1 in DATA1 [31:24], 2..5 in
        DATA2 [15:0]), the key blocks' data from 0x09C, 0x20 apart (zeros when
        read-protected), RD_RS_ERR0/1."""
        return {efuse_base + off: w for off, w in self._read.items()}
