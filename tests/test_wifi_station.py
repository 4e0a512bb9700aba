"""The Wi-Fi station on a stepped clock: exact retry/back-off timing, wrong passphrase and
missing network detection, link loss, and where the credentials come from."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.hal import SteppedClock, ms
from firmware_ref.scheduler import Scheduler, advance_to
from firmware_ref.settings import PersistedSettings
from firmware_ref.wifi import (
    BuildTimeWifi,
    CredentialSource,
    FailureReason,
    JoinOutcome,
    JoinResult,
    StationPolicy,
    WifiCredentials,
    WifiState,
    WifiStation,
    select_credentials,
)
from rig.sim.radio import RadioTiming, SimAccessPoint, SimRadio

S = 1_000_000
HOME = SimAccessPoint("HomeNet", "correct horse battery", rssi_dbm=-48)
EXACT = RadioTiming(jitter_us=0)  # connect 1.8 s, wrong key 3.2 s, no AP 2.6 s


class Rig:
    def __init__(self, radio: object | None = None, policy: StationPolicy | None = None) -> None:
        self.clock = SteppedClock()
        self.scheduler = Scheduler(self.clock)
        self.radio = radio if radio is not None else SimRadio([HOME], EXACT)
        self.station = WifiStation(self.scheduler, self.radio, policy or StationPolicy())  # type: ignore[arg-type]

    def at(self, t_us: int) -> WifiState:
        advance_to(self.clock, self.scheduler, t_us)
        return self.station.state

    def transitions(self) -> list[tuple[int, WifiState, FailureReason]]:
        return [(e.t_us, e.state, e.reason) for e in self.station.events]


def creds(ssid: str = "HomeNet", password: str = "correct horse battery") -> WifiCredentials:
    return WifiCredentials(ssid, password)


@pytest.mark.req("PROV-WIFI")
def test_connects_when_the_radio_reports_and_not_before() -> None:
    rig = Rig()
    rig.station.start(creds())
    assert rig.station.state is WifiState.CONNECTING
    assert rig.at(ms(1800) - 1) is WifiState.CONNECTING
    assert rig.at(ms(1800)) is WifiState.CONNECTED
    assert rig.station.rssi_dbm == -48
    assert rig.station.failure is FailureReason.NONE


@pytest.mark.req("PROV-WIFI")
def test_wrong_passphrase_is_detected_after_two_refused_handshakes_exactly() -> None:
    rig = Rig()
    rig.station.start(creds(password="not the passphrase"))
    assert rig.at(20 * S) is WifiState.FAILED
    # attempt 1 refused at 3.2 s, 1 s back-off, attempt 2 refused at 4.2 + 3.2 = 7.4 s
    assert rig.transitions() == [
        (0, WifiState.CONNECTING, FailureReason.NONE),
        (ms(3200), WifiState.RETRY_WAIT, FailureReason.WRONG_PASSPHRASE),
        (ms(4200), WifiState.CONNECTING, FailureReason.NONE),
        (ms(7400), WifiState.FAILED, FailureReason.WRONG_PASSPHRASE),
    ]
    assert (
        rig.station.failed_us
        == ms(7400)
        <= StationPolicy().detection_bound_us(FailureReason.WRONG_PASSPHRASE)
    )
    assert rig.radio.joins == 2  # type: ignore[attr-defined]


@pytest.mark.req("PROV-WIFI")
def test_missing_network_is_detected_after_three_scans_with_growing_back_off() -> None:
    rig = Rig()
    rig.station.start(creds(ssid="NotHere"))
    assert rig.at(60 * S) is WifiState.FAILED
    # 2.6 s scan, 1 s, 2.6 s, 2 s, 2.6 s
    assert [t for t, _, _ in rig.transitions()] == [
        0,
        2_600_000,
        3_600_000,
        6_200_000,
        8_200_000,
        10_800_000,
    ]
    assert rig.station.failure is FailureReason.NETWORK_NOT_FOUND
    assert rig.station.failed_us is not None
    assert rig.station.failed_us <= StationPolicy().detection_bound_us(
        FailureReason.NETWORK_NOT_FOUND
    )


class SilentRadio:
    """A radio whose joins never finish within the station's timeout."""

    def __init__(self) -> None:
        self.joins = 0

    def scan(self) -> list[object]:
        return []

    def join(self, ssid: str, passphrase: str) -> JoinResult:
        self.joins += 1
        return JoinResult(JoinOutcome.CONNECTED, 60 * S, -40)

    def link_rssi(self, ssid: str) -> int | None:
        return None


