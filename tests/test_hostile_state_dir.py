"""The state directory holds the board's PSKs in the clear: 0700 / 0600, loose modes of an
older directory tightened on start; and one emulator per directory (a second is refused with
the first one's PID)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.state_dir import StateDir, StateDirError
from rig.rom.flashfile import open_flash_file
from rig.target import SpawnedEmulator


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _board(state: Path) -> EmulatedBoard:
    return EmulatedBoard(EmulatorOptions(
        state_dir=state, mac="7C:DF:A1:00:00:44", ports=PortPlan.from_base(0), pace=False,
    ))


def test_a_new_state_dir_is_0700_and_its_files_0600(tmp_path: Path) -> None:
    old = os.umask(0o022)  # the usual umask, under which the files used to be 0644
    try:
        board = _board(tmp_path / "state")
    finally:
        os.umask(old)
    try:
        state = tmp_path / "state"
        assert _mode(state) == 0o700
        for name in ("flash.bin", "board.json", "lock"):
            assert _mode(state / name) == 0o600, name
    finally:
        board.stop()


def test_loose_modes_of_an_existing_state_dir_are_tightened_on_start(tmp_path: Path) -> None:
    state = tmp_path / "state"
    _board(state).stop()
    state.chmod(0o755)
    (state / "flash.bin").chmod(0o644)
    (state / "board.json").chmod(0o666)
    board = _board(state)
    try:
        assert _mode(state) == 0o700
        assert _mode(state / "flash.bin") == 0o600
        assert _mode(state / "board.json") == 0o600
    finally:
        board.stop()


def test_a_flash_file_given_to_the_rom_server_is_made_0600(tmp_path: Path) -> None:
    path = tmp_path / "flash.bin"
    old = os.umask(0o022)
    try:
        open_flash_file(path).close()
    finally:
        os.umask(old)
    assert _mode(path) == 0o600
    path.chmod(0o644)
    open_flash_file(path).close()
    assert _mode(path) == 0o600


def test_a_second_emulator_on_the_same_state_dir_is_refused(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = _board(state)
    try:
        holder = rf"in use by another emulator \(PID {os.getpid()}\)"
        with pytest.raises(StateDirError, match=holder):
            _board(state)
        assert StateDir(state).lock_path.read_text().strip() == str(os.getpid())
    finally:
        first.stop()
    _board(state).stop()  # released by stop(): the next one runs


@pytest.mark.slow
def test_rig_emulate_twice_on_one_state_dir_the_second_exits_naming_the_first(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state"
    first = SpawnedEmulator.start(state, clock="stepped")
    try:
        second = subprocess.run(
            [sys.executable, "-m", "rig", "emulate", "--state-dir", str(state),
             "--port-base", "0", "--clock", "stepped"],
            capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
        )
        assert second.returncode != 0
        assert second.stdout == ""  # no ready line
        lines = [ln for ln in second.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1, second.stderr
        assert f"in use by another emulator (PID {first.process.pid})" in lines[0]
        assert first.process.poll() is None  # the first one runs on
        assert first.actions.hello()["boots"] == 1
    finally:
        first.close()
