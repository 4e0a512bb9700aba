"""The other two ways a board gets Wi-Fi credentials, end to end on a real ``rig emulate``:
``provision-keys --wifi-ssid/--wifi-password`` over the ROM port, and the build-time
CONFIG_WIFI_SSID / CONFIG_WIFI_PASSWORD of an sdkconfig."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from firmware_ref.net import control_proto as cp
from rig.target import SpawnedEmulator

BIN = Path(sys.executable).parent
PASSWORD = "correct horse battery"

pytestmark = pytest.mark.slow


def aps_file(tmp_path: Path) -> Path:
    path = tmp_path / "aps.json"
    path.write_text(json.dumps([{"ssid": "HomeNet", "passphrase": PASSWORD, "rssi_dbm": -57}]))
    return path


def wifi(emu: SpawnedEmulator) -> dict[str, Any]:
    status: dict[str, Any] = emu.bench().call("wifi_status")
    return status


@pytest.mark.req("PROV-WIFI")
def test_provision_keys_wifi_credentials_make_the_board_join(tmp_path: Path) -> None:
    emu = SpawnedEmulator.start(
        tmp_path / "board", clock="stepped", extra_args=["--wifi-aps", str(aps_file(tmp_path))]
    )
    try:
        assert wifi(emu)["state"] == "AP_MODE"  # first boot: nothing anywhere
        assert emu.info.rom is not None
        prov = subprocess.run(
            [str(BIN / "provision-keys"), "--port", emu.info.rom,
             "--credentials-out", str(tmp_path / "creds.json"),
             "--wifi-ssid", "HomeNet", "--wifi-password-file", str(_secret(tmp_path))],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert prov.returncode == 0, prov.stdout + prov.stderr
        assert PASSWORD not in prov.stdout + prov.stderr
        for _ in range(600):  # the board reboots once esptool lets go of the port (<= 30 s)
            status = wifi(emu)
            if status.get("boots", 0) >= 2:
                break
            time.sleep(0.05)
        assert status["state"] == "CONNECTING" and status["source"] == "nvs"
        emu.wait(2000)  # 1.8 s join, +-150 ms of the radio's seeded jitter
        status = wifi(emu)
        assert (status["state"], status["ssid"], status["rssi_dbm"]) == (
            "CONNECTED",
            "HomeNet",
            -57,
        )
    finally:
        emu.close()


def _secret(tmp_path: Path) -> Path:
    path = tmp_path / "wifi-pass.txt"
    path.write_text(PASSWORD + "\n")
    return path


@pytest.mark.req("PROV-WIFI")
def test_build_time_options_connect_and_nvs_would_win(tmp_path: Path) -> None:
    sdkconfig = tmp_path / "sdkconfig"
    sdkconfig.write_text(f'CONFIG_WIFI_SSID="HomeNet"\nCONFIG_WIFI_PASSWORD="{PASSWORD}"\n')
    emu = SpawnedEmulator.start(
        tmp_path / "board",
        clock="stepped",
        extra_args=["--wifi-aps", str(aps_file(tmp_path)), "--sdkconfig", str(sdkconfig)],
    )
    try:
        status = wifi(emu)
        assert (status["state"], status["source"]) == ("CONNECTING", "build_time")
        emu.wait(2000)  # 1.8 s join, +-150 ms of the radio's seeded jitter
        assert wifi(emu)["state"] == "CONNECTED"
        assert "portal" in emu.info.extra and emu.info.extra["ap_ssid"].startswith("RobotPlatform_")
    finally:
        emu.close()


def test_wrong_build_time_passphrase_falls_back_to_the_portal(tmp_path: Path) -> None:
    sdkconfig = tmp_path / "sdkconfig"
    sdkconfig.write_text('CONFIG_WIFI_SSID="HomeNet"\nCONFIG_WIFI_PASSWORD="wrong-passphrase"\n')
    emu = SpawnedEmulator.start(
        tmp_path / "board",
        clock="stepped",
        extra_args=["--wifi-aps", str(aps_file(tmp_path)), "--sdkconfig", str(sdkconfig)],
    )
    try:
        emu.wait(7400 + 300)  # two refused handshakes, the radio's jitter included
        status = wifi(emu)
        assert (status["state"], status["failure"]) == ("AP_MODE", "wrong_passphrase")
        decoded = cp.decode(emu_telemetry(emu))
        assert isinstance(decoded, cp.Telemetry)
        assert decoded.wifi_state is cp.WireWifiState.WIFI_AP_MODE
    finally:
        emu.close()


def emu_telemetry(emu: SpawnedEmulator) -> bytes:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", emu.info.telemetry_port))
        sock.settimeout(5)
        emu.wait(100)
        data = sock.recv(2048)
    assert PASSWORD.encode() not in data and b"wrong-passphrase" not in data
    return data
