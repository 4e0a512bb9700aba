"""The simulated radio environment: access points with SSID, passphrase and signal, and joins
whose outcomes arrive after delays like an ESP32-S3's.

Implements firmware_ref.wifi.radio.Radio for the emulator and tests; the access points come
from a JSON file or the bench API. It knows nothing of the station's retry policy.
"""

from __future__ import annotations

import hashlib
import json
import random
import string
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_ref.hal import ms
from firmware_ref.wifi.radio import JOINABLE_AUTH, AuthMode, JoinOutcome, JoinResult, ScanResult
from rig.errors import UserError

# Below this a station cannot hear the AP's beacons at all (ESP32-S3 sensitivity ~ -97 dBm
# at 1 Mb/s; a link needs a few dB of margin).
MIN_USABLE_RSSI_DBM = -92


class RadioConfigError(UserError):
    """A radio environment file or bench request describes an impossible access point."""


@dataclass(frozen=True)
class SimAccessPoint:
    ssid: str
    passphrase: str = field(default="", repr=False)
    rssi_dbm: int = -55
    auth: AuthMode = AuthMode.WPA2_PSK
    channel: int = 6

    def __post_init__(self) -> None:
        raw = self.ssid.encode("utf-8")
        if not 1 <= len(raw) <= 32:
            raise RadioConfigError(f"access point SSID must be 1..32 bytes, got {len(raw)}")
        if not -120 <= self.rssi_dbm <= 0:
            raise RadioConfigError(f"{self.ssid!r}: rssi_dbm must be -120..0, got {self.rssi_dbm}")
        if not 1 <= self.channel <= 14:
            raise RadioConfigError(f"{self.ssid!r}: channel must be 1..14, got {self.channel}")
        if self.auth is not AuthMode.OPEN and not (
            8 <= len(self.passphrase) <= 63 and all(" " <= c <= "~" for c in self.passphrase)
        ):
            raise RadioConfigError(
                f"{self.ssid!r}: a WPA2 access point needs an 8..63-character ASCII passphrase"
            )

    def psk_hex(self) -> str:
        """The 256-bit PSK a station may give instead of the passphrase (IEEE 802.11i)."""
        key = hashlib.pbkdf2_hmac("sha1", self.passphrase.encode(), self.ssid.encode(), 4096, 32)
        return key.hex()

    def accepts(self, passphrase: str) -> bool:
        if self.passphrase == passphrase:
            return True
        return (
            len(passphrase) == 64
            and all(c in string.hexdigits for c in passphrase)
            and (passphrase.lower() == self.psk_hex())
        )

    def to_json(self) -> dict[str, Any]:
        """The AP without its passphrase (what the bench API reports)."""
        return {
            "ssid": self.ssid,
            "rssi_dbm": self.rssi_dbm,
            "auth": self.auth.value,
            "channel": self.channel,
        }

    @classmethod
    def from_json(cls, obj: object) -> SimAccessPoint:
        if not isinstance(obj, dict):
            raise RadioConfigError("each access point must be a JSON object")
        unknown = set(obj) - {"ssid", "passphrase", "rssi_dbm", "auth", "channel"}
        if unknown:
            raise RadioConfigError(f"unknown access point keys {sorted(unknown)}")
        ssid = obj.get("ssid")
        passphrase = obj.get("passphrase", "")
        rssi = obj.get("rssi_dbm", -55)
        channel = obj.get("channel", 6)
        auth_name = obj.get("auth", "wpa2-psk")
        if not isinstance(ssid, str) or not isinstance(passphrase, str):
            raise RadioConfigError('access point "ssid" and "passphrase" must be strings')
        if not isinstance(rssi, int) or not isinstance(channel, int):
            raise RadioConfigError('access point "rssi_dbm" and "channel" must be integers')
        try:
            auth = AuthMode(auth_name)
        except ValueError:
            known = ", ".join(a.value for a in AuthMode)
            raise RadioConfigError(f"unknown auth {auth_name!r}; use one of {known}") from None
        return cls(ssid, passphrase, rssi, auth, channel)


