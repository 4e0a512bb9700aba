"""The firmware's persisted settings kept in NVS, in the layout firmware_ref/settings.py names.

It maps :class:`firmware_ref.settings.PersistedSettings` to namespaces and keys and decides
what a malformed stored value means (always the safe reading; see docs/nvs-layout.md). It
knows nothing of the provisioning tool that writes the same keys, nor of the bench.
"""

from __future__ import annotations

import contextlib
import math
import re
import string
from collections.abc import Callable

from firmware_ref.nvs.commit import (
    COMMIT_KEY,
    COMMITTED_NAMESPACES,
    CommitEntry,
    commit_value,
    is_committed_key,
)
from firmware_ref.nvs.errors import NvsError, NvsNotFound
from firmware_ref.nvs.format import ItemType
from firmware_ref.nvs.storage import Nvs, NvsValue
from firmware_ref.settings import (
    DEFAULT_SPEED_LIMIT_MPS,
    HARD_SPEED_CAP_MPS,
    SPEED_CAP_F32_SLACK_MPS,
    PersistedSettings,
    PskIdentity,
    speed_limit_mm_s,
)
from firmware_ref.wifi.credentials import passphrase_problem, ssid_problem

NS_SECURITY = "security"
NS_OPERATORS = "operators"
NS_SAFETY = "safety"
NS_WIFI = "wifi"

KEY_DTLS_ID = "dtls_id"
KEY_DTLS_PSK = "dtls_psk"
KEY_OPERATOR_COUNT = "count"
KEY_ALLOWLIST = "allowlist"
KEY_SPEED_LIMIT = "speed_lim"
KEY_RELAY_FAULTS = "relay_faults"
KEY_RELAY_LATCH = "relay_latch"
KEY_WIFI_SSID = "ssid"
KEY_WIFI_PASSWORD = "password"

PSK_MIN_LEN = 16
PSK_MAX_LEN = 64
MAX_IDENTITY_LEN = 64
MAX_SPEED_LIMIT_MM_S = round(HARD_SPEED_CAP_MPS * 1000)
ROBOT_IDENTITY = re.compile(r"robot-[0-9A-F]{12}")
_PRINTABLE = frozenset(string.printable) - frozenset("\t\n\r\x0b\x0c")


def operator_id_key(n: int) -> str:
    return f"id{n}"


def operator_key_key(n: int) -> str:
    return f"key{n}"


class SettingsPersistError(OSError):
    """A setting could not be written to NVS (full, or the flash failed).

    An ``OSError`` because the safety core treats any persistence failure as one: the RAM
    state still holds and the failure is counted.
    """


def _valid_identity(value: NvsValue) -> bool:
    return (
        isinstance(value, str)
        and 0 < len(value) <= MAX_IDENTITY_LEN
        and all(c in _PRINTABLE for c in value)
    )


def _valid_psk(value: NvsValue) -> bool:
    return isinstance(value, bytes) and PSK_MIN_LEN <= len(value) <= PSK_MAX_LEN


def valid_wifi_ssid(value: NvsValue) -> bool:
    return isinstance(value, str) and ssid_problem(value) is None


def valid_wifi_password(value: NvsValue) -> bool:
    """WPA2: 8..63 printable ASCII characters, or 64 hex digits (a raw PSK)."""
    return isinstance(value, str) and passphrase_problem(value) is None


