"""SimMcp23017 against the MCP23017 datasheet: defaults, addressing, IPOL, GPPU, interrupts."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.sim.i2c_bus import SimI2CBus
from rig.sim.mcp23017 import (
    IOCON_BANK,
    IOCON_INTPOL,
    IOCON_MIRROR,
    IOCON_SEQOP,
    PORT_A,
    PORT_B,
    Reg,
    SimMcp23017,
)

ADDR = 0x20


@pytest.fixture
def chip() -> tuple[SimI2CBus, SimMcp23017]:
    bus = SimI2CBus()
    mcp = SimMcp23017()
    bus.attach(ADDR, mcp)
    return bus, mcp


def test_power_on_defaults(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    regs = bus.read_i2c_block_data(ADDR, 0x00, 0x16)
    # IODIRA/B = 0xFF, everything else 0 (inputs float low without pull-ups)
    assert regs == [0xFF, 0xFF] + [0] * 20


def test_sequential_read_rolls_over_to_zero(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    bus.write_byte_data(ADDR, 0x02, 0xA5)  # IPOLA
    regs = bus.read_i2c_block_data(ADDR, 0x14, 5)  # OLATA, OLATB, IODIRA, IODIRB, IPOLA
    assert regs == [0, 0, 0xFF, 0xFF, 0xA5]


def test_sequential_write(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, mcp = chip
    bus.write_i2c_block_data(ADDR, 0x0C, [0x0F, 0xF0])  # GPPUA, GPPUB
    assert mcp.peek(Reg.GPPU, PORT_A) == 0x0F
    assert mcp.peek(Reg.GPPU, PORT_B) == 0xF0


def test_byte_mode_toggles_between_a_b_pair(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    bus.write_byte_data(ADDR, 0x0A, IOCON_SEQOP)
    bus.write_i2c_block_data(ADDR, 0x0C, [0xFF, 0x00])  # GPPU on for port A only
    bus.write_byte_data(ADDR, 0x0D, 0x00)
    # GPIOA, GPIOB, GPIOA, GPIOB ... instead of running on to OLATA
    assert bus.read_i2c_block_data(ADDR, 0x12, 4) == [0xFF, 0x00, 0xFF, 0x00]


def test_iocon_is_one_register_at_two_addresses(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    bus.write_byte_data(ADDR, 0x0B, IOCON_MIRROR | 0x01)
    assert bus.read_byte_data(ADDR, 0x0A) == IOCON_MIRROR  # bit 0 unimplemented
    assert bus.read_byte_data(ADDR, 0x0B) == IOCON_MIRROR


def test_bank1_register_map(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    bus.write_byte_data(ADDR, 0x0A, IOCON_BANK)
    bus.write_byte_data(ADDR, 0x16, 0x3C)  # GPPUB in bank 1
    bus.write_byte_data(ADDR, 0x15, 0x00)  # IOCON (port B alias) back to bank 0
    assert bus.read_byte_data(ADDR, 0x0D) == 0x3C


def test_unknown_register_nacks(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    with pytest.raises(OSError) as info:
        bus.read_byte_data(ADDR, 0x16)
    assert info.value.errno == 121


def test_gppu_pulls_floating_input_high_and_ipol_inverts(
    chip: tuple[SimI2CBus, SimMcp23017],
) -> None:
    bus, mcp = chip
    assert bus.read_byte_data(ADDR, 0x12) == 0x00  # floating without pull-ups reads 0
    bus.write_byte_data(ADDR, 0x0C, 0xFF)
    assert bus.read_byte_data(ADDR, 0x12) == 0xFF
    mcp.drive_pin(PORT_A, 0, False)  # open-drain fault pulls GPA0 low
    assert bus.read_byte_data(ADDR, 0x12) == 0xFE
    bus.write_byte_data(ADDR, 0x02, 0x01)  # IPOLA inverts GPA0
    assert bus.read_byte_data(ADDR, 0x12) == 0xFF
    mcp.drive_pin(PORT_A, 0, None)
    assert bus.read_byte_data(ADDR, 0x12) == 0xFE


def test_outputs_write_olat_and_ignore_ipol(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, mcp = chip
    bus.write_byte_data(ADDR, 0x01, 0x00)  # port B all outputs
    bus.write_byte_data(ADDR, 0x03, 0xFF)  # IPOLB has no effect on outputs
    bus.write_byte_data(ADDR, 0x13, 0x5A)  # writing GPIOB writes OLATB
    assert bus.read_byte_data(ADDR, 0x15) == 0x5A
    assert bus.read_byte_data(ADDR, 0x13) == 0x5A
    assert mcp.pin_output(PORT_B, 1) is True
    assert mcp.pin_output(PORT_B, 0) is False
    assert mcp.pin_output(PORT_A, 0) is None


def test_interrupt_on_change_captures_and_clears_on_gpio_read(
    chip: tuple[SimI2CBus, SimMcp23017],
) -> None:
    bus, mcp = chip
    bus.write_byte_data(ADDR, 0x0C, 0xFF)
    bus.write_byte_data(ADDR, 0x04, 0x04)  # GPINTENA on GPA2
    assert mcp.interrupt_output(PORT_A) is True  # INTA active low, idle high
    mcp.drive_pin(PORT_A, 2, False)
    assert bus.read_byte_data(ADDR, 0x0E) == 0x04  # INTFA
    assert mcp.interrupt_output(PORT_A) is False
    mcp.drive_pin(PORT_A, 2, None)  # a second change while pending does not recapture
    assert bus.read_byte_data(ADDR, 0x10) == 0xFB  # INTCAPA holds the value at the event
    # reading INTCAP cleared the interrupt
    assert bus.read_byte_data(ADDR, 0x0E) == 0x00
    mcp.drive_pin(PORT_A, 2, False)
    assert bus.read_byte_data(ADDR, 0x0E) == 0x04
    bus.read_byte_data(ADDR, 0x12)  # reading GPIO clears as well
    assert bus.read_byte_data(ADDR, 0x0E) == 0x00


def test_interrupt_against_defval_reasserts_while_condition_holds(
    chip: tuple[SimI2CBus, SimMcp23017],
) -> None:
    bus, mcp = chip
    bus.write_byte_data(ADDR, 0x0C, 0xFF)
    bus.write_byte_data(ADDR, 0x06, 0x01)  # DEFVALA: GPA0 expected high
    bus.write_byte_data(ADDR, 0x08, 0x01)  # INTCONA: compare against DEFVAL
    bus.write_byte_data(ADDR, 0x04, 0x01)
    mcp.drive_pin(PORT_A, 0, False)
    assert bus.read_byte_data(ADDR, 0x0E) == 0x01
    bus.read_byte_data(ADDR, 0x12)
    assert bus.read_byte_data(ADDR, 0x0E) == 0x01  # still differs from DEFVAL
    mcp.drive_pin(PORT_A, 0, None)
    bus.read_byte_data(ADDR, 0x12)
    assert bus.read_byte_data(ADDR, 0x0E) == 0x00


def test_intpol_and_mirror(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, mcp = chip
    bus.write_byte_data(ADDR, 0x0A, IOCON_MIRROR | IOCON_INTPOL)
    bus.write_byte_data(ADDR, 0x0D, 0xFF)
    bus.write_byte_data(ADDR, 0x05, 0x80)
    assert mcp.interrupt_output(PORT_A) is False
    mcp.drive_pin(PORT_B, 7, False)
    assert mcp.interrupt_output(PORT_A) is True  # port B event mirrored onto INTA
    assert mcp.interrupt_output(PORT_B) is True


def test_read_only_registers_ignore_writes(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, _ = chip
    bus.write_byte_data(ADDR, 0x0E, 0xFF)
    bus.write_byte_data(ADDR, 0x10, 0xFF)
    assert bus.read_i2c_block_data(ADDR, 0x0E, 4) == [0, 0, 0, 0]


def test_power_on_reset_restores_defaults(chip: tuple[SimI2CBus, SimMcp23017]) -> None:
    bus, mcp = chip
    bus.write_byte_data(ADDR, 0x02, 0x03)
    mcp.power_on_reset()
    assert bus.read_byte_data(ADDR, 0x02) == 0


# Registers that read back what was written (INTF/INTCAP are read-only, GPIO reads pins).
_RW_BANK0 = [a for a in range(0x16) if a not in (0x0E, 0x0F, 0x10, 0x11, 0x12, 0x13)]


@given(
    start=st.sampled_from(_RW_BANK0),
    data=st.lists(st.integers(0, 255), min_size=1, max_size=32),
)
def test_sequential_block_write_matches_a_reference_map(start: int, data: list[int]) -> None:
    bus = SimI2CBus()
    mcp = SimMcp23017()
    bus.attach(ADDR, mcp)
    # IOCON bytes keep BANK=0 and SEQOP=0 so the pointer keeps incrementing.
    keep = ~(IOCON_BANK | IOCON_SEQOP) & 0xFE
    data = [v & keep if (start + i) % 0x16 in (0x0A, 0x0B) else v for i, v in enumerate(data)]
    expected = {a: (0xFF if a in (0, 1) else 0) for a in range(0x16)}
    for i, value in enumerate(data):
        pointer = (start + i) % 0x16
        if pointer in (0x0A, 0x0B):
            expected[0x0A] = expected[0x0B] = value
        elif pointer in (0x12, 0x13):
            expected[pointer + 2] = value  # GPIO writes land in OLAT
        elif pointer not in (0x0E, 0x0F, 0x10, 0x11):
            expected[pointer] = value
    bus.write_i2c_block_data(ADDR, start, data)
    for address in _RW_BANK0:
        assert bus.read_byte_data(ADDR, address) == expected[address], hex(address)
    assert bus.read_i2c_block_data(ADDR, 0x00, 0x0E) == [expected[a] for a in range(0x0E)]
