"""provision-keys end to end: the real esptool against `rig rom-server`, read back, inspected."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from provisioning.credentials import load_credentials

pytestmark = pytest.mark.slow

MAC = "AA:BB:CC:DD:EE:FE"
IDENTITY = "robot-AABBCCDDEEFE"
PASSWORD = "e2e passphrase ~!"
PROVISION = [sys.executable, "-c", "from provisioning.cli import main; main()"]


@dataclass
class RomServer:
    url: str
    flash: Path
    proc: subprocess.Popen[str]


@pytest.fixture
def rom(tmp_path: Path) -> Iterator[RomServer]:
    flash = tmp_path / "flash.bin"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "rom-server", "--flash", str(flash), "--mac", MAC],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        pytest.fail(f"rig rom-server did not start: {proc.communicate(timeout=10)[1]}")
    ready = json.loads(line)
    assert ready["mac"] == MAC
    try:
        yield RomServer(ready["rom"], flash, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()


def run(argv: list[str], **kw: Any) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop("PROVISION_KEYS_WIFI_PASSWORD", None)  # the tests pass passwords explicitly
    return subprocess.run(argv, capture_output=True, text=True, timeout=180, env=env, **kw)


def esptool_read_nvs(rom: RomServer, out: Path, *extra: str) -> Path:
    proc = run(
        [sys.executable, "-m", "esptool", "--chip", "esp32s3", "--port", rom.url,
         "--before", "no-reset", "--after", "no-reset", *extra,
         "read-flash", "0x9000", "0x6000", str(out)],
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def inspect_json(target: str | Path) -> Any:
    proc = run([*PROVISION, "inspect", str(target), "--json", "--show-secrets"])
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def assert_no_secret(text: str, secrets: list[bytes | str]) -> None:
    for s in secrets:
        needle = s.hex() if isinstance(s, bytes) else s
        assert needle not in text
        assert needle.upper() not in text


@pytest.mark.req("PROV-PSK")
@pytest.mark.req("PROV-OPS")
@pytest.mark.req("PROV-WIFI")
@pytest.mark.parametrize("stub", [True, False], ids=["stub", "rom-only"])
def test_provision_read_back_with_esptool_and_inspect(
    rom: RomServer, tmp_path: Path, stub: bool
) -> None:
    creds_path = tmp_path / "robot.json"
    no_stub = [] if stub else ["--no-stub"]
    proc = run(
        [*PROVISION, "--port", rom.url, "--operator", "alice", "--operator", "bob",
         "--wifi-ssid", "Bench Lab", "--wifi-password", PASSWORD, "--speed-limit", "0.6",
         "--credentials-out", str(creds_path), "--host", "127.0.0.1", "--verbose", *no_stub],
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "written and verified" in proc.stdout
    assert "esptool:" in proc.stderr  # --verbose passed esptool's own lines through...
    assert ("stub" if stub else "ROM loader") in proc.stderr
    for phase in ("flashing", "verifying"):
        assert f"{phase}: 100%" in proc.stderr
    creds = load_credentials(creds_path)
    keys = creds.psk_store()
    assert set(keys) == {IDENTITY, "op-alice", "op-bob"}
    # ...and nothing printed, esptool's lines included, carries a key or the password.
    assert_no_secret(proc.stdout + proc.stderr, [*keys.values(), PASSWORD])

    doc = inspect_json(esptool_read_nvs(rom, tmp_path / "nvs.bin", *no_stub))
    assert inspect_json(rom.flash) == doc  # the server's flash file says the same
    assert doc["security"].pop("commit")["value"].startswith("v1:")  # the commit record
    assert doc == {
        "safety": {"speed_lim": {"type": "u32", "value": 600}},
        "wifi": {
            "ssid": {"type": "string", "value": "Bench Lab"},
            "password": {"type": "string", "value": PASSWORD},
        },
        "operators": {
            "count": {"type": "u8", "value": 2},
            "id0": {"type": "string", "value": "op-alice"},
            "key0": {"type": "blob", "value": keys["op-alice"].hex()},
            "id1": {"type": "string", "value": "op-bob"},
            "key1": {"type": "blob", "value": keys["op-bob"].hex()},
            "allowlist": {"type": "string", "value": "op-alice\nop-bob"},
        },
        "security": {
            "dtls_id": {"type": "string", "value": IDENTITY},
            "dtls_psk": {"type": "blob", "value": keys[IDENTITY].hex()},
        },
    }


@pytest.mark.req("PROV-PSK")
def test_rotate_changes_only_the_robot_key(rom: RomServer, tmp_path: Path) -> None:
    first = run(
        [*PROVISION, "--port", rom.url, "--operator", "alice", "--wifi-ssid", "Lab",
         "--wifi-password", PASSWORD, "--speed-limit", "1.2",
         "--credentials-out", str(tmp_path / "a.json")],
    )  # fmt: skip
    assert first.returncode == 0, first.stderr
    before = inspect_json(esptool_read_nvs(rom, tmp_path / "before.bin"))

    rotated = run(
        [*PROVISION, "--port", rom.url, "--rotate", "--credentials-out", str(tmp_path / "b.json")]
    )
    assert rotated.returncode == 0, rotated.stderr
    assert "rotated the robot key" in rotated.stdout
    after = inspect_json(esptool_read_nvs(rom, tmp_path / "after.bin"))

    old_key = before["security"]["dtls_psk"]["value"]
    new_key = after["security"]["dtls_psk"]["value"]
    assert new_key != old_key and len(bytes.fromhex(new_key)) == 32
    before["security"].pop("dtls_psk")
    after["security"].pop("dtls_psk")
    # the commit record covers the new key, so it changes with it
    assert after["security"].pop("commit") != before["security"].pop("commit")
    assert after == before
    new_creds = load_credentials(tmp_path / "b.json").psk_store()
    old_creds = load_credentials(tmp_path / "a.json").psk_store()
    assert new_creds[IDENTITY].hex() == new_key
    assert new_creds["op-alice"] == old_creds["op-alice"]
    assert_no_secret(rotated.stdout + rotated.stderr, [new_creds[IDENTITY], old_creds[IDENTITY]])


def test_inspect_a_board_through_its_port_redacts(rom: RomServer, tmp_path: Path) -> None:
    proc = run([*PROVISION, "--port", rom.url, "--wifi-ssid", "Lab", "--wifi-password", PASSWORD,
                "--credentials-out", str(tmp_path / "c.json"), "-q"])  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    shown = run([*PROVISION, "inspect", rom.url])
    assert shown.returncode == 0, shown.stderr
    assert f"MAC {MAC}" in shown.stdout and IDENTITY in shown.stdout
    key = load_credentials(tmp_path / "c.json").psk_store()[IDENTITY]
    assert_no_secret(shown.stdout + shown.stderr, [key, PASSWORD])
    assert inspect_json(rom.url)["security"]["dtls_psk"]["value"] == key.hex()


def test_stub_that_fails_to_start_falls_back_to_the_rom_loader(
    rom: RomServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from esptool.util import FatalError

    from provisioning import flasher
    from provisioning.flow import ProvisionRequest, provision_board
    from provisioning.image import read_layout

    def broken_stub(esp: object) -> object:
        raise FatalError("Failed to start stub flasher. Unexpected response: b''")

    monkeypatch.setattr(flasher, "run_stub", broken_stub)
    lines: list[str] = []
    with flasher.EsptoolBoard(rom.url, log=lines.append) as board:
        assert board.info.stub is False
        result = provision_board(board, ProvisionRequest(speed_lim_mm_s=500))
    assert any("using the ROM loader" in line for line in lines)
    nvs = read_layout(esptool_read_nvs(rom, tmp_path / "nvs.bin", "--no-stub").read_bytes())
    assert nvs["security"]["dtls_id"].value == IDENTITY
    assert nvs["security"]["dtls_psk"].value == result.credentials.psk_store()[IDENTITY]


def test_no_stub_after_a_stub_session_and_a_faster_baud(rom: RomServer, tmp_path: Path) -> None:
    # The first run leaves esptool's stub running (no reset); a later --no-stub run must
    # notice that rather than speak ROM commands the stub does not know.
    assert run([*PROVISION, "--port", rom.url, "-q"]).returncode == 0
    again = run([*PROVISION, "--port", rom.url, "--no-stub", "--baud", "921600", "-v",
                 "--speed-limit", "0.3"])  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert "stub already running" in again.stderr
    assert inspect_json(rom.flash)["safety"]["speed_lim"]["value"] == 300


def test_board_lost_mid_write_says_partial_and_a_rerun_provisions_it(tmp_path: Path) -> None:
    from provisioning.errors import BoardError, BoardState
    from provisioning.flasher import EsptoolBoard
    from provisioning.flow import ProvisionRequest, provision_board
    from provisioning.image import read_layout

    flash = tmp_path / "flash.bin"

    def start() -> tuple[subprocess.Popen[str], str]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "rom-server", "--flash", str(flash), "--mac", MAC],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        assert proc.stdout is not None
        return proc, json.loads(proc.stdout.readline())["rom"]

    class PullThePlug:
        def __init__(self, proc: subprocess.Popen[str]) -> None:
            self.proc = proc

        def step(self, message: str) -> None:
            pass

        def progress(self, phase: str, done: int, total: int) -> None:
            if phase == "flashing" and done >= 4096 and self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=10)

    proc, url = start()
    try:
        request = ProvisionRequest(operator_names=("alice",), credentials_out=tmp_path / "c.json")
        with pytest.raises(BoardError) as info, EsptoolBoard(url, stub=False) as board:
            provision_board(board, request, PullThePlug(proc))
        assert info.value.state is BoardState.PARTIAL
        assert "may hold a partial image: re-run the same command" in str(info.value)
        assert not (tmp_path / "c.json").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)

    proc, url = start()  # the board powered up again, same flash
    try:
        with EsptoolBoard(url) as board:
            result = provision_board(board, request)
        nvs = read_layout(flash.read_bytes()[0x9000 : 0x9000 + 0x6000])
        assert nvs["security"]["dtls_psk"].value == result.credentials.psk_store()[IDENTITY]
        assert load_credentials(tmp_path / "c.json").psk_store()["op-alice"] == (
            nvs["operators"]["key0"].value
        )
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
