"""Wi-Fi in the firmware port: the station, the radio protocol, and the first-boot captive portal.

Everything here is sans-I/O over the injected scheduler; transports (lwIP on a board, loopback
sockets in the emulator) live with the host. Nothing here knows of the bench or provisioning.

The names below load their module on first use (PEP 562), so importing one light submodule
(``firmware_ref.wifi.credentials``, which provision-keys needs) does not pull in the manager
and the captive portal on every start-up.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from firmware_ref.wifi.manager import (
        AP_SSID_PREFIX,
        RESTART_DELAY_US,
        SOFTAP_ADDRESS,
        WifiManager,
        WifiStatus,
        ap_ssid_for,
    )
    from firmware_ref.wifi.radio import AuthMode, JoinOutcome, JoinResult, Radio, ScanResult
    from firmware_ref.wifi.station import (
        BuildTimeWifi,
        CredentialSource,
        FailureReason,
        StationPolicy,
        WifiCredentials,
        WifiState,
        WifiStation,
        select_credentials,
    )

# public name -> the submodule that defines it
_HOME = {
    **dict.fromkeys(("AP_SSID_PREFIX", "RESTART_DELAY_US", "SOFTAP_ADDRESS", "WifiManager",
                     "WifiStatus", "ap_ssid_for"), "manager"),
    **dict.fromkeys(("AuthMode", "JoinOutcome", "JoinResult", "Radio", "ScanResult"), "radio"),
    **dict.fromkeys(("BuildTimeWifi", "CredentialSource", "FailureReason", "StationPolicy",
                     "WifiCredentials", "WifiState", "WifiStation", "select_credentials"),
                    "station"),
}

__all__ = [
    "AP_SSID_PREFIX",
    "RESTART_DELAY_US",
    "SOFTAP_ADDRESS",
    "AuthMode",
    "BuildTimeWifi",
    "CredentialSource",
    "FailureReason",
    "JoinOutcome",
    "JoinResult",
    "Radio",
    "ScanResult",
    "StationPolicy",
    "WifiCredentials",
    "WifiManager",
    "WifiState",
    "WifiStation",
    "WifiStatus",
    "ap_ssid_for",
    "select_credentials",
]


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
