"""PROV-PSK, PROV-WIFI, PROV-OPS on a fresh emulator with the real provision-keys (esptool over
the emulated ROM loader): identity from the eFuse MAC, key length and randomness, NVS layout
read back from the board, rotation, operator allow-list, Wi-Fi credentials."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from firmware_ref.net.control_proto import ReplyFlag, ResultCode
from rig.links.dtls_client import DtlsControlClient, DtlsLinkError, load_credentials
from rig.pytest_plugin import provision_emulator

TOOL = str(Path(sys.executable).parent / "provision-keys")
WIFI_PASSWORD = "bench-wifi-secret-77"



def _inspect(emu: Any) -> dict[str, Any]:
    out = subprocess.run([TOOL, "inspect", "--json", emu.info.rom], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    _wait_booted(emu)  # the board reboots once esptool lets go of the port
    doc: dict[str, Any] = json.loads(out.stdout)
    return doc


BOOT_DEADLINE_S = 60.0  # wall time: the reboot after esptool runs on the emulator's threads


def _wait_booted(emu: Any) -> None:
    import time

    deadline = time.monotonic() + BOOT_DEADLINE_S
    while True:
        gt = emu.ground_truth()
        if not gt["download_mode"] and gt["safety"] is not None:
            break
        assert time.monotonic() < deadline, f"the board did not boot within {BOOT_DEADLINE_S} s"
        time.sleep(0.02)
    emu.wait(300)


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
def test_provisioned_identity_key_and_allowlist(fresh_emulator: Any, tmp_path: Path,
                                                measure: Any) -> None:
    emu = fresh_emulator
    creds_path = tmp_path / "creds.json"
    took = provision_emulator(emu, creds_path, ("alice", "bob"))
    measure("provision-keys on the emulator (wall)", took * 1000, None, "ms")
    _wait_booted(emu)
    creds = load_credentials(creds_path)
    robot = creds.choose(role="robot")
    assert robot.identity == "robot-" + emu.info.mac.replace(":", "").upper()
    keys = [c.key for c in creds.identities]
    assert all(len(k) >= 16 for k in keys) and len(set(keys)) == len(keys)
    nvs = _inspect(emu)
    assert "dtls_psk" in nvs["security"]
    # PROV-OPS: the allow-list entry itself, naming exactly the provisioned operators (the
    # operators' PSKs alone would let any authenticated identity claim)
    allow = nvs.get("operators", {}).get("allowlist")
    assert allow is not None, "operators/allowlist missing from NVS"
    assert allow["type"] == "string"
    assert sorted(str(allow["value"]).split("\n")) == ["op-alice", "op-bob"], allow
    # the board enforces it: the robot's own identity authenticates but is not an operator,
    # asked first while authority is free (so NOT_AUTHORITY cannot stand in for it) ...
    with DtlsControlClient.from_credentials(creds, role="robot", host="127.0.0.1",
                                            port=emu.info.dtls_port) as robot_client:
        robot_client.connect()
        assert robot_client.velocity(0.2).result == ResultCode.NOT_OPERATOR
    # ... while a listed operator claims authority
    with DtlsControlClient.from_credentials(creds, identity="op-bob", host="127.0.0.1",
                                            port=emu.info.dtls_port) as bob:
        bob.connect()
        reply = bob.velocity(0.2)
        assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY


@pytest.mark.req("PROV-PSK")
def test_rotation_replaces_only_the_robot_key(fresh_emulator: Any, tmp_path: Path) -> None:
    emu = fresh_emulator
    first = tmp_path / "first.json"
    provision_emulator(emu, first, ("alice",))
    _wait_booted(emu)
    second = tmp_path / "second.json"
    out = subprocess.run([TOOL, "--port", emu.info.rom, "--rotate", "--credentials-out",
                          str(second), "-q"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    _wait_booted(emu)
    old, new = load_credentials(first), load_credentials(second)
    assert old.choose(role="robot").key != new.choose(role="robot").key
    assert old.choose("op-alice").key == new.choose("op-alice").key
    stale = DtlsControlClient.from_credentials(old, role="robot", host="127.0.0.1",
                                               port=emu.info.dtls_port, timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            stale.connect()
    finally:
        stale.close()
    with DtlsControlClient.from_credentials(new, role="robot", host="127.0.0.1",
                                            port=emu.info.dtls_port) as fresh:
        fresh.connect()
        assert fresh.ping(1).token == 1


@pytest.mark.req("PROV-PSK")
def test_too_short_keys_are_refused_and_the_board_untouched(fresh_emulator: Any,
                                                           tmp_path: Path) -> None:
    for short in ("8", "15"):  # 15: one byte under the 16-byte minimum
        out = subprocess.run([TOOL, "--port", fresh_emulator.info.rom, "--key-bytes", short,
                              "--credentials-out", str(tmp_path / "c.json")],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode != 0 and "16" in out.stderr, (short, out.stderr[-300:])
        assert not (tmp_path / "c.json").exists()
        assert fresh_emulator.actions.hello()["provisioned"] is False


@pytest.mark.req("PROV-WIFI")
def test_wifi_credentials_land_in_the_wifi_namespace_and_never_in_output(
    fresh_emulator: Any, tmp_path: Path
) -> None:
    emu = fresh_emulator
    out = subprocess.run([TOOL, "--port", emu.info.rom, "--wifi-ssid", "BenchNet",
                          "--credentials-out", str(tmp_path / "c.json")],
                         capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ,
                              "PROVISION_KEYS_WIFI_PASSWORD": WIFI_PASSWORD})
    assert out.returncode == 0, out.stderr
    assert WIFI_PASSWORD not in out.stdout + out.stderr
    _wait_booted(emu)
    nvs = _inspect(emu)
    assert "wifi" in nvs and "BenchNet" in json.dumps(nvs["wifi"])
    assert WIFI_PASSWORD not in json.dumps(nvs)  # redacted without --show-secrets


def _http(url: str, data: bytes | None = None) -> tuple[int, str]:
    """(status, body) of one request to the portal, as a phone's browser would make it."""
    req = urllib.request.Request(url, data=data, method="POST" if data is not None else "GET")
    if data is not None:
        req.add_header("Content-Type", "application/x-www-form-urlencoded")
        scheme, _, authority = url.split("/", 3)[:3]
        req.add_header("Origin", f"{scheme}//{authority}")  # a browser names the form's page
    try:
        with urllib.request.urlopen(req, timeout=5) as rsp:
            return int(rsp.status), rsp.read().decode("utf-8")
    except urllib.error.HTTPError as exc:
        return int(exc.code), exc.read().decode("utf-8", "replace")


