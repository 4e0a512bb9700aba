"""Emulators for the tests that need a whole board: a `rig emulate` process (the user's entry
point, ready line and all) or an in-process board with its micro-ROS node on the real clock.
One place for the start-up and the clean stop, so each test file says only what it adds."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from provisioning.flasher import EsptoolBoard
from provisioning.flow import ProvisionRequest, provision_board
from rig.bench_host.rehearsal import BoardRehearsal
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.uros_service import UrosService


@contextlib.contextmanager
def emulator_process(folder: Path, *options: str, stop_timeout_s: float = 30.0
                     ) -> Iterator[dict[str, Any]]:
    """`rig emulate` on free ports with its state in FOLDER/board and its log in
    FOLDER/emulator.log; yields the ready line; the process must exit 0 on SIGTERM."""
    log_path = folder / "emulator.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rig", "emulate", "--state-dir", str(folder / "board"),
             "--port-base", "0", *options],
            stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line, f"rig emulate printed no ready line: {log_path.read_text()}"
            yield json.loads(line)
        finally:
            proc.terminate()
            assert proc.wait(stop_timeout_s) == 0, log_path.read_text()[-2000:]


@contextlib.contextmanager
def uros_board(folder: Path) -> Iterator[EmulatedBoard]:
    """An in-process emulated board on the real clock with its micro-ROS node on a pty."""
    board = EmulatedBoard(EmulatorOptions(folder, clock="real", ports=PortPlan.from_base(0)),
                          services=[UrosService()])
    board.start(make_handlers(board))
    try:
        yield board
    finally:
        board.stop()


def strongest_duty(board: EmulatedBoard) -> float:
    """The largest motor drive duty the simulation applies (magnitude)."""
    with board.lock:
        return max(abs(d) for d in board.sim.motor_drive_duties())


def until(cond: Callable[[], bool], timeout_s: float, what: str = "") -> None:
    """Poll ``cond`` until it holds, failing after ``timeout_s`` of wall time."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@contextlib.contextmanager
def provisioned_rehearsal(folder: Path, operators: tuple[str, ...], boot_timeout_s: float
                          ) -> Iterator[tuple[BoardRehearsal, Path]]:
    """`rig emulate --as-board` in-process (real clock, unpaced UART), provisioned through its
    ROM port by provision-keys' own flow; yields it and its credentials file once booted."""
    options = EmulatorOptions(state_dir=folder / "board", clock="real",
                              ports=PortPlan.from_base(0), pace=False)
    creds = folder / "creds.json"
    with BoardRehearsal(options, services=[]) as rehearsal:
        with EsptoolBoard(rehearsal.ready()["rom"]) as rom:
            provision_board(rom, ProvisionRequest(operator_names=operators,
                                                  credentials_out=creds, force=True))
        until(lambda: rehearsal.board.settings.provisioned and rehearsal.board.firmware
              is not None, boot_timeout_s, "the board to boot provisioned")
        yield rehearsal, creds
