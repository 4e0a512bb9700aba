"""The Wi-Fi station: which credentials to use, and the join / retry / back-off state machine.

Sans-I/O over the injected scheduler and a :class:`~firmware_ref.wifi.radio.Radio`; it knows
nothing of sockets, the captive portal's HTTP or the bench (timing rules: docs/wifi.md).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from firmware_ref.hal import US_PER_S
from firmware_ref.scheduler import Scheduler, Timer
from firmware_ref.settings import PersistedSettings
from firmware_ref.wifi.credentials import passphrase_problem, ssid_problem
from firmware_ref.wifi.radio import JoinOutcome, JoinResult, Radio


class WifiState(enum.Enum):
    IDLE = "IDLE"  # not started
    CONNECTING = "CONNECTING"  # a join attempt is in flight
    RETRY_WAIT = "RETRY_WAIT"  # an attempt failed; waiting out the back-off before the next
    CONNECTED = "CONNECTED"
    FAILED = "FAILED"  # the credentials were given up on (the captive portal follows)
    AP_MODE = "AP_MODE"  # the access point and the captive portal are up


class FailureReason(enum.Enum):
    NONE = "none"
    NO_CREDENTIALS = "no_credentials"
    WRONG_PASSPHRASE = "wrong_passphrase"
    NETWORK_NOT_FOUND = "network_not_found"
    CONNECT_TIMEOUT = "connect_timeout"
    ASSOC_REFUSED = "assoc_refused"


class CredentialSource(enum.Enum):
    NVS = "nvs"
    BUILD_TIME = "build_time"


@dataclass(frozen=True)
class WifiCredentials:
    ssid: str
    password: str = field(repr=False)
    source: CredentialSource = CredentialSource.NVS


@dataclass(frozen=True)
class BuildTimeWifi:
    """``CONFIG_WIFI_SSID`` / ``CONFIG_WIFI_PASSWORD`` (development only; NVS wins)."""

    ssid: str = ""
    password: str = field(default="", repr=False)

    @classmethod
    def from_sdkconfig(cls, options: Mapping[str, object]) -> BuildTimeWifi:
        """From sdkconfig options keyed ``CONFIG_WIFI_SSID`` or ``WIFI_SSID``."""

        def get(name: str) -> str:
            value = options.get(f"CONFIG_{name}", options.get(name, ""))
            return value if isinstance(value, str) else ""

        return cls(get("WIFI_SSID"), get("WIFI_PASSWORD"))


def select_credentials(
    settings: PersistedSettings, build: BuildTimeWifi, problems: list[str] | None = None
) -> WifiCredentials | None:
    """NVS ``wifi/ssid`` + ``wifi/password`` if both are valid, else the build-time options if
    they are, else None (the captive portal starts). ``problems`` collects why a set was
    skipped (never a password)."""
    if settings.wifi_ssid is not None and settings.wifi_password is not None:
        return WifiCredentials(settings.wifi_ssid, settings.wifi_password, CredentialSource.NVS)
    if build.ssid:
        if ssid_problem(build.ssid) is None and passphrase_problem(build.password) is None:
            return WifiCredentials(build.ssid, build.password, CredentialSource.BUILD_TIME)
        if problems is not None:
            problems.append(
                "CONFIG_WIFI_SSID/CONFIG_WIFI_PASSWORD ignored: need a 1..32-byte SSID and an "
                "8..63-character passphrase (or 64 hex digits)"
            )
    return None


@dataclass(frozen=True)
class StationPolicy:
    """Retry and back-off of the station (documented in docs/wifi.md).

    Attempt n (1-based) that fails is followed by a wait of
    ``min(backoff_initial_us * backoff_factor**(n-1), backoff_max_us)`` before attempt n+1.
    The credentials are given up on (FAILED) after ``auth_fail_limit`` refused handshakes,
    ``no_ap_limit`` scans that did not find the network, or ``max_attempts`` attempts of any
    kind, whichever comes first; an attempt the radio does not finish within
    ``attempt_timeout_us`` counts as a timeout. Once connected in this boot, the station
    never gives up: a lost link is retried forever at the capped back-off.
    """

    attempt_timeout_us: int = 8 * US_PER_S
    backoff_initial_us: int = 1 * US_PER_S
    backoff_factor: int = 2
    backoff_max_us: int = 8 * US_PER_S
    auth_fail_limit: int = 2
    no_ap_limit: int = 3
    max_attempts: int = 5
    link_poll_us: int = 1 * US_PER_S

    def __post_init__(self) -> None:
        for name in ("attempt_timeout_us", "backoff_initial_us", "backoff_max_us", "link_poll_us"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.backoff_factor < 1:
            raise ValueError(f"backoff_factor must be at least 1, got {self.backoff_factor}")
        for name in ("auth_fail_limit", "no_ap_limit", "max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")

    def backoff_us(self, failed_attempt: int) -> int:
        """The wait after failed attempt number ``failed_attempt`` (1-based)."""
        exponent = max(0, failed_attempt - 1)
        wait = self.backoff_initial_us * self.backoff_factor**exponent
        return int(min(wait, self.backoff_max_us))

    def detection_bound_us(self, reason: FailureReason) -> int:
        """The longest time from start to FAILED when every attempt ends with ``reason``,
        whatever the radio's own delays (each attempt takes at most the timeout)."""
        limit = {
            FailureReason.WRONG_PASSPHRASE: self.auth_fail_limit,
            FailureReason.NETWORK_NOT_FOUND: self.no_ap_limit,
        }.get(reason, self.max_attempts)
        attempts = min(limit, self.max_attempts)
        waits = sum(self.backoff_us(n) for n in range(1, attempts))
        return attempts * self.attempt_timeout_us + waits


