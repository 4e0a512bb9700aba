"""Encrypted NVS as ESP-IDF's nvs_flash reads it: XTS-AES-256 over each 32-byte entry.

ESP-IDF encrypts only the entries; a page's 32-byte header and its entry-state bitmap stay in
the clear, so NVS can find pages and free entries without the keys. Each entry is one XTS
data unit of 32 bytes: the key is the 64 bytes XTS-AES-256 takes (``eky`` for the data, then
``tky`` for the tweak), the tweak is the entry's byte offset in the partition as a 16-byte
little-endian number. The keys come from an ``nvs_keys`` partition: ``eky`` (32 bytes),
``tky`` (32 bytes), then the CRC-32 (little endian, zlib's, seeded 0xFFFFFFFF as the rest of
NVS) of those 64 bytes; the rest of its 4096 bytes is erased.

Pure bytes in, bytes out, the cipher from the ``cryptography`` package. Only written (or
erased) entries are decrypted: an empty entry is 0xFF on flash and stays so, as NVS never
reads it. Where the keys come from at boot (the nvs_keys partition or the HMAC peripheral) is
:mod:`firmware_ref.nvs.sec_provider`; :class:`EncryptedFlash` is what the store mounts.
"""

from __future__ import annotations

import functools
import struct
import zlib
from dataclasses import dataclass, field

from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

from firmware_ref.hal import Flash, FlashError
from firmware_ref.nvs.format import (
    BITMAP_OFFSET,
    BITMAP_SIZE,
    ENTRY_COUNT,
    ENTRY_SIZE,
    FIRST_ENTRY_OFFSET,
    PAGE_SIZE,
    bitmap_states,
)

KEY_SIZE = 32
KEYS_PARTITION_SIZE = 4096
_EMPTY = 0b11


class NvsKeysError(ValueError):
    """The nvs_keys partition is erased, damaged or not one."""


@dataclass(frozen=True)
class NvsSecurityKeys:
    """The XTS-AES key pair: ``eky`` encrypts the data, ``tky`` the tweak."""

    eky: bytes = field(repr=False)
    tky: bytes = field(repr=False)

    def __post_init__(self) -> None:
        if len(self.eky) != KEY_SIZE or len(self.tky) != KEY_SIZE:
            raise NvsKeysError("NVS encryption keys are 32 bytes each")

    @property
    def xts_key(self) -> bytes:
        return self.eky + self.tky

    def keys_partition(self) -> bytes:
        """The nvs_keys partition that holds these keys (4096 bytes)."""
        body = self.xts_key
        crc = zlib.crc32(body, 0xFFFFFFFF) & 0xFFFFFFFF
        data = body + struct.pack("<I", crc)
        return data + b"\xff" * (KEYS_PARTITION_SIZE - len(data))


def parse_keys_partition(data: bytes) -> NvsSecurityKeys:
    """The keys in an nvs_keys partition, refusing an erased one or a bad CRC."""
    if len(data) < 2 * KEY_SIZE + 4:
        raise NvsKeysError("the nvs_keys partition is too short")
    body = data[: 2 * KEY_SIZE]
    if body == b"\xff" * len(body):
        raise NvsKeysError("the nvs_keys partition is erased: no NVS encryption keys")
    (crc,) = struct.unpack_from("<I", data, 2 * KEY_SIZE)
    if crc != zlib.crc32(body, 0xFFFFFFFF) & 0xFFFFFFFF:
        raise NvsKeysError("the nvs_keys partition fails its CRC: keys damaged")
    return NvsSecurityKeys(body[:KEY_SIZE], body[KEY_SIZE:])


def _tweak(address: int) -> bytes:
    return address.to_bytes(16, "little")


# Mounting reads every entry of every page; the same units come back at each mount (and at
# each of the power-loss tests' cut points), so recent results are kept in this process.
@functools.lru_cache(maxsize=4096)
def _crypt_entry(keys: NvsSecurityKeys, address: int, data: bytes, encrypt: bool) -> bytes:
    cipher = Cipher(algorithms.AES(keys.xts_key), modes.XTS(_tweak(address)))
    op = cipher.encryptor() if encrypt else cipher.decryptor()
    return op.update(data) + op.finalize()