def test_attempts_the_radio_never_finishes_time_out_and_the_bound_is_exact() -> None:
    rig = Rig(SilentRadio())
    policy = rig.station.policy
    rig.station.start(creds())
    assert rig.at(10 * 60 * S) is WifiState.FAILED
    assert rig.station.failure is FailureReason.CONNECT_TIMEOUT
    # 5 attempts of 8 s with 1, 2, 4, 8 s between them: the policy's worst case
    assert rig.station.failed_us == 5 * 8 * S + (1 + 2 + 4 + 8) * S
    assert rig.station.failed_us == policy.detection_bound_us(FailureReason.CONNECT_TIMEOUT)
    assert rig.radio.joins == 5  # type: ignore[attr-defined]


def test_back_off_doubles_and_is_capped() -> None:
    policy = StationPolicy()
    assert [policy.backoff_us(n) for n in range(1, 7)] == [1 * S, 2 * S, 4 * S, 8 * S, 8 * S, 8 * S]
    assert policy.detection_bound_us(FailureReason.WRONG_PASSPHRASE) == 17 * S
    assert policy.detection_bound_us(FailureReason.NETWORK_NOT_FOUND) == 27 * S
    with pytest.raises(ValueError, match="auth_fail_limit"):
        StationPolicy(auth_fail_limit=0)
    with pytest.raises(ValueError, match="attempt_timeout_us"):
        StationPolicy(attempt_timeout_us=0)


def test_a_network_that_appears_during_the_retries_is_joined() -> None:
    radio = SimRadio([], EXACT)
    rig = Rig(radio)
    rig.station.start(creds())
    assert rig.at(ms(2600)) is WifiState.RETRY_WAIT
    radio.add(HOME)  # the router finished booting
    assert rig.at(ms(3600)) is WifiState.CONNECTING
    assert rig.at(ms(5400)) is WifiState.CONNECTED


def test_a_lost_link_is_retried_forever_once_it_worked() -> None:
    radio = SimRadio([HOME], EXACT)
    rig = Rig(radio)
    rig.station.start(creds())
    assert rig.at(ms(1800)) is WifiState.CONNECTED
    radio.add(SimAccessPoint("HomeNet", "correct horse battery", rssi_dbm=-70))
    rig.at(ms(2800))  # the 1 s link poll sees the new signal
    assert rig.station.rssi_dbm == -70
    radio.remove("HomeNet")
    assert rig.at(ms(3800)) is WifiState.CONNECTING  # beacons gone: reconnect at once
    assert rig.at(10 * 60 * S) is not WifiState.FAILED  # never gives up on a link that worked
    assert rig.station.state in (WifiState.CONNECTING, WifiState.RETRY_WAIT)
    events = rig.transitions()
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(events) if a[1] is WifiState.RETRY_WAIT]
    assert gaps and max(gaps) == 8 * S  # capped back-off
    radio.add(HOME)
    assert rig.at(10 * 60 * S + 12 * S) is WifiState.CONNECTED


def test_stop_cancels_everything_pending() -> None:
    rig = Rig()
    rig.station.start(creds())
    rig.station.stop()
    assert rig.station.state is WifiState.IDLE
    assert rig.at(30 * S) is WifiState.IDLE
    assert rig.scheduler.next_deadline_us() is None


