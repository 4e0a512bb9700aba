"""The firmware's Wi-Fi task: AP on first boot or failed credentials, the portal's hand-off to
NVS (completely or not at all) and the restart, on a stepped clock."""

from __future__ import annotations

from urllib.parse import quote

import pytest

from firmware_ref.hal import SteppedClock, ms
from firmware_ref.nvs import Nvs, NvsNoSpace
from firmware_ref.nvs.format import ItemType
from firmware_ref.nvs.image import BufferFlash, build_image
from firmware_ref.nvs.settings_store import NvsSettingsStore, SettingsPersistError
from firmware_ref.scheduler import Scheduler, advance_to
from firmware_ref.settings import MemorySettingsStore, PersistedSettings
from firmware_ref.wifi import (
    RESTART_DELAY_US,
    BuildTimeWifi,
    CredentialSource,
    FailureReason,
    WifiManager,
    WifiState,
    ap_ssid_for,
)
from firmware_ref.wifi.manager import AP_RETRY_PERIOD_US
from firmware_ref.wifi.portal import HttpRequest
from rig.sim.radio import RadioTiming, SimAccessPoint, SimRadio

S = 1_000_000
MAC = bytes.fromhex("7CDFA1A2B3C4")
HOME = SimAccessPoint("HomeNet", "correct horse battery", rssi_dbm=-48)


class Board:
    def __init__(self, store: object, build: BuildTimeWifi | None = None) -> None:
        self.clock = SteppedClock()
        self.scheduler = Scheduler(self.clock)
        self.radio = SimRadio(
            [HOME, SimAccessPoint("Neighbour", "whatever123", -75)], RadioTiming(jitter_us=0)
        )
        self.store = store
        self.restarts: list[int] = []
        self.wifi = WifiManager(
            self.scheduler,
            self.radio,
            store,
            MAC,
            build,  # type: ignore[arg-type]
            restart=lambda: self.restarts.append(self.clock.now_us()),
        )

    def boot(self) -> None:
        self.wifi.boot(self.store.load())  # type: ignore[attr-defined]

    def at(self, t_us: int) -> WifiState:
        advance_to(self.clock, self.scheduler, t_us)
        return self.wifi.state


def submit(wifi: WifiManager, ssid: str, password: str) -> int:
    body = f"ssid={quote(ssid)}&password={quote(password)}".encode()
    req = HttpRequest(
        "POST",
        "/connect",
        "/connect",
        "",
        (1, 1),
        (
            ("host", "192.168.4.1"),
            ("content-type", "application/x-www-form-urlencoded"),
            ("origin", "http://192.168.4.1"),  # the form's own POST
        ),
        body,
    )
    resp = wifi.http_request(req)
    assert resp is not None
    return resp.status


def test_ap_ssid_is_the_last_two_mac_bytes_in_upper_case_hex() -> None:
    assert ap_ssid_for(MAC) == "RobotPlatform_B3C4"
    assert ap_ssid_for(bytes.fromhex("aabbccddeeff")) == "RobotPlatform_EEFF"
    with pytest.raises(ValueError):
        ap_ssid_for(b"\x01")


@pytest.mark.req("PROV-WIFI")
def test_first_boot_without_credentials_opens_the_portal_at_once() -> None:
    board = Board(MemorySettingsStore())
    board.boot()
    assert board.wifi.state is WifiState.AP_MODE
    status = board.wifi.status()
    assert (status.ssid, status.failure, status.source) == (
        "RobotPlatform_B3C4",
        FailureReason.NO_CREDENTIALS,
        None,
    )
    assert [n.ssid for n in board.wifi.scan_results] == ["HomeNet", "Neighbour"]
    assert board.wifi.dns_datagram(b"\x00" * 3) is None


@pytest.mark.req("PROV-WIFI")
def test_portal_credentials_reach_nvs_and_restart_after_the_delay() -> None:
    store = NvsSettingsStore(Nvs(BufferFlash(0x3000)))
    board = Board(store)
    board.boot()
    board.at(5 * S)
    assert submit(board.wifi, "HomeNet", "correct horse battery") == 200
    loaded = store.load()
    assert (loaded.wifi_ssid, loaded.wifi_password) == ("HomeNet", "correct horse battery")
    board.at(5 * S + RESTART_DELAY_US - 1)
    assert board.restarts == []
    board.at(5 * S + RESTART_DELAY_US)
    assert board.restarts == [5 * S + RESTART_DELAY_US]
    # the next boot joins with them, from NVS
    after = Board(store)
    after.boot()
    assert after.at(ms(1800)) is WifiState.CONNECTED
    assert after.wifi.status().source is CredentialSource.NVS
    assert after.wifi.status().rssi_dbm == -48
    assert after.wifi.http_request(HttpRequest("GET", "/", "/", "", (1, 1), ())) is None


@pytest.mark.req("PROV-WIFI")
def test_wrong_credentials_after_the_restart_bring_the_portal_back() -> None:
    store = MemorySettingsStore(PersistedSettings(wifi_ssid="HomeNet", wifi_password="wrong-one!"))
    board = Board(store)
    board.boot()
    assert board.at(ms(7400) - 1) is not WifiState.AP_MODE
    assert board.at(ms(7400)) is WifiState.AP_MODE
    page = board.wifi.http_request(HttpRequest("GET", "/", "/", "", (1, 1), ()))
    assert page is not None
    text = page.to_bytes().decode()
    assert "Could not join <b>HomeNet</b>: the passphrase was refused" in text
    assert "wrong-one!" not in text


