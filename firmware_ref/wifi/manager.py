"""The firmware's Wi-Fi task: station first, the access point and captive portal when that fails.

It picks the credentials (NVS, else build-time), runs the station, and in AP mode serves the
portal and DNS as sans-I/O handlers; the host (a real board's lwIP, or the emulator's sockets)
owns the transport. It knows nothing of sockets, threads or the bench.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware_ref.hal import US_PER_S
from firmware_ref.scheduler import Scheduler, Timer
from firmware_ref.settings import PersistedSettings, SettingsStore
from firmware_ref.wifi.dns import DnsResponder
from firmware_ref.wifi.portal import CaptivePortal, HttpRequest, HttpResponse, PortalNotice
from firmware_ref.wifi.radio import Radio, ScanResult
from firmware_ref.wifi.station import (
    DEFAULT_POLICY,
    BuildTimeWifi,
    CredentialSource,
    FailureReason,
    StationEvent,
    StationPolicy,
    WifiState,
    WifiStation,
    select_credentials,
)

# Where the manager's ESP_LOGx lines go: (level "I" or "W", the line). The host decides (the
# emulator hands them to its logger); the firmware port itself writes nothing anywhere.
WifiLog = Callable[[str, str], None]


def _no_log(level: str, line: str) -> None:
    """The default sink: the lines are dropped."""


AP_SSID_PREFIX = "RobotPlatform_"
SOFTAP_ADDRESS = "192.168.4.1"  # ESP-IDF's default soft-AP address (its DHCP server's gateway)
RESTART_DELAY_US = 1 * US_PER_S  # lets the "restarting" page reach the phone first
SCAN_PERIOD_US = 15 * US_PER_S  # the portal's network list is refreshed this often
# In AP mode, credentials that failed for a reason that can pass by itself (the router was
# off, out of range, busy) are tried again this often; a refused passphrase is not.
AP_RETRY_PERIOD_US = 60 * US_PER_S
_RETRYABLE = frozenset(
    {FailureReason.NETWORK_NOT_FOUND, FailureReason.CONNECT_TIMEOUT, FailureReason.ASSOC_REFUSED}
)

_REASON_TEXT = {
    FailureReason.WRONG_PASSPHRASE: "the passphrase was refused",
    FailureReason.NETWORK_NOT_FOUND: "the network was not found",
    FailureReason.CONNECT_TIMEOUT: "the access point did not answer in time",
    FailureReason.ASSOC_REFUSED: "the access point refused the connection",
}


def portal_busy_reason(motors_stopped: bool, authority_holder: str) -> str | None:
    """Why the portal must not take new credentials now, or None. A submit restarts the
    robot a second later: that would stop a driving robot and drop the DTLS session that
    holds authority (and a failed join brings the portal back, so it could repeat)."""
    if not motors_stopped:
        return "the motors are being driven"
    if authority_holder:
        return "an operator holds control of the robot"
    return None


def ap_ssid_for(mac: bytes) -> str:
    """``RobotPlatform_XXXX``: XXXX = the last two bytes of the eFuse base MAC, upper-case hex
    (the same MAC as the PSK identity, so ``robot-7CDFA1A2B3C4`` opens ``RobotPlatform_B3C4``)."""
    if len(mac) != 6:
        raise ValueError(f"a MAC address has 6 bytes, got {len(mac)}")
    return f"{AP_SSID_PREFIX}{mac[4]:02X}{mac[5]:02X}"


class CredentialsNotSaved(OSError):
    """The portal's credentials did not reach NVS intact (nothing was changed)."""


@dataclass(frozen=True)
class WifiStatus:
    """What telemetry and the bench show of Wi-Fi; deliberately has no password field."""

    state: WifiState
    ssid: str  # the station's network, or the access point's own name in AP mode
    rssi_dbm: int | None
    source: CredentialSource | None
    failure: FailureReason
    ap_ssid: str
    attempts: int


