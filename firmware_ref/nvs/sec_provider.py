"""Where encrypted NVS gets its XTS keys at boot, as ESP-IDF's ``nvs_sec_provider`` does.

Two schemes (ESP-IDF's CONFIG_NVS_SEC_KEY_PROTECTION_SCHEME):

* **flash encryption** (``CONFIG_NVS_SEC_KEY_PROTECT_USING_FLASH_ENC``): the keys sit in an
  ``nvs_keys`` partition flagged ``encrypted``; the chip's flash-encryption engine decrypts it
  when the firmware reads it (``esp_partition_read`` on an encrypted partition), while a
  raw read of the flash chip (esptool over the ROM port) gets ciphertext;
* **HMAC** (``CONFIG_NVS_SEC_KEY_PROTECT_USING_HMAC``): no key partition; the keys are the
  HMAC peripheral's HMAC-SHA256 of two fixed seeds under an eFuse key block of purpose
  HMAC_UP, which software can never read.

The hardware is reached only through the two small protocols below (the chip model
implements them); nothing here holds a flash-encryption or HMAC key.
"""

from __future__ import annotations

from typing import Protocol

from firmware_ref.nvs.encrypted import (
    KEY_SIZE,
    KEYS_PARTITION_SIZE,
    NvsKeysError,
    NvsSecurityKeys,
    parse_keys_partition,
)
from firmware_ref.partitions import SUBTYPE_DATA_NVS_KEYS, TYPE_DATA, Partition

# nvs_sec_provider.c / the generator's --key_protect_hmac: each seed is 4 bytes repeated 8x
HMAC_EKEY_SEED = b"\x5a\x5a\xbe\xae" * 8
HMAC_TKEY_SEED = b"\xa5\xa5\xde\xce" * 8


class FlashDecryption(Protocol):
    """The flash-encryption engine as the firmware sees it: reads that decrypt
    (``esp_partition_read``) and reads that do not (``esp_partition_read_raw``)."""

    def read_decrypted(self, address: int, length: int) -> bytes: ...

    def read_raw(self, address: int, length: int) -> bytes: ...


class HmacPeripheral(Protocol):
    """The HMAC peripheral in upstream mode: HMAC-SHA256 under eFuse key block ``key_id``."""

    def hmac_upstream(self, key_id: int, message: bytes) -> bytes: ...


def keys_from_partition(part: Partition, engine: FlashDecryption) -> NvsSecurityKeys:
    """``nvs_flash_read_security_cfg``: the keys in the ``nvs_keys`` partition ``part``."""
    if part.type != TYPE_DATA or part.subtype != SUBTYPE_DATA_NVS_KEYS:
        raise NvsKeysError(f"partition {part.label} is not of type data/nvs_keys")
    if not part.encrypted:
        # ESP-IDF refuses a key partition without the flag: its keys would be in the clear
        raise NvsKeysError(
            f"partition {part.label} (nvs_keys) is not flagged encrypted: its keys would be "
            "readable by anyone with a USB cable; add the encrypted flag"
        )
    if part.size < KEYS_PARTITION_SIZE:
        raise NvsKeysError(f"partition {part.label} is smaller than {KEYS_PARTITION_SIZE} bytes")
    # erased flash decrypts to noise: like nvs_flash_read_security_cfg, look at the raw bytes
    raw = engine.read_raw(part.offset, 2 * KEY_SIZE + 4)
    if raw == b"\xff" * len(raw):
        raise NvsKeysError("the nvs_keys partition is erased: no NVS encryption keys")
    return parse_keys_partition(engine.read_decrypted(part.offset, KEYS_PARTITION_SIZE))


def keys_from_hmac(hmac: HmacPeripheral, key_id: int) -> NvsSecurityKeys:
    """``nvs_flash_read_security_cfg_v2`` with the HMAC scheme: derived, never stored."""
    return NvsSecurityKeys(
        hmac.hmac_upstream(key_id, HMAC_EKEY_SEED), hmac.hmac_upstream(key_id, HMAC_TKEY_SEED)
    )


def find_keys_partition(partitions: tuple[Partition, ...]) -> Partition | None:
    for p in partitions:
        if p.type == TYPE_DATA and p.subtype == SUBTYPE_DATA_NVS_KEYS:
            return p
    return None