def _wifi(emu: Any) -> dict[str, Any]:
    status: dict[str, Any] = emu.bench().call("wifi_status")
    return status


PORTAL_APS = (
    {"ssid": "BenchHome", "passphrase": WIFI_PASSWORD, "rssi_dbm": -48},
    {"ssid": "Neighbour <5G>", "passphrase": "not-ours-at-all", "rssi_dbm": -71},
)


@pytest.mark.req("PROV-WIFI")
def test_first_boot_without_credentials_opens_the_captive_portal_ap(fresh_emulator: Any,
                                                                   tmp_path: Path) -> None:
    emu = fresh_emulator
    for ap in PORTAL_APS:
        emu.bench().call("wifi_ap_set", **ap)
    # the networks are on the air before this boot's AP-mode scan (the portal lists what it
    # heard; it rescans every 15 s)
    emu.actions.power_cycle()
    _wait_booted(emu)
    suffix = emu.info.mac.replace(":", "")[-4:].upper()
    ap_ssid = f"RobotPlatform_{suffix}"
    assert emu.info.extra["ap_ssid"] == ap_ssid  # the ready line
    wifi = _wifi(emu)
    assert wifi["state"] == "AP_MODE" and wifi["ap_ssid"] == ap_ssid, wifi
    portal = str(emu.info.extra["portal"])
    status, page = _http(portal)
    assert status == 200, page[:300]
    # every simulated network in range, names HTML-escaped, each a link that fills the form
    assert "BenchHome" in page and "?ssid=BenchHome" in page
    assert "Neighbour &lt;5G&gt;" in page and "Neighbour <5G>" not in page
    status, page = _http(portal + "generate_204")  # a phone's probe lands on the portal
    assert status == 200 and "BenchHome" in page
    # valid credentials: saved, the board restarts 1 s later into station mode and joins
    form = urllib.parse.urlencode({"ssid": "BenchHome", "password": WIFI_PASSWORD}).encode()
    status, page = _http(portal + "connect", form)
    assert status == 200 and "restarting" in page.lower(), page[:300]
    assert WIFI_PASSWORD not in page
    boots = int(wifi["boots"])
    for _ in range(40):  # restart after 1 s, join after ~1.8 s: 4 s of board time at most
        emu.wait(100)
        wifi = _wifi(emu)
        if wifi["state"] == "CONNECTED":
            break
    assert wifi["state"] == "CONNECTED" and wifi["ssid"] == "BenchHome", wifi
    assert int(wifi["boots"]) == boots + 1 and wifi["source"] is not None
    assert WIFI_PASSWORD not in json.dumps(wifi)
    # station mode: the access point is down, nobody can reach the portal any more
    with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
        _http(portal)


@pytest.mark.req("PROV-PSK")
def test_unprovisioned_board_serves_no_dtls_at_all(fresh_emulator: Any) -> None:
    counters = fresh_emulator.actions.counters()["net"]
    assert fresh_emulator.actions.hello()["provisioned"] is False
    assert counters.get("dtls.sessions", 0) == 0


# -- the target's own provisioning (a board too) -----------------------------------------------

@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
def test_the_targets_provisioned_identities_are_what_the_board_enforces(
    board: Any, credentials: Any
) -> None:
    """What this run's target was provisioned with (its credentials file) is what the board
    enforces over its own DTLS channel: the robot's identity from its MAC, strong distinct
    keys, the robot's identity authenticating but not an operator, each listed operator
    claiming authority in turn."""
    if not board.info.mac:
        pytest.skip("needs the board's MAC in the target (mac=...) to check the robot identity")
    robot = credentials.choose(role="robot")
    assert robot.identity == "robot-" + board.info.mac.replace(":", "").upper()
    keys = [c.key for c in credentials.identities]
    assert all(len(k) >= 16 for k in keys) and len(set(keys)) == len(keys)
    with board.dtls_client(credentials, role="robot") as robot_client:
        robot_client.connect()
        # asked first while authority is free, so NOT_AUTHORITY cannot stand in for it
        assert robot_client.velocity(0.2).result == ResultCode.NOT_OPERATOR
    operators = [c for c in credentials.identities if c.role == "operator"]
    assert {c.identity for c in operators} >= {"op-alice", "op-bob"}
    for op in operators:
        with board.dtls_client(credentials, identity=op.identity) as client:
            client.connect()
            reply = client.velocity(0.0)
            assert reply.result == ResultCode.ACCEPTED, (op.identity, reply.result)
            assert reply.flags & ReplyFlag.HOLDS_AUTHORITY
            assert client.release().result == ResultCode.ACCEPTED