DEFAULT_POLICY = StationPolicy()

_FAILURE_OF: dict[JoinOutcome, FailureReason] = {
    JoinOutcome.NO_AP_FOUND: FailureReason.NETWORK_NOT_FOUND,
    JoinOutcome.AUTH_FAILED: FailureReason.WRONG_PASSPHRASE,
    JoinOutcome.ASSOC_FAILED: FailureReason.ASSOC_REFUSED,
}


@dataclass(frozen=True)
class StationEvent:
    """One state change, for logs and the bench (never carries a password)."""

    t_us: int
    state: WifiState
    ssid: str
    attempt: int
    reason: FailureReason = FailureReason.NONE


class WifiStation:
    """Joins one network with :class:`StationPolicy`'s retries; reports every state change."""

    def __init__(
        self,
        scheduler: Scheduler,
        radio: Radio,
        policy: StationPolicy = DEFAULT_POLICY,
        on_event: Callable[[StationEvent], None] | None = None,
    ) -> None:
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.radio = radio
        self.policy = policy
        self._on_event = on_event
        self.state = WifiState.IDLE
        self.credentials: WifiCredentials | None = None
        self.failure = FailureReason.NONE
        self.rssi_dbm: int | None = None
        self.attempt = 0  # attempts in the current episode (reset when connected)
        self.total_attempts = 0
        self.connected_once = False
        self.started_us: int | None = None
        self.connected_us: int | None = None
        self.failed_us: int | None = None
        self._auth_failures = 0
        self._no_ap = 0
        self._timer: Timer | None = None
        self._epoch = 0
        self.events: list[StationEvent] = []

    # -- control ---------------------------------------------------------------------------
    def start(self, credentials: WifiCredentials) -> None:
        """Begin joining ``credentials`` now (``esp_wifi_start`` + ``esp_wifi_connect``)."""
        self.stop()
        self.credentials = credentials
        self.failure = FailureReason.NONE
        self.connected_once = False
        self.started_us = self.clock.now_us()
        self._reset_episode()
        self._attempt()

    def stop(self) -> None:
        """Cancel whatever is pending; the station goes IDLE."""
        self._epoch += 1
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self.state is not WifiState.IDLE:
            self.rssi_dbm = None
            self._set(WifiState.IDLE)

    def enter_ap_mode(self, reason: FailureReason) -> None:
        """The firmware gave up on the station and brought up its access point."""
        self._epoch += 1
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.failure = reason
        self.rssi_dbm = None
        self._set(WifiState.AP_MODE, reason)

    def probe(self) -> bool:
        """One background join while the access point is up (APSTA); the state stays AP_MODE
        unless it connects. False when there is nothing to probe (no credentials, not in AP
        mode, or a probe already in flight)."""
        if self.state is not WifiState.AP_MODE or self.credentials is None or self._timer:
            return False
        self.total_attempts += 1
        result = self.radio.join(self.credentials.ssid, self.credentials.password)
        if result.outcome is JoinOutcome.CONNECTED and result.after_us <= (
            self.policy.attempt_timeout_us
        ):
            self._schedule(max(0, result.after_us), lambda: self._join_done(result), "wifi_probe")
        else:
            wait = min(max(0, result.after_us), self.policy.attempt_timeout_us)
            self._schedule(wait, lambda: None, "wifi_probe_failed")
        return True

    # -- the machine -----------------------------------------------------------------------
    def _reset_episode(self) -> None:
        self.attempt = 0
        self._auth_failures = 0
        self._no_ap = 0

    def _schedule(self, delay_us: int, callback: Callable[[], None], name: str) -> None:
        epoch = self._epoch

        def guarded() -> None:
            if epoch == self._epoch:
                self._timer = None
                callback()

        self._timer = self.scheduler.call_later(delay_us, guarded, name)

    def _attempt(self) -> None:
        assert self.credentials is not None
        self.attempt += 1
        self.total_attempts += 1
        self._set(WifiState.CONNECTING)
        result = self.radio.join(self.credentials.ssid, self.credentials.password)
        if result.after_us > self.policy.attempt_timeout_us:
            self._schedule(self.policy.attempt_timeout_us, self._timed_out, "wifi_join_timeout")
        else:
            self._schedule(max(0, result.after_us), lambda: self._join_done(result), "wifi_join")

    def _timed_out(self) -> None:
        self._failed_attempt(FailureReason.CONNECT_TIMEOUT)

    def _join_done(self, result: JoinResult) -> None:
        if result.outcome is JoinOutcome.CONNECTED:
            self.rssi_dbm = result.rssi_dbm
            self.connected_once = True
            self.connected_us = self.clock.now_us()
            self.failure = FailureReason.NONE
            self._reset_episode()
            self._set(WifiState.CONNECTED)
            self._schedule(self.policy.link_poll_us, self._poll_link, "wifi_link_poll")
            return
        reason = _FAILURE_OF[result.outcome]
        if reason is FailureReason.WRONG_PASSPHRASE:
            self._auth_failures += 1
        elif reason is FailureReason.NETWORK_NOT_FOUND:
            self._no_ap += 1
        self._failed_attempt(reason)

    def _failed_attempt(self, reason: FailureReason) -> None:
        self.failure = reason
        given_up = (
            self._auth_failures >= self.policy.auth_fail_limit
            or self._no_ap >= self.policy.no_ap_limit
            or self.attempt >= self.policy.max_attempts
        )
        if given_up and not self.connected_once:
            self.failed_us = self.clock.now_us()
            self._set(WifiState.FAILED, reason)
            return
        # a link that worked this boot is retried forever, capped, never given up on
        wait = self.policy.backoff_us(min(self.attempt, 64))
        self._set(WifiState.RETRY_WAIT, reason)
        self._schedule(wait, self._attempt, "wifi_retry")

    def _poll_link(self) -> None:
        assert self.credentials is not None
        rssi = self.radio.link_rssi(self.credentials.ssid)
        if rssi is None:
            # beacons gone (AP off, out of range): reconnect at once, as ESP-IDF apps do
            self.rssi_dbm = None
            self._reset_episode()
            self._attempt()
            return
        self.rssi_dbm = rssi
        self._schedule(self.policy.link_poll_us, self._poll_link, "wifi_link_poll")

    def _set(self, state: WifiState, reason: FailureReason = FailureReason.NONE) -> None:
        self.state = state
        event = StationEvent(
            self.clock.now_us(),
            state,
            "" if self.credentials is None else self.credentials.ssid,
            self.attempt,
            reason,
        )
        self.events.append(event)
        del self.events[:-64]
        if self._on_event is not None:
            self._on_event(event)
