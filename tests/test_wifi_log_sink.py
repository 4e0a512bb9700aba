"""The Wi-Fi task's log lines go to the sink its host injects (the firmware port has no
``logging``), and they name networks, never passwords."""

from __future__ import annotations

from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from firmware_ref.settings import MemorySettingsStore, PersistedSettings
from firmware_ref.wifi import BuildTimeWifi, WifiManager
from rig.sim.radio import RadioTiming, SimAccessPoint, SimRadio

MAC = bytes.fromhex("7CDFA1A2B3C4")
PASSWORD = "correct horse battery"


def test_log_lines_reach_the_injected_sink_without_the_password() -> None:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    radio = SimRadio([SimAccessPoint("HomeNet", "other pass 1", -48)], RadioTiming(jitter_us=0))
    lines: list[tuple[str, str]] = []
    store = MemorySettingsStore()
    wifi = WifiManager(
        scheduler,
        radio,
        store,
        MAC,
        BuildTimeWifi("HomeNet", PASSWORD),
        log=lambda level, line: lines.append((level, line)),
    )
    wifi.boot(PersistedSettings())
    advance_to(clock, scheduler, 120_000_000)  # the refused passphrase ends in AP mode
    assert ("I", "wifi: joining 'HomeNet' (credentials from build_time)") in lines
    assert ("W", "wifi: access point RobotPlatform_B3C4 up, captive portal serving") in lines
    assert all(level in ("I", "W") for level, _ in lines)
    assert not any(PASSWORD in line for _, line in lines)
