"""`rig fault` and `rig bench-io` against an in-process emulator, the UART byte hooks, and an
attached board service's ready-line keys and boot hook."""

from __future__ import annotations

import json
import os
import select
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from firmware_ref.firmware import Firmware
from rig.cli import cli
from rig.emulator.board import EmulatedBoard, EmulatorOptions, PortPlan
from rig.emulator.process import InProcessEmulator

# Real-clock deadlines for conditions: generous, so a loaded CI runner still passes.
LONG_S = 30.0


class PortalLike:
    """A stand-in for a later service (captive portal): a key and a boot counter."""

    name = "portal"

    def __init__(self) -> None:
        self.boots: list[Firmware] = []
        self.stopped = False

    def start(self, board: EmulatedBoard) -> Mapping[str, Any]:
        return {"portal": "127.0.0.1:1"}

    def on_boot(self, firmware: Firmware) -> None:
        self.boots.append(firmware)

    def stop(self) -> None:
        self.stopped = True


@pytest.fixture
def emu(tmp_path: Path) -> Iterator[InProcessEmulator]:
    e = InProcessEmulator(
        EmulatorOptions(state_dir=tmp_path / "s", clock="stepped", ports=PortPlan.from_base(0),
                        pace=False)
    )
    with e:
        yield e


def _rig(*args: str) -> Any:
    result = CliRunner().invoke(cli, list(args))
    return result


def test_bench_io_and_fault_commands(emu: InProcessEmulator, tmp_path: Path) -> None:
    control = emu.ready["control"]
    assert json.loads(_rig("bench-io", "--control", control, "advance", "255").output) == {
        "now_us": 255_000
    }
    ready = tmp_path / "ready.json"
    ready.write_text(json.dumps(emu.ready) + "\n")
    target = f"emu-attach:{ready}"
    out = _rig("fault", "--target", target, "nfault", "driver=0", "cycles=3")
    assert out.exit_code == 0 and json.loads(out.output)["duration_us"] == 30_000
    _rig("bench-io", "--target", target, "advance", "40")
    status = json.loads(_rig("bench-io", "--control", control, "status", "--json").output)
    assert status["safety"]["state"] == "SAFETY_DRIVER_FAULT"
    human = _rig("bench-io", "--control", control, "status").output
    assert "SAFETY_DRIVER_FAULT" in human and "relay: K1" in human
    assert _rig("bench-io", "--control", control, "estop", "press").exit_code == 0
    _rig("bench-io", "--control", control, "advance", "100")
    events = [json.loads(line) for line in
              _rig("bench-io", "--control", control, "events").output.splitlines()]
    assert events[-1]["to"] == "SAFETY_ESTOPPED"
    assert _rig("fault", "--control", control, "clear", "nfault").exit_code == 0
    out = _rig("bench-io", "--control", control, "power-cycle")
    assert json.loads(out.output)["boots"] == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["fault", "--control", "X", "relay"], "HOST:PORT"),
        (["fault", "relay"], "exactly one of"),
        (["fault", "--target", "board:x", "relay"], "emu-attach"),
        (["fault", "--control", "127.0.0.1:1", "relay"], "cannot reach"),
    ],
)
def test_fault_command_errors_are_one_line(args: list[str], message: str) -> None:
    from rig.errors import UserError

    result = CliRunner().invoke(cli, args)
    assert result.exit_code != 0
    assert isinstance(result.exception, UserError) and message in str(result.exception)
    assert "\n" not in str(result.exception)


def test_fault_arguments_are_typed_and_checked(emu: InProcessEmulator) -> None:
    control = emu.ready["control"]
    result = CliRunner().invoke(cli, ["fault", "--control", control, "relay", "K1"])
    assert result.exit_code != 0 and "KEY=VALUE" in str(result.exception)
    result = CliRunner().invoke(cli, ["fault", "--control", control, "relay", "channel=K9",
                                      "mode=welded"])
    assert result.exit_code != 0 and "channel" in str(result.exception)


def test_uart_bytes_reach_the_firmware_hook_and_back(emu: InProcessEmulator) -> None:
    board = emu.board
    got: list[bytes] = []
    board.uart_rx_handlers.append(got.append)
    fd = os.open(emu.ready["uart"], os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"\x7e\x00hello")
        deadline = time.monotonic() + LONG_S
        while b"".join(got) != b"\x7e\x00hello" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert b"".join(got) == b"\x7e\x00hello"
        board.uart_write(b"from-firmware")
        data = b""
        while len(data) < 13 and select.select([fd], [], [], LONG_S)[0]:
            data += os.read(fd, 64)
        assert data == b"from-firmware"
    finally:
        os.close(fd)


def test_services_add_ready_keys_and_see_every_boot(tmp_path: Path) -> None:
    service = PortalLike()
    board = EmulatedBoard(
        EmulatorOptions(state_dir=tmp_path, clock="stepped", ports=PortPlan.from_base(0),
                        pace=False),
        services=[service],
    )
    from rig.emulator.api_ops import make_handlers

    board.start(make_handlers(board))
    try:
        assert board.ready()["portal"] == "127.0.0.1:1"
        assert service.boots == [board.firmware]
        board.executor.call(board.power_cycle)
        assert len(service.boots) == 2 and service.boots[-1] is board.firmware
    finally:
        board.stop()
    assert service.stopped


@pytest.mark.req("NET-UDP")
def test_rig_telemetry_and_plaintext_send_on_a_real_clock_emulator(tmp_path: Path) -> None:
    from firmware_ref.config import DEFAULT_CONFIG

    e = InProcessEmulator(
        EmulatorOptions(state_dir=tmp_path, clock="real", ports=PortPlan.from_base(0),
                        config=DEFAULT_CONFIG.replace(allow_plaintext_ctrl=True), pace=False)
    )
    with e:
        ready = e.ready
        # the boot self-test runs on real time: wait for its end, however loaded the host is
        def booted() -> bool:
            fw = e.board.firmware
            return fw is not None and fw.core.state.value == "SAFETY_NORMAL"

        deadline = time.monotonic() + LONG_S
        while not e.board.executor.call(booted):
            assert time.monotonic() < deadline, "the board never finished its boot self-test"
            time.sleep(0.02)
        tele = _rig("telemetry", "--port", str(ready["telemetry_port"]), "--count", "3", "--json")
        assert tele.exit_code == 0, tele.output
        frames = [json.loads(line) for line in tele.stdout.splitlines()]
        assert len(frames) == 3 and frames[-1]["state"] == "SAFETY_NORMAL"
        assert frames[-1]["plaintext_ctrl"] is True
        assert [f["seq"] for f in frames] == sorted(f["seq"] for f in frames)
        sent = _rig("send", "--plaintext", "--port", str(ready["command_port"]), "velocity",
                    "0.2", "0", "0")
        assert sent.exit_code == 0 and "ACCEPTED" in sent.output, sent.output
        drive = e.board.executor.call(e.board.sim.motor_drive_duties)
        assert all(d > 0 for d in drive)


def test_in_process_emulator_offers_the_target_api(emu: InProcessEmulator) -> None:
    with emu.target() as target:
        assert target.stepped and target.is_emulator
        target.wait(250)
        assert target.ground_truth()["now_us"] == 250_000
        target.faults.obstacle(0.5)
        assert target.ground_truth()["obstacle_m"] == pytest.approx(0.5)
        with target.telemetry_listener() as listener:
            assert listener.port == emu.ready["telemetry_port"]
