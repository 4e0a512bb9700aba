"""Wi-Fi in the firmware port: the station, the radio protocol, and the first-boot captive portal.

Everything here is sans-I/O over the injected scheduler; transports (lwIP on a board, loopback
sockets in the emulator) live with the host. Nothing here knows of the bench or provisioning.
"""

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
