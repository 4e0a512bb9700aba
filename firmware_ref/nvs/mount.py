"""Boot-time NVS mounting: find the partition in the table, load it, recover like ESP-IDF's apps.

Joins :mod:`firmware_ref.partitions` and :mod:`firmware_ref.nvs.storage` for the firmware's
main; it knows nothing of the settings layout or of the bench.
"""

from __future__ import annotations

from firmware_ref.hal import Flash
from firmware_ref.nvs.encrypted import EncryptedFlash, NvsKeysError, NvsSecurityKeys
from firmware_ref.nvs.errors import NvsNewVersion, NvsNoFreePages
from firmware_ref.nvs.sec_provider import (
    FlashDecryption,
    HmacPeripheral,
    find_keys_partition,
    keys_from_hmac,
    keys_from_partition,
)
from firmware_ref.nvs.storage import Nvs
from firmware_ref.partitions import PartitionFlash, find_nvs_partition, read_partition_table


def nvs_security_keys(
    flash: Flash,
    engine: FlashDecryption | None = None,
    hmac: HmacPeripheral | None = None,
    hmac_key_id: int | None = None,
) -> NvsSecurityKeys | None:
    """The keys the firmware's main hands to ``nvs_flash_secure_init``, or None for plain NVS.

    An ``nvs_keys`` partition in the table selects the flash-encryption scheme (its keys read
    through ``engine``); otherwise an HMAC eFuse key id (``hmac_key_id``, the build's
    CONFIG_NVS_SEC_HMAC_EFUSE_KEY_ID) selects the HMAC scheme. Raises
    :class:`firmware_ref.nvs.encrypted.NvsKeysError` when the scheme's keys are missing (an
    erased key partition, no flash encryption, no HMAC key): the caller boots unprovisioned.
    """
    part = find_keys_partition(read_partition_table(flash).partitions)
    if part is not None:
        if engine is None:
            raise NvsKeysError(
                "the table has an nvs_keys partition but flash encryption is not enabled: "
                "its keys cannot be read"
            )
        return keys_from_partition(part, engine)
    if hmac_key_id is not None:
        if hmac is None:
            raise NvsKeysError("the HMAC scheme needs the HMAC peripheral")
        return keys_from_hmac(hmac, hmac_key_id)
    return None


def nvs_flash_init(
    flash: Flash,
    label: str = "nvs",
    erase_if_unusable: bool = True,
    keys: NvsSecurityKeys | None = None,
) -> Nvs:
    """Mount the NVS partition ``label`` of ``flash``.

    Like the ESP-IDF application template, a partition with no free page or written by a
    newer format is erased and mounted empty when ``erase_if_unusable`` (the board then boots
    unprovisioned, which is safe); otherwise the typed error is raised. Partition-table
    errors (:class:`firmware_ref.partitions.PartitionError`) are always raised. With ``keys``
    the partition is read and written encrypted (``nvs_flash_secure_init``).
    """
    part: Flash = PartitionFlash(flash, find_nvs_partition(flash, label))
    window = EncryptedFlash(part, keys) if keys is not None else part
    try:
        return Nvs(window)
    except (NvsNoFreePages, NvsNewVersion):
        if not erase_if_unusable:
            raise
    window.erase(0, window.size)
    return Nvs(window)