def _transform(image: bytes, keys: NvsSecurityKeys, encrypt: bool) -> bytes:
    if len(image) % PAGE_SIZE:
        raise ValueError("an NVS partition is a whole number of 4096-byte pages")
    out = bytearray(image)
    for page in range(0, len(image), PAGE_SIZE):
        bitmap = image[page + BITMAP_OFFSET : page + BITMAP_OFFSET + BITMAP_SIZE]
        for index, state in enumerate(bitmap_states(bitmap)[:ENTRY_COUNT]):
            if state == _EMPTY:
                continue
            at = page + FIRST_ENTRY_OFFSET + index * ENTRY_SIZE
            out[at : at + ENTRY_SIZE] = _crypt_entry(
                keys, at, image[at : at + ENTRY_SIZE], encrypt
            )
    return bytes(out)


def decrypt_partition(image: bytes, keys: NvsSecurityKeys) -> bytes:
    """The plaintext NVS partition of an encrypted one (headers and bitmaps as they are)."""
    return _transform(image, keys, encrypt=False)


def encrypt_partition(image: bytes, keys: NvsSecurityKeys) -> bytes:
    """The inverse, as nvs_flash writes entries (used by tests and the emulator)."""
    return _transform(image, keys, encrypt=True)


_ERASED_ENTRY = b"\xff" * ENTRY_SIZE


class EncryptedFlash:
    """A :class:`~firmware_ref.hal.Flash` window onto an encrypted NVS partition.

    Offsets are relative to the partition (the tweak is the offset). In a page, bytes 0..63
    (header and bitmap) pass through raw; entry bytes are read and written as whole 32-byte
    XTS units, as nvs_flash does. An erased (all 0xFF) entry reads back erased: NVS tells a
    free entry by that, and a real ciphertext of all 0xFF has odds of 2**-256. A write cut by
    a power loss leaves a partial ciphertext, which decrypts to noise and fails the entry's
    CRC, exactly as a partial plaintext entry would.
    """

    def __init__(self, flash: Flash, keys: NvsSecurityKeys) -> None:
        self._flash = flash
        self._keys = keys
        self.SECTOR_SIZE = flash.SECTOR_SIZE

    @property
    def size(self) -> int:
        return self._flash.size

    def erase(self, offset: int, length: int) -> None:
        self._flash.erase(offset, length)

    def read(self, offset: int, length: int) -> bytes:
        out = bytearray()
        at, stop = offset, offset + length
        while at < stop:
            in_page = at % PAGE_SIZE
            if in_page < FIRST_ENTRY_OFFSET:
                n = min(stop, at - in_page + FIRST_ENTRY_OFFSET) - at
                out += self._flash.read(at, n)
                at += n
                continue
            unit = at - (in_page - FIRST_ENTRY_OFFSET) % ENTRY_SIZE
            raw = self._flash.read(unit, ENTRY_SIZE)
            plain = raw if raw == _ERASED_ENTRY else _crypt_entry(self._keys, unit, raw, False)
            n = min(stop, unit + ENTRY_SIZE) - at
            out += plain[at - unit : at - unit + n]
            at += n
        return bytes(out)

    def write(self, offset: int, data: bytes) -> None:
        in_page = offset % PAGE_SIZE
        if in_page < FIRST_ENTRY_OFFSET:
            if in_page + len(data) > FIRST_ENTRY_OFFSET:
                raise FlashError("an encrypted NVS write spans the header and the entries")
            self._flash.write(offset, data)
            return
        if (in_page - FIRST_ENTRY_OFFSET) % ENTRY_SIZE or len(data) % ENTRY_SIZE:
            raise FlashError("encrypted NVS entries are written as whole 32-byte units")
        cipher = b"".join(
            _crypt_entry(self._keys, offset + i, data[i : i + ENTRY_SIZE], True)
            for i in range(0, len(data), ENTRY_SIZE)
        )
        self._flash.write(offset, cipher)