@dataclass(frozen=True)
class RadioTiming:
    """How long the ESP32-S3 takes to report each outcome (measured ESP-IDF orders of size).

    A join scans for the SSID (the AP is found on its channel early), authenticates and
    associates, runs the WPA2 4-way handshake and gets a DHCP lease; a wrong key ends when
    the handshake's retries time out; a missing network after an all-channel scan.
    """

    connect_us: int = ms(1800)
    wrong_passphrase_us: int = ms(3200)
    no_ap_us: int = ms(2600)
    jitter_us: int = ms(150)  # uniform +/-, seeded: repeatable per emulator seed


class SimRadio:
    """The radio environment around one emulated board; thread-safe (the bench edits it)."""

    def __init__(
        self,
        access_points: Iterable[SimAccessPoint] = (),
        timing: RadioTiming | None = None,
        seed: int = 0,
    ) -> None:
        self.timing = timing or RadioTiming()
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._aps: dict[str, SimAccessPoint] = {}
        self._joined: SimAccessPoint | None = None
        self.joins = 0
        self.scans = 0
        self.set_access_points(access_points)

    # -- the bench's side --------------------------------------------------------------------
    def set_access_points(self, access_points: Iterable[SimAccessPoint]) -> None:
        with self._lock:
            self._aps = {ap.ssid: ap for ap in access_points}

    def add(self, ap: SimAccessPoint) -> None:
        with self._lock:
            self._aps[ap.ssid] = ap

    def remove(self, ssid: str) -> bool:
        with self._lock:
            return self._aps.pop(ssid, None) is not None

    def access_points(self) -> list[SimAccessPoint]:
        with self._lock:
            return list(self._aps.values())

    @classmethod
    def from_file(cls, path: str | Path, seed: int = 0) -> SimRadio:
        """``{"access_points": [{"ssid": ..., "passphrase": ..., "rssi_dbm": ..., "auth":
        "wpa2-psk", "channel": 6}, ...]}`` (or just the list)."""
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise RadioConfigError(
                f"cannot read radio file {path}: {exc.strerror or exc}"
            ) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RadioConfigError(f"radio file {path} is not JSON: {exc}") from None
        return cls(parse_access_points(data), seed=seed)

    # -- the firmware's side (firmware_ref.wifi.radio.Radio) ------------------------------------
    def _jitter(self) -> int:
        j = self.timing.jitter_us
        return self._rng.randint(-j, j) if j else 0

    def scan(self) -> list[ScanResult]:
        with self._lock:
            self.scans += 1
            heard = [ap for ap in self._aps.values() if ap.rssi_dbm >= MIN_USABLE_RSSI_DBM]
            return [
                ScanResult(ap.ssid, ap.rssi_dbm, ap.auth, ap.channel)
                for ap in sorted(heard, key=lambda a: -a.rssi_dbm)
            ]

    def join(self, ssid: str, passphrase: str) -> JoinResult:
        with self._lock:
            self.joins += 1
            self._joined = None
            ap = self._aps.get(ssid)
            t = self.timing
            if ap is None or ap.rssi_dbm < MIN_USABLE_RSSI_DBM or ap.auth not in JOINABLE_AUTH:
                # an open AP is below the station's WPA2 threshold: filtered like a missing one
                return JoinResult(JoinOutcome.NO_AP_FOUND, t.no_ap_us + self._jitter())
            if not ap.accepts(passphrase):
                return JoinResult(JoinOutcome.AUTH_FAILED, t.wrong_passphrase_us + self._jitter())
            self._joined = ap
            return JoinResult(JoinOutcome.CONNECTED, t.connect_us + self._jitter(), ap.rssi_dbm)

    def link_rssi(self, ssid: str) -> int | None:
        with self._lock:
            joined = self._joined
            now = self._aps.get(ssid)
            if joined is None or now is None or joined.ssid != ssid:
                return None
            if now.passphrase != joined.passphrase or now.rssi_dbm < MIN_USABLE_RSSI_DBM:
                return None  # re-keyed (clients are deauthenticated) or out of range
            return now.rssi_dbm


def parse_access_points(data: object) -> list[SimAccessPoint]:
    if isinstance(data, dict):
        data = data.get("access_points")
    if not isinstance(data, list):
        raise RadioConfigError('a radio environment is {"access_points": [...]} or a JSON list')
    aps = [SimAccessPoint.from_json(obj) for obj in data]
    names = [ap.ssid for ap in aps]
    if len(names) != len(set(names)):
        raise RadioConfigError("two access points share an SSID; give each its own")
    return aps
