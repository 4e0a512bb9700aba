"""A provision-keys killed with SIGKILL after flashing (the keys then exist only in its hidden
``.NAME.xxxxxxxx.tmp``): the next run for that board says so in one line and how to finish
it, ``--resume`` puts the file in place without writing the board; a leftover whose keys
never reached the board is removed. Real processes, the real esptool, `rig rom-server`."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import pytest
from test_prov_e2e import MAC, PROVISION, RomServer, rom, run

from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
from provisioning.credentials import load_credentials
from provisioning.image import read_layout

pytestmark = pytest.mark.slow
__all__ = ["rom"]  # the fixture


def killed_at(where: str) -> list[str]:
    """provision-keys that SIGKILLs itself instead of running ``where``."""
    patch = {
        "commit": "import provisioning.credentials as m; m.StagedCredentials.commit = die",
        "write": "import provisioning.flow as m; m.write_plan = die",
    }[where]
    return [
        sys.executable,
        "-c",
        "import os, signal\n"
        "def die(*a, **k): os.kill(os.getpid(), signal.SIGKILL)\n"
        f"{patch}\n"
        "from provisioning.cli import main; main()",
    ]


def nvs(rom: RomServer) -> bytes:
    return rom.flash.read_bytes()[DEFAULT_NVS_OFFSET : DEFAULT_NVS_OFFSET + DEFAULT_NVS_SIZE]


def leftovers(folder: Path) -> list[Path]:
    return sorted(folder.glob(".robot.json.*.tmp"))


def test_a_run_killed_after_flashing_is_found_and_finished(
    rom: RomServer, tmp_path: Path
) -> None:
    out = str(tmp_path / "robot.json")
    args = ["--port", rom.url, "--operator", "alice", "--credentials-out", out]
    killed = run([*killed_at("commit"), *args], stdin=subprocess.DEVNULL)
    assert killed.returncode == -9
    (left,) = leftovers(tmp_path)
    assert stat.S_IMODE(left.stat().st_mode) == 0o600 and not (tmp_path / "robot.json").exists()
    board = nvs(rom)
    keys = load_credentials(left).psk_store()
    assert read_layout(board)["security"]["dtls_psk"].value == keys[f"robot-{MAC.replace(':', '')}"]

    again = run([*PROVISION, *args], stdin=subprocess.DEVNULL)  # not a terminal: no prompt
    assert again.returncode == 1
    (line,) = again.stderr.strip().splitlines()[-1:]
    assert "interrupted provision-keys run" in line and str(left) in line
    command = f"provision-keys --port {rom.url} --credentials-out {out} --resume"
    assert command in line
    assert nvs(rom) == board and leftovers(tmp_path) == [left]  # nothing overwritten
    for key in keys.values():
        assert key.hex() not in again.stdout + again.stderr

    finished = run([*PROVISION, *command.split()[1:]], stdin=subprocess.DEVNULL)
    assert finished.returncode == 0, finished.stderr
    assert "finished the interrupted run" in finished.stdout + finished.stderr
    creds = tmp_path / "robot.json"
    assert stat.S_IMODE(creds.stat().st_mode) == 0o600
    assert load_credentials(creds).psk_store() == keys and leftovers(tmp_path) == []
    assert nvs(rom) == board  # --resume does not write the board


def test_a_run_killed_before_flashing_leaves_nothing_to_resume(
    rom: RomServer, tmp_path: Path
) -> None:
    args = ["--port", rom.url, "--credentials-out", str(tmp_path / "robot.json")]
    before = nvs(rom)
    assert run([*killed_at("write"), *args], stdin=subprocess.DEVNULL).returncode == -9
    assert len(leftovers(tmp_path)) == 1 and nvs(rom) == before
    # its keys never reached the board: removed (it holds keys), and nothing to finish
    resume = run([*PROVISION, *args, "--resume"], stdin=subprocess.DEVNULL)
    assert resume.returncode == 1 and "no interrupted run" in resume.stderr
    assert "removed" in resume.stdout + resume.stderr and leftovers(tmp_path) == []
    assert nvs(rom) == before
    fresh = run([*PROVISION, *args], stdin=subprocess.DEVNULL)
    assert fresh.returncode == 0, fresh.stderr
    robot = load_credentials(tmp_path / "robot.json").robot
    assert robot is not None and read_layout(nvs(rom))["security"]["dtls_psk"].value == robot.key


def test_on_a_terminal_it_asks_and_finishes(rom: RomServer, tmp_path: Path) -> None:
    out = str(tmp_path / "robot.json")
    args = ["--port", rom.url, "--credentials-out", out]
    assert run([*killed_at("commit"), *args], stdin=subprocess.DEVNULL).returncode == -9
    (left,) = leftovers(tmp_path)
    board = nvs(rom)
    on_a_tty = [
        sys.executable,
        "-c",
        "import sys; sys.stdin.isatty = lambda: True\nfrom provisioning.cli import main; main()",
    ]
    answered = run([*on_a_tty, *args], input="y\n")
    assert answered.returncode == 0, answered.stderr
    assert "Put it in place as" in answered.stdout + answered.stderr
    assert load_credentials(out).psk_store() == load_credentials_of(board)
    assert leftovers(tmp_path) == [] and nvs(rom) == board and not left.exists()


def load_credentials_of(partition: bytes) -> dict[str, bytes]:
    security = read_layout(partition)["security"]
    key = security["dtls_psk"].value
    assert isinstance(key, bytes)
    return {str(security["dtls_id"].value): key}