@pytest.mark.req("PROV-WIFI")
def test_build_time_options_connect_when_nvs_has_none() -> None:
    board = Board(MemorySettingsStore(), BuildTimeWifi("HomeNet", "correct horse battery"))
    board.boot()
    assert board.at(ms(1800)) is WifiState.CONNECTED
    assert board.wifi.status().source is CredentialSource.BUILD_TIME


def test_shutdown_stops_every_timer() -> None:
    board = Board(MemorySettingsStore())
    board.boot()
    submit(board.wifi, "HomeNet", "correct horse battery")
    board.wifi.shutdown()
    board.at(60 * S)
    assert board.restarts == []
    assert board.scheduler.next_deadline_us() is None


class FailingNvs(Nvs):
    """NVS whose write of one key fails (full partition, or a flash error), once or always."""

    def __init__(self, flash: BufferFlash, failing: set[str]) -> None:
        super().__init__(flash)
        self.failing = failing

    def set(self, namespace: str, key: str, itype: ItemType | str, value: object) -> None:  # type: ignore[override]
        if key in self.failing:
            raise NvsNoSpace(f"no room for {namespace}/{key}")
        super().set(namespace, key, itype, value)  # type: ignore[arg-type]


def old_pair_image() -> BufferFlash:
    return BufferFlash(
        build_image(
            {"wifi": {"ssid": ("string", "OldNet"), "password": ("string", "old-passphrase")}},
            0x3000,
        )
    )


@pytest.mark.req("PROV-WIFI")
def test_a_failed_password_write_puts_the_old_ssid_back() -> None:
    nvs = FailingNvs(old_pair_image(), {"password"})
    store = NvsSettingsStore(nvs)
    with pytest.raises(SettingsPersistError):
        store.save_wifi("NewNet", "new-passphrase")
    loaded = store.load()
    assert (loaded.wifi_ssid, loaded.wifi_password) == ("OldNet", "old-passphrase")


def test_a_failed_first_write_into_empty_nvs_leaves_no_credential() -> None:
    nvs = FailingNvs(BufferFlash(0x3000), {"password"})
    store = NvsSettingsStore(nvs)
    with pytest.raises(SettingsPersistError):
        store.save_wifi("NewNet", "new-passphrase")
    assert nvs.entries("wifi") == [] or all(e.key != "ssid" for e in nvs.entries("wifi"))
    assert store.load().wifi_ssid is None


@pytest.mark.req("PROV-WIFI")
def test_the_portal_reports_a_failed_save_and_keeps_the_old_pair() -> None:
    nvs = FailingNvs(old_pair_image(), {"password"})
    store = NvsSettingsStore(nvs)
    board = Board(MemorySettingsStore())  # portal up (no credentials in this store)
    board.wifi.store = store
    board.boot()
    assert submit(board.wifi, "NewNet", "new-passphrase") == 500
    loaded = store.load()
    assert (loaded.wifi_ssid, loaded.wifi_password) == ("OldNet", "old-passphrase")
    board.at(60 * S)
    assert board.restarts == []


@pytest.mark.req("PROV-WIFI")
def test_a_network_that_was_off_at_boot_is_joined_later_from_ap_mode() -> None:
    store = MemorySettingsStore(PersistedSettings(wifi_ssid="LateNet", wifi_password="late-pass-1"))
    board = Board(store)
    board.boot()
    assert board.at(ms(10_800)) is WifiState.AP_MODE  # three scans found nothing
    board.radio.add(SimAccessPoint("LateNet", "late-pass-1", rssi_dbm=-66))  # router boots
    assert board.at(ms(10_800) + AP_RETRY_PERIOD_US - 1) is WifiState.AP_MODE
    assert board.at(ms(10_800) + AP_RETRY_PERIOD_US + ms(1800)) is WifiState.CONNECTED
    assert board.wifi.status().rssi_dbm == -66
    assert board.wifi.http_request(HttpRequest("GET", "/", "/", "", (1, 1), ())) is None
    joins = board.radio.joins
    board.at(10 * 60 * S)
    assert board.radio.joins == joins  # no more probes once joined
    assert board.wifi.state is WifiState.CONNECTED


def test_a_refused_passphrase_is_not_retried_in_ap_mode() -> None:
    store = MemorySettingsStore(PersistedSettings(wifi_ssid="HomeNet", wifi_password="wrong-one!"))
    board = Board(store)
    board.boot()
    board.at(10 * 60 * S)
    assert board.wifi.state is WifiState.AP_MODE and board.radio.joins == 2


def test_failed_probes_keep_the_portal_up_and_a_pending_restart_stops_them() -> None:
    store = MemorySettingsStore(PersistedSettings(wifi_ssid="Gone", wifi_password="gone-pass-1"))
    board = Board(store)
    board.boot()
    board.at(ms(10_800) + 3 * AP_RETRY_PERIOD_US + 5 * S)
    assert board.wifi.state is WifiState.AP_MODE and board.radio.joins == 3 + 3
    assert submit(board.wifi, "HomeNet", "correct horse battery") == 200
    board.at(ms(10_800) + 4 * AP_RETRY_PERIOD_US + 5 * S)
    assert board.radio.joins == 6  # the probe after the save was skipped
