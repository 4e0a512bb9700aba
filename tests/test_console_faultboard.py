"""The console on a real bench: its E-stop and fault panel drive the bench fault board (a fake
SMBus here), and quitting releases every line so the rig never leaves the DUT E-stopped."""

from __future__ import annotations

from typing import Any

import pytest

from rig.console.backend import LiveBackend
from rig.faultboard import FAULTBOARD_ADDR, OLATA, OLATB, FaultBoard
from rig.target import BoardTarget, parse_board_spec


class FakeSMBus:
    def __init__(self) -> None:
        self.regs: dict[tuple[int, int], int] = {}
        self.closed = False

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self.regs[(addr, reg)] = value

    def read_byte_data(self, addr: int, reg: int) -> int:
        return self.regs.get((addr, reg), 0xFF)

    # the fault and instrument board's current monitor (INA219, 16-bit registers)
    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        return [0] * length

    def write_i2c_block_data(self, addr: int, reg: int, data: list[int]) -> None:
        self.regs[(addr, reg)] = data[0] << 8 | data[1]

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def bench(monkeypatch: pytest.MonkeyPatch) -> tuple[LiveBackend, FakeSMBus]:
    bus = FakeSMBus()
    opened: list[str] = []

    def fake_open(cls: type[FaultBoard], bus_name: str, address: int = FAULTBOARD_ADDR) -> Any:
        opened.append(bus_name)
        return cls(bus, address)

    monkeypatch.setattr(FaultBoard, "open", classmethod(fake_open))
    info = parse_board_spec("uart=/dev/null,host=127.0.0.1,faults=i2c-7,telemetry_port=1")
    backend = LiveBackend(lambda: BoardTarget(info), "board")
    backend.target = BoardTarget(info)
    return backend, bus


def olat(bus: FakeSMBus) -> tuple[int, int]:
    return bus.regs.get((FAULTBOARD_ADDR, OLATA), 0), bus.regs.get((FAULTBOARD_ADDR, OLATB), 0)


def test_estop_keys_open_and_close_the_button_loop(bench: tuple[LiveBackend, FakeSMBus]) -> None:
    backend, bus = bench
    backend._do("estop_press", {})
    assert olat(bus)[1] & 0b10
    backend._do("estop_release", {})
    assert not olat(bus)[1] & 0b10


def test_fault_panel_drives_the_wired_lines(bench: tuple[LiveBackend, FakeSMBus]) -> None:
    backend, bus = bench
    backend._do("fault", {"kind": "relay", "channel": "K1", "mode": "stuck_open"})
    backend._do("fault", {"kind": "nfault", "driver": "front"})
    backend._do("fault", {"kind": "current", "amps": 6.0})  # the over-current load step
    a, b = olat(bus)
    assert a == (1 << 3) | (1 << 0) and b == 0b01
    backend._do("fault_clear", {"kind": "relay"})
    backend._do("fault_clear", {"kind": "nfault"})
    assert olat(bus)[0] == 0


def test_emulator_only_faults_are_refused_with_a_reason(
    bench: tuple[LiveBackend, FakeSMBus],
) -> None:
    backend, _ = bench
    backend._drain_actions()
    backend.submit("fault", kind="stall", ms=1200.0)
    backend._drain_actions()
    assert any("needs the emulator" in e.text for e in backend.new_log_entries())


def test_teardown_releases_every_line(bench: tuple[LiveBackend, FakeSMBus]) -> None:
    backend, bus = bench
    backend._do("estop_press", {})
    backend._do("fault", {"kind": "nfault", "driver": "rear"})
    backend._teardown()
    assert olat(bus) == (0, 0) and bus.closed


def test_uart_line_shows_the_nodes_session_from_the_bench(
    bench: tuple[LiveBackend, FakeSMBus],
) -> None:
    backend, _ = bench
    uart = {"bytes_from_host": 10, "bytes_to_host": 900}
    backend._poll_counters({"uart": uart, "uros": {"session": "connecting", "ready": False}}, 1.0)
    assert backend.view().links.uart == "connecting, no agent 10/900 B"
    uart = {"bytes_from_host": 500, "bytes_to_host": 4000}
    backend._poll_counters({"uart": uart, "uros": {"session": "established", "ready": True}}, 1.5)
    assert backend.view().links.uart == "session up, agent 500/4000 B"
    backend._poll_counters({"uart": uart}, 2.0)  # a board: no bench, traffic only
    assert backend.view().links.uart.endswith("500/4000 B in/out")
