"""The ESP-IDF NVS port: the on-flash format, the store with its power-loss recovery, images.

The firmware's persisted settings live here (see :mod:`firmware_ref.nvs.settings_store`);
nothing in this package knows about the bench, the CLI or the provisioning tool.
"""

from firmware_ref.nvs.errors import (
    NvsCorrupt,
    NvsError,
    NvsInvalidName,
    NvsInvalidState,
    NvsInvalidValue,
    NvsKeyTooLong,
    NvsNewVersion,
    NvsNoFreePages,
    NvsNoSpace,
    NvsNotFound,
    NvsTypeMismatch,
    NvsValueTooLong,
)
from firmware_ref.nvs.format import ItemType
from firmware_ref.nvs.storage import Nvs, NvsEntryInfo, NvsStats, NvsValue

__all__ = [
    "ItemType",
    "Nvs",
    "NvsCorrupt",
    "NvsEntryInfo",
    "NvsError",
    "NvsInvalidName",
    "NvsInvalidState",
    "NvsInvalidValue",
    "NvsKeyTooLong",
    "NvsNewVersion",
    "NvsNoFreePages",
    "NvsNoSpace",
    "NvsNotFound",
    "NvsStats",
    "NvsTypeMismatch",
    "NvsValue",
    "NvsValueTooLong",
]
