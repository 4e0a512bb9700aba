"""`rig emulate` as a process: the ready-line contract, signals, side-by-side emulators, bad
input, the real esptool and provision-keys against it, and the real `rig send` over DTLS."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from rig.target import READY_KEYS, SpawnedEmulator

RIG = [sys.executable, "-m", "rig"]
BIN = Path(sys.executable).parent


def _spawn(state_dir: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*RIG, "emulate", "--state-dir", str(state_dir), "--port-base", "0", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )


def _ready(proc: subprocess.Popen[str]) -> dict[str, object]:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, f"no ready line; stderr: {proc.stderr.read() if proc.stderr else ''}"
    data = json.loads(line)
    assert isinstance(data, dict)
    return data


def _udp_port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ready_line_has_every_key_with_live_ports_and_a_signal_exits_0(
    tmp_path: Path, sig: signal.Signals
) -> None:
    proc = _spawn(tmp_path, "--clock", "real")
    try:
        ready = _ready(proc)
        assert set(READY_KEYS) <= set(ready)
        assert {"host", "clock", "provisioned", "firmware_version"} <= set(ready)
        assert ready["clock"] == "real" and ready["provisioned"] is False
        assert Path(str(ready["uart"])).exists()
        assert str(ready["rom"]).startswith("socket://127.0.0.1:")
        for key in ("dtls_port", "command_port"):
            assert _udp_port_taken(int(str(ready[key])))  # bound by the emulator
        # the board sends telemetry to telemetry_port: a listener there receives it
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
            listener.bind(("127.0.0.1", int(str(ready["telemetry_port"]))))
            listener.settimeout(3)
            assert listener.recv(2048)
        for key in ("control",):
            host, _, port = str(ready[key]).rpartition(":")
            socket.create_connection((host, int(port)), timeout=3).close()
        # nothing else on stdout
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert out == ""
        assert "never provisioned" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.slow
def test_two_emulators_side_by_side_get_distinct_ports_and_macs(tmp_path: Path) -> None:
    a = SpawnedEmulator.start(tmp_path / "a", clock="stepped")
    b = SpawnedEmulator.start(tmp_path / "b", clock="stepped")
    try:
        ports_a = {a.info.dtls_port, a.info.command_port, a.info.telemetry_port}
        ports_b = {b.info.dtls_port, b.info.command_port, b.info.telemetry_port}
        assert len(ports_a) == 3 and len(ports_b) == 3 and not ports_a & ports_b
        assert a.info.mac != b.info.mac and a.info.control != b.info.control
        a.wait(300)
        assert a.ground_truth()["now_us"] == 300_000
        assert b.ground_truth()["now_us"] == 0  # each has its own stepped clock
    finally:
        a.close()
        b.close()
    assert a.process.returncode == 0 and b.process.returncode == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mac", "01:02:03:04:05:06"], "multicast"),
        (["--mac", "nonsense"], "not 6 hex bytes"),
        (["--port-base", "65534"], "port-base"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path: Path, args: list[str], message: str) -> None:
    result = subprocess.run(
        [*RIG, "emulate", "--state-dir", str(tmp_path), *args],
        capture_output=True, text=True, timeout=30,
    )
    assert result.returncode != 0
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


def test_bad_sdkconfig_unwritable_dir_and_port_in_use(tmp_path: Path) -> None:
    sdk = tmp_path / "sdkconfig"
    sdk.write_text("CONFIG_ROBOT_NO_SUCH_OPTION=y\n")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        taken = busy.getsockname()[1]
        cases = [
            (["--state-dir", str(tmp_path / "s1"), "--sdkconfig", str(sdk)], "NO_SUCH_OPTION"),
            (["--state-dir", str(blocker / "sub")], "state directory"),
            (["--state-dir", str(tmp_path / "s2"), "--port-base", "0", "--dtls-port",
              str(taken)], "cannot bind"),
        ]
        for args, message in cases:
            result = subprocess.run(
                [*RIG, "emulate", *args], capture_output=True, text=True, timeout=30
            )
            lines = result.stderr.strip().splitlines()
            assert result.returncode != 0 and result.stdout == "", result.stderr
            assert len(lines) == 1 and message in lines[0], result.stderr


@pytest.mark.slow
def test_esptool_read_mac_prints_the_emulators_mac(tmp_path: Path) -> None:
    mac = "7C:DF:A1:12:34:56"
    emu = SpawnedEmulator.start(tmp_path, clock="stepped", mac=mac)
    try:
        assert emu.info.rom is not None
        result = subprocess.run(
            [str(BIN / "esptool"), "--port", emu.info.rom, "read-mac"],
            capture_output=True, text=True, timeout=60,
        )
        assert result.returncode == 0, result.stdout + result.stderr
        assert mac.lower() in result.stdout.lower()
        # esptool's hard reset rebooted the board into its firmware
        deadline = time.monotonic() + 30  # generous: a loaded runner is slow, never wrong
        while emu.actions.hello()["boots"] < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        gt = emu.ground_truth()
        assert gt["boots"] == 2 and not gt["download_mode"]
    finally:
        emu.close()


@pytest.mark.slow
@pytest.mark.req("PROV-PSK")
@pytest.mark.req("NET-DTLS")
def test_unprovisioned_then_provision_keys_then_rig_send_drives_the_motors(
    tmp_path: Path,
) -> None:
    state = tmp_path / "board"
    creds = tmp_path / "creds.json"
    emu = SpawnedEmulator.start(state, clock="stepped")
    try:
        mac = emu.info.mac
        assert emu.info.extra["provisioned"] is False
        emu.wait(300)
        # no DTLS before provisioning: a handshake with any key gets no answer at all
        probe = DtlsControlClient(
            "127.0.0.1", emu.info.dtls_port, Credential("robot-X", b"k" * 16, "robot"),
            timeout_s=1.0,
        )
        with pytest.raises(DtlsLinkError):
            probe.connect()
        probe.close()
        assert emu.actions.counters()["net"]["dtls.dropped_unprovisioned"] > 0

        assert emu.info.rom is not None
        prov = subprocess.run(
            [str(BIN / "provision-keys"), "--port", emu.info.rom, "--credentials-out",
             str(creds), "--host", "127.0.0.1", "--dtls-port", str(emu.info.dtls_port)],
            capture_output=True, text=True, timeout=120,
        )
        assert prov.returncode == 0, prov.stdout + prov.stderr
        # the board reboots by itself when esptool lets go of the port
        deadline = time.monotonic() + 30
        while not (hello := emu.actions.hello())["provisioned"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert hello["provisioned"] and hello["boots"] == 2
        emu.wait(300)  # boot self-test
        sent = subprocess.run(
            [*RIG, "send", "--credentials", str(creds), "--port", str(emu.info.dtls_port),
             "vel", "0.2", "0", "0"],
            capture_output=True, text=True, timeout=60,
        )
        assert sent.returncode == 0, sent.stdout + sent.stderr
        assert "ACCEPTED" in sent.stdout
        emu.wait(50)
        gt = emu.ground_truth()
        assert gt["safety"]["state"] == "SAFETY_NORMAL"
        assert all(m["drive"] > 0 and m["mode"] == "forward" for m in gt["motors"])
    finally:
        emu.close()
    assert emu.process.returncode == 0

    again = SpawnedEmulator.start(state, clock="stepped")
    try:
        assert again.info.mac == mac and again.info.extra["provisioned"] is True
        assert again.info.extra["identity"] == "robot-" + mac.replace(":", "")
    finally:
        again.close()
