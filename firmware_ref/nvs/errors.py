"""Typed NVS failures, one class per ESP-IDF ``ESP_ERR_NVS_*`` code the port can return.

Messages say what was wrong and what to do; they never carry a stored value (a value may
be a PSK or a Wi-Fi password). This module must not know about the CLI or the bench.
"""

from __future__ import annotations


class NvsError(Exception):
    """Base of every NVS failure (flash failures stay :class:`firmware_ref.hal.FlashError`)."""


class NvsNotFound(NvsError, KeyError):
    """ESP_ERR_NVS_NOT_FOUND: the namespace or key does not exist."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "not found"


class NvsTypeMismatch(NvsError):
    """ESP_ERR_NVS_TYPE_MISMATCH: the key holds a value of another type."""


class NvsNoSpace(NvsError):
    """ESP_ERR_NVS_NOT_ENOUGH_SPACE: no room left, even after reclaiming erased entries."""


class NvsNoFreePages(NvsError):
    """ESP_ERR_NVS_NO_FREE_PAGES: the partition has no free page; it must be erased."""


class NvsNewVersion(NvsError):
    """ESP_ERR_NVS_NEW_VERSION_FOUND: a page uses a newer format than this port reads."""


class NvsCorrupt(NvsError):
    """The bytes are not an NVS partition this port can use (wrong size, unusable layout)."""


class NvsKeyTooLong(NvsError):
    """ESP_ERR_NVS_KEY_TOO_LONG: keys and namespace names are at most 15 bytes."""


class NvsValueTooLong(NvsError):
    """ESP_ERR_NVS_VALUE_TOO_LONG: a string over 4000 bytes or a blob over the partition."""


class NvsInvalidName(NvsError):
    """ESP_ERR_NVS_INVALID_NAME: an empty name or one with a NUL byte."""


class NvsInvalidValue(NvsError):
    """A value that the requested type cannot hold (out of range, not text, not bytes)."""


class NvsInvalidState(NvsError):
    """ESP_ERR_NVS_INVALID_STATE: an earlier flash failure left the store unusable; reload."""
