"""The bench fault board against a fake SMBus: outputs per fault, clearing, errors."""

from __future__ import annotations

import pytest

from rig.faultboard import (
    FAULTBOARD_ADDR,
    IODIRA,
    IODIRB,
    OLATA,
    OLATB,
    FaultBoard,
    FaultBoardError,
)


class FakeSMBus:
    def __init__(self, present: bool = True) -> None:
        self.regs: dict[tuple[int, int], int] = {}
        self.present = present
        self.closed = False

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        if not self.present or addr != FAULTBOARD_ADDR:
            raise OSError(121, "Remote I/O error")
        self.regs[(addr, reg)] = value

    def read_byte_data(self, addr: int, reg: int) -> int:
        return self.regs.get((addr, reg), 0xFF)

    def close(self) -> None:
        self.closed = True


def test_init_makes_every_pin_an_output_released() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    assert bus.regs[(FAULTBOARD_ADDR, IODIRA)] == 0 and bus.regs[(FAULTBOARD_ADDR, IODIRB)] == 0
    assert board.outputs() == (0, 0)


@pytest.mark.parametrize(("channel", "mode", "bit"), [
    ("K1", "stuck_open", 3), (0, "welded", 2), ("K2", "stuck_closed", 4), (1, "stuck_open", 5),
])
def test_relay_faults_drive_the_wired_bit(channel: int | str, mode: str, bit: int) -> None:
    board = FaultBoard(FakeSMBus())
    board.relay(channel, mode)
    assert board.outputs()[0] == 1 << bit
    board.clear("relay")
    assert board.outputs() == (0, 0)


def test_nfault_and_load_switch_then_close_releases_everything() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.nfault("front")
    board.nfault("rear")
    board.current(6.0)
    assert board.outputs() == (0b11, 0b1)
    board.clear("nfault")
    assert board.outputs() == (0, 1)
    board.close()
    assert bus.regs[(FAULTBOARD_ADDR, OLATA)] == 0 and bus.regs[(FAULTBOARD_ADDR, OLATB)] == 0
    assert bus.closed


def test_missing_board_and_impossible_faults_are_one_line_errors() -> None:
    with pytest.raises(FaultBoardError, match="no fault board at I2C 0x20"):
        FaultBoard(FakeSMBus(present=False))
    board = FaultBoard(FakeSMBus())
    with pytest.raises(FaultBoardError, match="cannot make relay"):
        board.relay("K3", "welded")
    with pytest.raises(FaultBoardError, match="timed nFAULT"):
        board.nfault("front", cycles=2)
    with pytest.raises(FaultBoardError, match="unknown driver"):
        board.nfault("middle")
    with pytest.raises(FaultBoardError, match="i2c-N"):
        FaultBoard.open("spi0")


def test_estop_actuator_opens_and_closes_the_button_loop() -> None:
    bus = FakeSMBus()
    board = FaultBoard(bus)
    board.current(6.0)
    board.estop_press()
    assert board.estop_pressed
    assert bus.regs[(FAULTBOARD_ADDR, OLATB)] == 0b11  # load switch kept, loop opened
    board.estop_release()
    assert not board.estop_pressed
    assert bus.regs[(FAULTBOARD_ADDR, OLATB)] == 0b01
    board.estop_press()
    board.close()
    assert board.outputs() == (0, 0)  # closing never leaves the robot E-stopped by the rig