class WifiManager:
    """One per boot: :meth:`boot` with the settings read from NVS, :meth:`shutdown` at power-off."""

    def __init__(
        self,
        scheduler: Scheduler,
        radio: Radio,
        store: SettingsStore,
        mac: bytes,
        build: BuildTimeWifi | None = None,
        policy: StationPolicy = DEFAULT_POLICY,
        restart: Callable[[], None] | None = None,
        portal_host: str = SOFTAP_ADDRESS,
        dns_address: str | None = None,
        busy: Callable[[], str | None] | None = None,
        log: WifiLog = _no_log,
    ) -> None:
        self._log = log
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.radio = radio
        self.store = store
        self.build = build or BuildTimeWifi()
        self.ap_ssid = ap_ssid_for(mac)
        self._restart = restart
        self.station = WifiStation(scheduler, radio, policy, self._station_event)
        self.dns = DnsResponder(dns_address or portal_host.split(":")[0])
        self.portal = CaptivePortal(
            ap_ssid=self.ap_ssid,
            portal_host=portal_host,
            networks=lambda: self.scan_results,
            save=self._save_credentials,
            restart=self._request_restart,
            busy=busy or (lambda: None),
        )
        self.source: CredentialSource | None = None
        self.scan_results: list[ScanResult] = []
        self.problems: list[str] = []
        self.restart_requested_us: int | None = None
        self.restarts_requested = 0
        self.ap_started_us: int | None = None
        self._timers: list[Timer] = []
        self._ap_timers: list[Timer] = []
        self._down = False

    ap_ssid_of = staticmethod(ap_ssid_for)

    # -- lifecycle ---------------------------------------------------------------------------
    def boot(self, settings: PersistedSettings) -> None:
        credentials = select_credentials(settings, self.build, self.problems)
        for problem in self.problems:
            self._log("W", f"wifi: {problem}")
        if credentials is None:
            self.source = None
            self._start_ap(FailureReason.NO_CREDENTIALS, None)
            return
        self.source = credentials.source
        self._log(
            "I", f"wifi: joining {credentials.ssid!r} (credentials from {credentials.source.value})"
        )
        self.station.start(credentials)

    def shutdown(self) -> None:
        self._down = True
        for timer in self._timers:
            timer.cancel()
        self.station.stop()

    @property
    def state(self) -> WifiState:
        return self.station.state

    def status(self) -> WifiStatus:
        station = self.station
        in_ap = station.state is WifiState.AP_MODE
        ssid = (
            self.ap_ssid
            if in_ap
            else ("" if station.credentials is None else station.credentials.ssid)
        )
        return WifiStatus(
            state=station.state,
            ssid=ssid,
            rssi_dbm=station.rssi_dbm if station.state is WifiState.CONNECTED else None,
            source=self.source,
            failure=station.failure,
            ap_ssid=self.ap_ssid,
            attempts=station.total_attempts,
        )

    # -- the station's story -----------------------------------------------------------------
    def _station_event(self, event: StationEvent) -> None:
        self._log(
            "I",
            f"wifi: {event.state.value} {event.ssid!r} attempt {event.attempt} "
            f"({event.reason.value})",
        )
        if event.state is WifiState.FAILED and not self._down:
            self._start_ap(event.reason, event.ssid)
        elif event.state is WifiState.CONNECTED and self.ap_started_us is not None:
            # a background probe joined: the access point and the portal go down
            self._log(
                "W", f"wifi: joined {event.ssid!r} from AP mode; access point {self.ap_ssid} down"
            )
            self._stop_ap_timers()
            self.ap_started_us = None

    def _start_ap(self, reason: FailureReason, failed_ssid: str | None) -> None:
        self.ap_started_us = self.clock.now_us()
        self.portal.notice = PortalNotice(failed_ssid, _REASON_TEXT.get(reason, ""))
        self.station.enter_ap_mode(reason)
        self._log("W", f"wifi: access point {self.ap_ssid} up, captive portal serving")
        self._scan()
        self._ap_timers = [self.scheduler.call_every(SCAN_PERIOD_US, self._scan, "wifi_ap_scan")]
        if reason in _RETRYABLE:
            self._ap_timers.append(
                self.scheduler.call_every(AP_RETRY_PERIOD_US, self._probe, "wifi_ap_retry")
            )
        self._timers.extend(self._ap_timers)

    def _stop_ap_timers(self) -> None:
        for timer in self._ap_timers:
            timer.cancel()
        self._ap_timers = []

    def _probe(self) -> None:
        if not self.portal.restarting:
            self.station.probe()

    def _scan(self) -> None:
        self.scan_results = list(self.radio.scan())

    # -- the portal's hand-off ---------------------------------------------------------------
    def _save_credentials(self, ssid: str, password: str) -> None:
        self.store.save_wifi(ssid, password)
        stored = self.store.load()
        if (stored.wifi_ssid, stored.wifi_password) != (ssid, password):
            raise CredentialsNotSaved("the Wi-Fi credentials did not read back from NVS")

    def _request_restart(self) -> None:
        self.restart_requested_us = self.clock.now_us()
        self.restarts_requested += 1
        self._timers.append(
            self.scheduler.call_later(RESTART_DELAY_US, self._do_restart, "wifi_portal_restart")
        )

    def _do_restart(self) -> None:
        if self._down:
            return
        self._log("W", "wifi: restarting into station mode with the portal's credentials")
        if self._restart is not None:
            self._restart()

    # -- what the host's sockets call --------------------------------------------------------
    @property
    def portal_active(self) -> bool:
        return self.station.state is WifiState.AP_MODE and not self._down

    def http_request(self, request: HttpRequest) -> HttpResponse | None:
        """The portal's answer, or None while the access point is down (no one can reach it)."""
        return self.portal.handle(request) if self.portal_active else None

    def dns_datagram(self, data: bytes) -> bytes | None:
        return self.dns.datagram_received(data) if self.portal_active else None
