"""Boot-time NVS mounting: find the partition in the table, load it, recover like ESP-IDF's apps.

Joins :mod:`firmware_ref.partitions` and :mod:`firmware_ref.nvs.storage` for the firmware's
main; it knows nothing of the settings layout or of the bench.
"""

from __future__ import annotations

from firmware_ref.hal import Flash
from firmware_ref.nvs.encrypted import EncryptedFlash, NvsSecurityKeys
from firmware_ref.nvs.errors import NvsNewVersion, NvsNoFreePages
from firmware_ref.nvs.storage import Nvs
from firmware_ref.partitions import PartitionFlash, find_nvs_partition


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
