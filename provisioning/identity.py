"""The robot's MAC address and the DTLS PSK identity derived from it (``robot-<12 hex>``).

Pure parsing and formatting; knows nothing of esptool, NVS or files.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from provisioning.errors import ValidationError

ROBOT_IDENTITY_PREFIX = "robot-"

_MAC_RE = re.compile(r"^[0-9A-Fa-f]{2}([:-]?)[0-9A-Fa-f]{2}(?:\1[0-9A-Fa-f]{2}){4}$")


@dataclass(frozen=True)
class MacAddress:
    """A 6-byte unicast MAC as burnt into the ESP32-S3's eFuse."""

    octets: bytes

    def __post_init__(self) -> None:
        if len(self.octets) != 6:
            raise ValidationError(f"a MAC address has 6 bytes, got {len(self.octets)}")

    @classmethod
    def parse(cls, text: str) -> MacAddress:
        """Accept ``AA:BB:CC:DD:EE:FF``, ``aa-bb-..`` or ``AABBCCDDEEFF``."""
        cleaned = text.strip()
        if not _MAC_RE.match(cleaned):
            raise ValidationError(
                f"MAC address {cleaned!r} is not 6 hex bytes: give it as AA:BB:CC:DD:EE:FF"
            )
        raw = bytes.fromhex(cleaned.replace(":", "").replace("-", ""))
        if raw[0] & 0x01:
            raise ValidationError(
                f"MAC address {cleaned} is a multicast address, not a board's: "
                "check the value (the first byte must be even)"
            )
        if raw == b"\x00" * 6:
            raise ValidationError("MAC address 00:00:00:00:00:00 is not a board's: check the value")
        return cls(raw)

    def __str__(self) -> str:
        return ":".join(f"{b:02X}" for b in self.octets)

    @property
    def hex12(self) -> str:
        return self.octets.hex().upper()


def robot_identity(mac: MacAddress) -> str:
    """The PSK identity PROV-PSK prescribes: ``robot-`` + the MAC as 12 upper-case hex digits."""
    return f"{ROBOT_IDENTITY_PREFIX}{mac.hex12}"


def mac_from_identity(identity: str) -> MacAddress:
    """The MAC a ``robot-XXXXXXXXXXXX`` identity was derived from."""
    if not identity.startswith(ROBOT_IDENTITY_PREFIX) or len(identity) != 18:
        raise ValidationError(
            f"{identity!r} is not a robot identity: expected robot-<12 upper-case hex digits>"
        )
    digits = identity[len(ROBOT_IDENTITY_PREFIX) :]
    if digits != digits.upper():
        raise ValidationError(f"{identity!r} must use upper-case hex digits")
    return MacAddress.parse(digits)