def test_events_never_carry_the_passphrase() -> None:
    rig = Rig()
    rig.station.start(creds(password="super-secret-pass"))
    rig.at(30 * S)
    text = repr(rig.station.events) + repr(rig.station.credentials)
    assert "super-secret-pass" not in text


# -- where the credentials come from ---------------------------------------------------------


@pytest.mark.req("PROV-WIFI")
def test_nvs_credentials_win_over_build_time_options() -> None:
    settings = PersistedSettings(wifi_ssid="nvs-net", wifi_password="nvs-password")
    build = BuildTimeWifi("build-net", "build-password")
    chosen = select_credentials(settings, build)
    assert chosen == WifiCredentials("nvs-net", "nvs-password", CredentialSource.NVS)


@pytest.mark.req("PROV-WIFI")
def test_build_time_options_are_the_fallback() -> None:
    build = BuildTimeWifi.from_sdkconfig(
        {"CONFIG_WIFI_SSID": "build-net", "CONFIG_WIFI_PASSWORD": "build-password"}
    )
    chosen = select_credentials(PersistedSettings(), build)
    assert chosen == WifiCredentials("build-net", "build-password", CredentialSource.BUILD_TIME)
    assert "build-password" not in repr(build) + repr(chosen)
    # rig.sdkconfig.load_options spells them without CONFIG_
    assert BuildTimeWifi.from_sdkconfig({"WIFI_SSID": "x"}).ssid == "x"


def test_unusable_build_time_options_are_reported_not_used() -> None:
    problems: list[str] = []
    chosen = select_credentials(PersistedSettings(), BuildTimeWifi("net", "short"), problems)
    assert chosen is None
    assert problems and "CONFIG_WIFI_SSID" in problems[0] and "short" not in problems[0]
    assert select_credentials(PersistedSettings(), BuildTimeWifi()) is None


class ScriptedRadio:
    """Joins end as the script says (outcome, delay); the link lasts while ``link_up``."""

    def __init__(self, script: list[tuple[JoinOutcome, int]]) -> None:
        self.script = list(script)
        self.joins = 0
        self.link_up = True

    def scan(self) -> list[object]:
        return []

    def join(self, ssid: str, passphrase: str) -> JoinResult:
        self.joins += 1
        outcome, delay = self.script.pop(0) if self.script else (JoinOutcome.NO_AP_FOUND, S)
        return JoinResult(outcome, delay, -50 if outcome is JoinOutcome.CONNECTED else None)

    def link_rssi(self, ssid: str) -> int | None:
        return -50 if self.link_up else None


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(list(JoinOutcome)), st.integers(0, 12 * S)),
        min_size=1,
        max_size=8,
    )
)
def test_any_sequence_of_outcomes_keeps_the_policy(script: list[tuple[JoinOutcome, int]]) -> None:
    radio = ScriptedRadio(script)
    rig = Rig(radio)
    policy = rig.station.policy
    rig.station.start(creds())
    rig.at(5 * 60 * S)
    events = rig.transitions()
    connected = [t for t, state, _ in events if state is WifiState.CONNECTED]
    failed = [t for t, state, _ in events if state is WifiState.FAILED]
    assert len(failed) <= 1
    if connected:
        assert not failed or failed[0] < connected[0]
    if failed:
        assert failed[0] <= policy.detection_bound_us(FailureReason.CONNECT_TIMEOUT)
        assert radio.joins <= policy.max_attempts
        assert rig.station.state is WifiState.FAILED
    else:
        assert connected, "neither connected nor failed within 5 minutes"
    for (t0, s0, _), (t1, s1, _) in itertools.pairwise(events):
        if s0 is WifiState.CONNECTING:
            assert t1 - t0 <= policy.attempt_timeout_us  # no attempt outlives its timeout
        if s0 is WifiState.RETRY_WAIT:
            assert s1 is WifiState.CONNECTING
            assert t1 - t0 in {policy.backoff_us(n) for n in range(1, policy.max_attempts + 1)}
