"""Telemetry carries the Wi-Fi state, SSID and signal (a backward-compatible block after the
first layout), and no datagram ever carries the Wi-Fi password."""

from __future__ import annotations

import pytest

from firmware_ref.net import control_proto as cp
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.net.stack import NetStack
from firmware_ref.settings import MemorySettingsStore, PersistedSettings
from firmware_ref.wifi import WifiManager
from rig.sim.radio import RadioTiming, SimAccessPoint, SimRadio
from rig.sim.runner import SimRunner

PASSWORD = "correct horse battery"
MAC = bytes.fromhex("7CDFA1A2B3C4")


def telemetry(**wifi: object) -> cp.Telemetry:
    return cp.Telemetry(
        1, 0, cp.WireSafetyState.SAFETY_NORMAL, "ok", cp.TelemetryFlag.NONE, 0, 1.0,
        (0.0,) * 4, (0.0,) * 4, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, "", **wifi,  # type: ignore[arg-type]
    )  # fmt: skip


def test_wifi_block_round_trips() -> None:
    tele = telemetry(
        wifi_state=cp.WireWifiState.WIFI_CONNECTED, wifi_ssid="HomeNet é", wifi_rssi_dbm=-61
    )
    back = cp.decode(cp.encode(tele))
    assert isinstance(back, cp.Telemetry)
    assert (back.wifi_state, back.wifi_ssid, back.wifi_rssi_dbm) == (
        cp.WireWifiState.WIFI_CONNECTED,
        "HomeNet é",
        -61,
    )
    none = cp.decode(cp.encode(telemetry(wifi_state=cp.WireWifiState.WIFI_AP_MODE)))
    assert isinstance(none, cp.Telemetry) and none.wifi_rssi_dbm is None
    assert len(cp.encode(tele)) <= cp.MAX_DATAGRAM_SIZE


def test_a_first_layout_datagram_still_decodes_without_wifi() -> None:
    raw = cp.encode(telemetry(wifi_state=cp.WireWifiState.WIFI_CONNECTED, wifi_ssid="x"))
    legacy = raw[: cp.HEADER_SIZE + cp.TELEMETRY_BASE_BODY_SIZE]
    back = cp.decode(legacy)
    assert isinstance(back, cp.Telemetry)
    assert (back.wifi_state, back.wifi_ssid, back.wifi_rssi_dbm) == (
        cp.WireWifiState.WIFI_UNKNOWN,
        "",
        None,
    )


def test_malformed_wifi_blocks_are_refused() -> None:
    raw = bytearray(cp.encode(telemetry(wifi_state=cp.WireWifiState.WIFI_IDLE)))
    base = cp.HEADER_SIZE + cp.TELEMETRY_BASE_BODY_SIZE
    bad_state = bytearray(raw)
    bad_state[base] = 99
    with pytest.raises(cp.MalformedMessage, match="Wi-Fi state"):
        cp.decode(bytes(bad_state))
    bad_pad = bytearray(raw)
    bad_pad[base + 2] = 1
    with pytest.raises(cp.MalformedMessage, match="reserved"):
        cp.decode(bytes(bad_pad))
    with pytest.raises(cp.MalformedMessage):
        cp.decode(bytes(raw[:-1]))
    with pytest.raises(ValueError, match="RSSI"):
        cp.encode(telemetry(wifi_rssi_dbm=-128))


def decoded(stack: NetStack) -> cp.Telemetry:
    raw = stack.telemetry_payload(1)
    assert PASSWORD.encode() not in raw
    tele = cp.decode(raw)
    assert isinstance(tele, cp.Telemetry)
    return tele


@pytest.mark.req("PROV-WIFI")
def test_firmware_telemetry_follows_the_station_and_never_carries_the_password() -> None:
    store = MemorySettingsStore(PersistedSettings(wifi_ssid="HomeNet", wifi_password=PASSWORD))
    runner = SimRunner(settings_store=store)
    firmware = runner.boot()
    radio = SimRadio([SimAccessPoint("HomeNet", PASSWORD, rssi_dbm=-52)], RadioTiming(jitter_us=0))
    wifi = WifiManager(runner.scheduler, radio, store, MAC)
    firmware.attach_wifi(wifi)
    wifi.boot(store.load())
    stack = NetStack(runner.clock, FirmwareControlTarget(firmware), None)
    tele = decoded(stack)
    assert (tele.wifi_state, tele.wifi_ssid, tele.wifi_rssi_dbm) == (
        cp.WireWifiState.WIFI_CONNECTING,
        "HomeNet",
        None,
    )
    seen: list[bytes] = []
    for _ in range(40):  # 2 s of telemetry at 20 Hz
        runner.run_for_ms(50)
        seen.append(stack.telemetry_payload(1))
    assert all(PASSWORD.encode() not in d for d in seen)
    tele = decoded(stack)
    assert (tele.wifi_state, tele.wifi_ssid, tele.wifi_rssi_dbm) == (
        cp.WireWifiState.WIFI_CONNECTED,
        "HomeNet",
        -52,
    )
    radio.remove("HomeNet")
    runner.run_for_ms(1000)
    assert decoded(stack).wifi_state is cp.WireWifiState.WIFI_CONNECTING
    firmware.shutdown()
    assert wifi.station.state.value == "IDLE"


def test_ap_mode_telemetry_names_the_access_point() -> None:
    store = MemorySettingsStore()
    runner = SimRunner(settings_store=store)
    firmware = runner.boot()
    wifi = WifiManager(runner.scheduler, SimRadio(), store, MAC)
    firmware.attach_wifi(wifi)
    wifi.boot(store.load())
    tele = decoded(NetStack(runner.clock, FirmwareControlTarget(firmware), None))
    assert (tele.wifi_state, tele.wifi_ssid) == (
        cp.WireWifiState.WIFI_AP_MODE,
        "RobotPlatform_B3C4",
    )
    with pytest.raises(RuntimeError, match="already attached"):
        firmware.attach_wifi(wifi)