class NvsSettingsStore:
    """:class:`firmware_ref.settings.SettingsStore` over an NVS partition.

    ``problems`` lists, after :meth:`load`, what was malformed and how it was read (key
    names only, never a value): the firmware logs them at boot.
    """

    def __init__(self, nvs: Nvs, relay_fault_limit: int = 3) -> None:
        self.nvs = nvs
        self.relay_fault_limit = relay_fault_limit
        self.problems: list[str] = []

    # -- reading ----------------------------------------------------------------------------

    def _get(self, namespace: str, key: str) -> tuple[ItemType, NvsValue] | None:
        try:
            return self.nvs.get(namespace, key)
        except NvsNotFound:
            return None

    def _typed(
        self,
        namespace: str,
        key: str,
        itype: ItemType,
        valid: Callable[[NvsValue], bool],
        what: str,
    ) -> NvsValue | None:
        """The value if present, of the right type and valid; else None (noted if malformed)."""
        found = self._get(namespace, key)
        if found is None:
            return None
        stored_type, value = found
        if stored_type != itype or not valid(value):
            self.problems.append(f"{namespace}/{key} is malformed: {what}")
            return None
        return value

    def load(self) -> PersistedSettings:
        self.problems = []
        wifi = self._load_wifi()
        if not self._commit_matches():
            # Part of one provisioning and part of another (a cut write), or keys without
            # their commit record: no key of it is trusted. Unprovisioned, so DTLS stays off.
            self.problems.append(
                f"{NS_SECURITY}/{COMMIT_KEY} does not match the stored keys: provisioning was "
                "interrupted; the board counts as unprovisioned until provision-keys runs again"
            )
            return PersistedSettings(
                allowlist=(),
                speed_limit_mps=self._load_speed_limit(),
                relay_fault_count=self._load_relay_fault_count(),
                relay_fault_latched=self._load_relay_latch(),
                provisioning_interrupted=True,
                wifi_ssid=wifi["wifi_ssid"],
                wifi_password=wifi["wifi_password"],
            )
        return PersistedSettings(
            robot_psk=self._load_robot_psk(),
            operator_psks=self._load_operators(),
            allowlist=self._load_allowlist(),
            speed_limit_mps=self._load_speed_limit(),
            relay_fault_count=self._load_relay_fault_count(),
            relay_fault_latched=self._load_relay_latch(),
            wifi_ssid=wifi["wifi_ssid"],
            wifi_password=wifi["wifi_password"],
        )

    def _commit_matches(self) -> bool:
        """True for a store without any provisioning key (never provisioned) and for one whose
        keys are exactly what its ``security/commit`` record names (docs/nvs-layout.md)."""
        entries: list[CommitEntry] = []
        for namespace in COMMITTED_NAMESPACES:
            if namespace not in self.nvs.namespaces():
                continue
            for info in self.nvs.entries(namespace):
                found = self._get(namespace, info.key)
                if found is not None and is_committed_key(namespace, info.key):
                    entries.append((namespace, info.key, info.type, found[1]))
        record = self._get(NS_SECURITY, COMMIT_KEY)
        if record is None:
            return not entries
        return record[0] == ItemType.SZ and record[1] == commit_value(entries)

    def _load_robot_psk(self) -> PskIdentity | None:
        identity = self._typed(
            NS_SECURITY,
            KEY_DTLS_ID,
            ItemType.SZ,
            lambda v: isinstance(v, str) and ROBOT_IDENTITY.fullmatch(v) is not None,
            "not robot-<12 upper-case hex>; the board counts as unprovisioned",
        )
        key = self._typed(
            NS_SECURITY,
            KEY_DTLS_PSK,
            ItemType.BLOB,
            _valid_psk,
            f"not a {PSK_MIN_LEN}..{PSK_MAX_LEN}-byte blob; the board counts as unprovisioned",
        )
        if not isinstance(identity, str) or not isinstance(key, bytes):
            return None
        return PskIdentity(identity, key)

    def _load_operators(self) -> tuple[PskIdentity, ...]:
        count = self._typed(
            NS_OPERATORS,
            KEY_OPERATOR_COUNT,
            ItemType.U8,
            lambda v: True,
            "not a u8; no operator keys loaded",
        )
        if not isinstance(count, int):
            return ()
        operators = []
        for n in range(count):
            identity = self._typed(
                NS_OPERATORS,
                operator_id_key(n),
                ItemType.SZ,
                _valid_identity,
                "not a printable identity; this operator is skipped",
            )
            key = self._typed(
                NS_OPERATORS,
                operator_key_key(n),
                ItemType.BLOB,
                _valid_psk,
                f"not a {PSK_MIN_LEN}..{PSK_MAX_LEN}-byte blob; this operator is skipped",
            )
            if isinstance(identity, str) and isinstance(key, bytes):
                operators.append(PskIdentity(identity, key))
            else:
                self.problems.append(
                    f"{NS_OPERATORS}: operator {n} of {count} is incomplete and was skipped"
                )
        return tuple(operators)

    def _load_allowlist(self) -> tuple[str, ...] | None:
        found = self._get(NS_OPERATORS, KEY_ALLOWLIST)
        if found is None:
            return None  # no allow-list: any authenticated identity may claim authority
        stored_type, value = found
        if stored_type != ItemType.SZ or not isinstance(value, str):
            # An allow-list was provisioned but cannot be read: nobody may claim (fail closed).
            self.problems.append(
                f"{NS_OPERATORS}/{KEY_ALLOWLIST} is not a string; no identity may claim authority"
            )
            return ()
        names = tuple(line.strip() for line in value.split("\n") if line.strip())
        bad = [n for n in names if not _valid_identity(n)]
        if bad:
            self.problems.append(
                f"{NS_OPERATORS}/{KEY_ALLOWLIST}: {len(bad)} unprintable identities ignored"
            )
        return tuple(n for n in names if _valid_identity(n))

    def _load_speed_limit(self) -> float:
        mm_s = self._typed(
            NS_SAFETY,
            KEY_SPEED_LIMIT,
            ItemType.U32,
            lambda v: isinstance(v, int) and 0 < v <= MAX_SPEED_LIMIT_MM_S,
            f"not a u32 in 1..{MAX_SPEED_LIMIT_MM_S} mm/s; the default "
            f"{DEFAULT_SPEED_LIMIT_MPS} m/s is used",
        )
        if not isinstance(mm_s, int):
            return DEFAULT_SPEED_LIMIT_MPS
        return mm_s / 1000

    def _load_relay_fault_count(self) -> int:
        found = self._get(NS_SAFETY, KEY_RELAY_FAULTS)
        if found is None:
            return 0
        stored_type, value = found
        if stored_type != ItemType.U8 or not isinstance(value, int):
            # Unknown history: assume the worst short of latching, so one more fault latches.
            self.problems.append(
                f"{NS_SAFETY}/{KEY_RELAY_FAULTS} is not a u8; counted as "
                f"{self.relay_fault_limit - 1} faults"
            )
            return self.relay_fault_limit - 1
        return value

    def _load_relay_latch(self) -> bool:
        found = self._get(NS_SAFETY, KEY_RELAY_LATCH)
        if found is None:
            return False
        stored_type, value = found
        if stored_type != ItemType.U8 or value not in (0, 1):
            self.problems.append(
                f"{NS_SAFETY}/{KEY_RELAY_LATCH} is not 0 or 1; read as latched (service needed)"
            )
            return True  # fail safe: a damaged latch keeps the motors off
        return value == 1

    def _load_wifi(self) -> dict[str, str | None]:
        ssid = self._typed(
            NS_WIFI, KEY_WIFI_SSID, ItemType.SZ, valid_wifi_ssid, "not a 1..32-byte SSID"
        )
        password = self._typed(
            NS_WIFI,
            KEY_WIFI_PASSWORD,
            ItemType.SZ,
            valid_wifi_password,
            "not a WPA2 passphrase (8..63 characters or 64 hex digits)",
        )
        if not isinstance(ssid, str) or not isinstance(password, str):
            # Half a credential is no credential: the captive portal starts instead.
            return {"wifi_ssid": None, "wifi_password": None}
        return {"wifi_ssid": ssid, "wifi_password": password}

    # -- writing ----------------------------------------------------------------------------

    def _set(self, namespace: str, key: str, itype: ItemType, value: NvsValue) -> None:
        try:
            self.nvs.set(namespace, key, itype, value)
        except NvsError as exc:
            raise SettingsPersistError(f"could not save {namespace}/{key} to NVS: {exc}") from None

    def save_speed_limit(self, speed_limit_mps: float) -> None:
        if not isinstance(speed_limit_mps, int | float) or not math.isfinite(speed_limit_mps):
            raise ValueError("speed limit must be a finite number of m/s")
        if not 0 < speed_limit_mps <= HARD_SPEED_CAP_MPS + SPEED_CAP_F32_SLACK_MPS:
            raise ValueError(
                f"speed limit {speed_limit_mps:g} m/s is outside 0.001..{HARD_SPEED_CAP_MPS} m/s"
            )
        # The nearest mm/s, as validate_speed_limit rounds: an f32 0.35 (0.3499999940) is 350.
        mm_s = max(1, speed_limit_mm_s(speed_limit_mps))
        self._set(NS_SAFETY, KEY_SPEED_LIMIT, ItemType.U32, min(mm_s, MAX_SPEED_LIMIT_MM_S))

    def save_relay_faults(self, count: int, latched: bool) -> None:
        count = max(0, min(count, 0xFF))
        # Order matters for a power cut between the two writes: a latch being set goes
        # first (so it cannot be lost), a latch being cleared goes last.
        if latched:
            self._set(NS_SAFETY, KEY_RELAY_LATCH, ItemType.U8, 1)
            self._set(NS_SAFETY, KEY_RELAY_FAULTS, ItemType.U8, count)
        else:
            self._set(NS_SAFETY, KEY_RELAY_FAULTS, ItemType.U8, count)
            self._set(NS_SAFETY, KEY_RELAY_LATCH, ItemType.U8, 0)

    def save_wifi(self, ssid: str, password: str) -> None:
        if not valid_wifi_ssid(ssid):
            raise ValueError("Wi-Fi SSID must be 1..32 bytes")
        if not valid_wifi_password(password):
            raise ValueError("Wi-Fi password must be 8..63 printable characters or 64 hex digits")
        previous = self._get(NS_WIFI, KEY_WIFI_SSID)
        self._set(NS_WIFI, KEY_WIFI_SSID, ItemType.SZ, ssid)
        try:
            self._set(NS_WIFI, KEY_WIFI_PASSWORD, ItemType.SZ, password)
        except SettingsPersistError:
            self._undo_wifi_ssid(previous)
            raise

    def _undo_wifi_ssid(self, previous: tuple[ItemType, NvsValue] | None) -> None:
        """The pair is saved completely or not at all: put the old SSID back, and if even that
        fails, drop the old password so no mixed pair is ever read (half = no credential)."""
        try:
            if previous is None:
                self.nvs.erase_key(NS_WIFI, KEY_WIFI_SSID)
            else:
                self.nvs.set(NS_WIFI, KEY_WIFI_SSID, previous[0], previous[1])
        except NvsError:
            # if the flash refuses even this, the next boot re-validates what it finds
            with contextlib.suppress(NvsError):
                self.nvs.erase_key(NS_WIFI, KEY_WIFI_PASSWORD)
