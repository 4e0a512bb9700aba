"""PROV-PSK, PROV-WIFI, PROV-OPS on a fresh board with the real provision-keys (esptool over
its ROM port): identity from the eFuse MAC, key length and randomness, NVS layout read back
from the board, rotation, operator allow-list, Wi-Fi credentials.

``fresh_board`` is an emulator of the test's own with ``--rig-target emu``, and on any other
target with a ROM port that target with its NVS erased for the test and restored after it.
Every observation is one a bench has: the board's DTLS replies (a handshake answered or not),
its NVS read back through the ROM port (``provision-keys inspect``), the tool's own output.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from firmware_ref.net.control_proto import ReplyFlag, ResultCode
from rig.links.dtls_client import DtlsLinkError, DtlsTimeout, load_credentials
from rig.pytest_plugin.rom import RESET_ARGS, inspect_nvs, wait_booted

TOOL = str(Path(sys.executable).parent / "provision-keys")
WIFI_PASSWORD = "bench-wifi-secret-77"
# wall time a freshly booted board (or a busy host) may take to answer its first handshake
HANDSHAKE_DEADLINE_S = 30.0


def _provision_keys(board: Any, out: Path, *args: str,
                    env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """The real provision-keys through the board's ROM port (reset into the ROM loader,
    reset after: the board boots into what it wrote); the board's DTLS address recorded."""
    cmd = [TOOL, "--port", board.info.rom, *RESET_ARGS, "--host", board.info.host,
           "--dtls-port", str(board.info.dtls_port), "--credentials-out", str(out), "--force",
           *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)


def _provision(board: Any, out: Path, *args: str, env: dict[str, str] | None = None
               ) -> subprocess.CompletedProcess[str]:
    done = _provision_keys(board, out, *args, env=env)
    wait_booted(board)  # the board reboots once esptool lets go of the port
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def _connected(board: Any, creds: Any, **who: Any) -> Any:
    """A DTLS client with ``creds`` connected to the board, retried while it boots."""
    deadline = time.monotonic() + HANDSHAKE_DEADLINE_S
    while True:
        client = board.dtls_client(creds, timeout_s=3.0, **who)
        try:
            client.connect()
            return client
        except DtlsTimeout:
            client.close()
            if time.monotonic() > deadline:
                raise


def _refused(board: Any, creds: Any, **who: Any) -> bool:
    """Whether a handshake with ``creds`` fails (no reply, or refused)."""
    client = board.dtls_client(creds, timeout_s=1.5, **who)
    try:
        client.connect()
    except DtlsLinkError:
        return True
    finally:
        client.close()
    return False


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
def test_provisioned_identity_key_and_allowlist(fresh_board: Any, tmp_path: Path,
                                                measure: Any) -> None:
    board = fresh_board
    creds_path = tmp_path / "creds.json"
    start = time.monotonic()
    _provision(board, creds_path, "--operator", "alice", "--operator", "bob", "-q")
    measure("provision-keys through the ROM port (wall, with the reboot)",
            (time.monotonic() - start) * 1000, None, "ms")
    creds = load_credentials(creds_path)
    robot = creds.choose(role="robot")
    assert robot.identity == "robot-" + board.info.mac.replace(":", "").upper()
    keys = [c.key for c in creds.identities]
    assert all(len(k) >= 16 for k in keys) and len(set(keys)) == len(keys)
    nvs = inspect_nvs(board)
    assert "dtls_psk" in nvs["security"]
    # PROV-OPS: the allow-list entry itself, naming exactly the provisioned operators (the
    # operators' PSKs alone would let any authenticated identity claim)
    allow = nvs.get("operators", {}).get("allowlist")
    assert allow is not None, "operators/allowlist missing from NVS"
    assert allow["type"] == "string"
    assert sorted(str(allow["value"]).split("\n")) == ["op-alice", "op-bob"], allow
    # the board enforces it: the robot's own identity authenticates but is not an operator,
    # asked first while authority is free (so NOT_AUTHORITY cannot stand in for it) ...
    with _connected(board, creds, role="robot") as robot_client:
        assert robot_client.velocity(0.2).result == ResultCode.NOT_OPERATOR
    # ... while a listed operator claims authority
    with _connected(board, creds, identity="op-bob") as bob:
        reply = bob.velocity(0.2)
        assert reply.result == ResultCode.ACCEPTED and reply.flags & ReplyFlag.HOLDS_AUTHORITY
        assert bob.velocity(0.0).result == ResultCode.ACCEPTED
        bob.release()


@pytest.mark.req("PROV-PSK")
def test_rotation_replaces_only_the_robot_key(fresh_board: Any, tmp_path: Path) -> None:
    board = fresh_board
    first = tmp_path / "first.json"
    _provision(board, first, "--operator", "alice", "-q")
    second = tmp_path / "second.json"
    _provision(board, second, "--rotate", "-q")
    old, new = load_credentials(first), load_credentials(second)
    assert old.choose(role="robot").key != new.choose(role="robot").key
    assert old.choose("op-alice").key == new.choose("op-alice").key
    with _connected(board, new, role="robot") as fresh:
        assert fresh.ping(1).token == 1
    assert _refused(board, old, role="robot"), "the rotated-out robot key still authenticates"


@pytest.mark.req("PROV-PSK")
def test_too_short_keys_are_refused_and_the_board_untouched(fresh_board: Any,
                                                           tmp_path: Path) -> None:
    for short in ("8", "15"):  # 15: one byte under the 16-byte minimum
        out = _provision_keys(fresh_board, tmp_path / "c.json", "--key-bytes", short)
        assert out.returncode != 0 and "16" in out.stderr, (short, out.stderr[-300:])
        assert not (tmp_path / "c.json").exists()
    # refused before the port was opened: the board's NVS, read back, is still blank
    assert inspect_nvs(fresh_board) == {}


@pytest.mark.req("PROV-WIFI")
def test_wifi_credentials_land_in_the_wifi_namespace_and_never_in_output(
    fresh_board: Any, tmp_path: Path
) -> None:
    board = fresh_board
    out = _provision(board, tmp_path / "c.json", "--wifi-ssid", "BenchNet",
                     env={**os.environ, "PROVISION_KEYS_WIFI_PASSWORD": WIFI_PASSWORD})
    assert WIFI_PASSWORD not in out.stdout + out.stderr
    nvs = inspect_nvs(board)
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
# simulated_radio: the portal test puts access points on the air and reads the board's Wi-Fi
# state; the bench host has no test access point, no scan and no Wi-Fi client to reach the
# board's portal, so a bench cannot see any of it
@pytest.mark.needs("simulated_radio")
def test_first_boot_without_credentials_opens_the_captive_portal_ap(fresh_board: Any,
                                                                   tmp_path: Path) -> None:
    emu = fresh_board
    for ap in PORTAL_APS:
        emu.bench().call("wifi_ap_set", **ap)
    # the networks are on the air before this boot's AP-mode scan (the portal lists what it
    # heard; it rescans every 15 s)
    emu.actions.power_cycle()
    wait_booted(emu)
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
def test_unprovisioned_board_serves_no_dtls_at_all(fresh_board: Any, credentials: Any) -> None:
    # the run's own keys (on a board: the keys this very board held until its NVS was erased)
    # get no session from it, for the robot's identity and an operator's alike
    assert _refused(fresh_board, credentials, role="robot")
    assert _refused(fresh_board, credentials, identity="op-alice")
    assert inspect_nvs(fresh_board) == {}  # nothing in its NVS to serve DTLS with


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
