"""The radio environment the Wi-Fi station scans and joins: the protocol and its value types.

A real ESP32-S3 radio, the emulator's simulated access points and unit-test fakes implement
:class:`Radio`; the station never learns which one it got, nor what a delay is measured on.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable


class AuthMode(enum.Enum):
    """An access point's security, as a scan reports it (``wifi_auth_mode_t``)."""

    OPEN = "open"
    WPA2_PSK = "wpa2-psk"
    WPA2_WPA3_PSK = "wpa2/wpa3-psk"  # transition mode: a WPA2 station joins with its PSK


# The station's threshold (``wifi_sta_config_t.threshold.authmode`` = WPA2_PSK): it never
# joins an open network, so a robot cannot be steered onto a rogue open hotspot.
JOINABLE_AUTH = frozenset({AuthMode.WPA2_PSK, AuthMode.WPA2_WPA3_PSK})


@dataclass(frozen=True)
class ScanResult:
    """One access point heard during a scan."""

    ssid: str
    rssi_dbm: int
    auth: AuthMode
    channel: int = 1


class JoinOutcome(enum.Enum):
    """How one join attempt ended (the ESP-IDF disconnect reasons they stand for)."""

    CONNECTED = "connected"
    NO_AP_FOUND = "no_ap_found"  # WIFI_REASON_NO_AP_FOUND: nothing answered on any channel
    AUTH_FAILED = "auth_failed"  # WIFI_REASON_4WAY_HANDSHAKE_TIMEOUT / AUTH_FAIL: wrong key
    ASSOC_FAILED = "assoc_failed"  # WIFI_REASON_ASSOC_FAIL: AP full or refused us


@dataclass(frozen=True)
class JoinResult:
    """What a join will report, and how long after the call the radio reports it."""

    outcome: JoinOutcome
    after_us: int
    rssi_dbm: int | None = None  # the joined AP's signal (CONNECTED only)


@runtime_checkable
class Radio(Protocol):
    """The station-side radio (``esp_wifi_scan_start`` / ``esp_wifi_connect``)."""

    def scan(self) -> list[ScanResult]:
        """Every access point in range right now, strongest first."""
        ...

    def join(self, ssid: str, passphrase: str) -> JoinResult:
        """Start joining ``ssid``; the outcome is known ``after_us`` microseconds later."""
        ...

    def link_rssi(self, ssid: str) -> int | None:
        """The joined AP's signal now, or None once its beacons are gone (link lost)."""
        ...
