"""The one rule for Wi-Fi credentials: an SSID of 1-32 bytes and a WPA2 passphrase of 8-63
printable ASCII characters or a raw PSK of 64 hex digits.

The captive portal, provision-keys and the NVS reader all ask this module, each wording the
problem for its own user; it knows nothing of forms, flags or flash.
"""

from __future__ import annotations

import enum
import string

SSID_MAX_BYTES = 32
PASSPHRASE_MIN_CHARS = 8
PASSPHRASE_MAX_CHARS = 63
PSK_HEX_DIGITS = 64


class WifiProblem(enum.Enum):
    SSID_EMPTY = "ssid_empty"
    SSID_TOO_LONG = "ssid_too_long"
    SSID_CONTROL_CHAR = "ssid_control_char"  # NVS keeps it as a C string; none can be typed
    PSK_NOT_HEX = "psk_not_hex"  # 64 characters but not 64 hex digits
    PASSPHRASE_NOT_ASCII = "passphrase_not_ascii"
    PASSPHRASE_TOO_SHORT = "passphrase_too_short"
    PASSPHRASE_TOO_LONG = "passphrase_too_long"


def ssid_problem(ssid: str) -> WifiProblem | None:
    raw = ssid.encode("utf-8", "surrogatepass")
    if not raw:
        return WifiProblem.SSID_EMPTY
    if len(raw) > SSID_MAX_BYTES:
        return WifiProblem.SSID_TOO_LONG
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in ssid):
        return WifiProblem.SSID_CONTROL_CHAR
    return None


def passphrase_problem(passphrase: str) -> WifiProblem | None:
    n = len(passphrase)
    if n == PSK_HEX_DIGITS:
        return None if all(c in string.hexdigits for c in passphrase) else WifiProblem.PSK_NOT_HEX
    if not all(" " <= c <= "~" for c in passphrase):
        return WifiProblem.PASSPHRASE_NOT_ASCII
    if n < PASSPHRASE_MIN_CHARS:
        return WifiProblem.PASSPHRASE_TOO_SHORT
    if n > PASSPHRASE_MAX_CHARS:
        return WifiProblem.PASSPHRASE_TOO_LONG
    return None
