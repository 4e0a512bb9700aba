"""What the firmware keeps across reboots, and the store interface it is kept behind.

The firmware reads :class:`PersistedSettings` once at boot and writes single fields back
through :class:`SettingsStore`; the NVS-backed store (``firmware_ref.nvs``) and the in-memory
one below are interchangeable. NVS layout (namespace / key / type), see docs/nvs-layout.md:

    security/dtls_id      string  the robot's PSK identity, "robot-<12 upper-case hex>"
    security/dtls_psk     blob    the robot's PSK, 16..64 bytes
    operators/count       u8      number of operator identities provisioned
    operators/id<N>       string  operator N's PSK identity (N = 0..count-1)
    operators/key<N>      blob    operator N's PSK
    operators/allowlist   string  newline-separated identities that may claim authority;
                                  absent = any authenticated identity may claim
    safety/speed_lim      u32     speed limit in mm/s (integer: NVS v2 has no float type)
    safety/relay_faults   u8      relay faults counted so far (persisted: a power cycle must
                                  not reset the 3-fault escalation)
    safety/relay_latch    u8      1 = permanent SAFETY_RELAY_FAULT, cleared only by service
    wifi/ssid             string  station SSID
    wifi/password         string  station passphrase
    security/commit       string  "v1:<sha256>" over security/* and operators/* (nvs/commit.py);
                                  keys that do not match it are not trusted
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol

DEFAULT_SPEED_LIMIT_MPS = 1.0
HARD_SPEED_CAP_MPS = 1.2
# SET_SPEED_LIMIT carries an f32: 1.2 arrives as 1.2000000477. Half an f32 ulp at the cap
# (2**-24 in [1, 2)) is what rounding to f32 can add, so a value within it *is* the cap.
SPEED_CAP_F32_SLACK_MPS = 2.0**-24


def speed_limit_mm_s(speed_limit_mps: float) -> int:
    """A positive, finite limit in whole mm/s, rounded to the nearest (halves up).

    NVS keeps mm/s; the nearest, not the floor, because a request arrives as an f32 and
    0.35 as an f32 is 0.3499999940: flooring it stored 349 and read back 0.349 after a
    reboot. The result is at most the cap's 1200 for any value within the f32 slack.
    """
    return min(math.floor(speed_limit_mps * 1000 + 0.5), round(HARD_SPEED_CAP_MPS * 1000))


@dataclass(frozen=True)
class PskIdentity:
    identity: str
    key: bytes = field(repr=False)  # never in a repr, log or traceback


@dataclass(frozen=True)
class PersistedSettings:
    robot_psk: PskIdentity | None = None
    operator_psks: tuple[PskIdentity, ...] = ()
    allowlist: tuple[str, ...] | None = None
    speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS
    relay_fault_count: int = 0
    relay_fault_latched: bool = False
    wifi_ssid: str | None = None
    wifi_password: str | None = field(default=None, repr=False)
    # keys of a cut provisioning write were found (security/commit does not match them): the
    # board runs unprovisioned and says why
    provisioning_interrupted: bool = False

    @property
    def provisioned(self) -> bool:
        return self.robot_psk is not None

    def psk_store(self) -> dict[str, bytes]:
        """Every identity the DTLS server accepts, with its key."""
        store = {p.identity: p.key for p in self.operator_psks}
        if self.robot_psk is not None:
            store[self.robot_psk.identity] = self.robot_psk.key
        return store


class SettingsStore(Protocol):
    def load(self) -> PersistedSettings: ...

    def save_speed_limit(self, speed_limit_mps: float) -> None: ...

    def save_relay_faults(self, count: int, latched: bool) -> None: ...

    def save_wifi(self, ssid: str, password: str) -> None: ...


class MemorySettingsStore:
    """A settings store that forgets on process exit (unit tests, the plain sim demo)."""

    def __init__(self, initial: PersistedSettings | None = None) -> None:
        self.settings = initial or PersistedSettings()

    def load(self) -> PersistedSettings:
        return self.settings

    def save_speed_limit(self, speed_limit_mps: float) -> None:
        self.settings = replace(self.settings, speed_limit_mps=speed_limit_mps)

    def save_relay_faults(self, count: int, latched: bool) -> None:
        self.settings = replace(self.settings, relay_fault_count=count, relay_fault_latched=latched)

    def save_wifi(self, ssid: str, password: str) -> None:
        self.settings = replace(self.settings, wifi_ssid=ssid, wifi_password=password)
