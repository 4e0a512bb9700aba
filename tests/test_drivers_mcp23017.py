"""MCP23017 driver over the simulated chip: polarity chain, faults, and a reset chip."""

from __future__ import annotations

import errno

import pytest

from firmware_ref.drivers.mcp23017 import IPOLA_VALUE, Mcp23017, Mcp23017ConfigLost
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.mcp23017 import PORT_A, Reg, SimMcp23017


@pytest.fixture
def parts() -> tuple[SimI2CBus, SimMcp23017, Mcp23017]:
    bus = SimI2CBus()
    sim = SimMcp23017()
    bus.attach(0x20, sim)
    drv = Mcp23017(bus)
    drv.init()
    # board wiring at rest: drivers healthy (released), relays released (mirrors closed to GND)
    sim.drive_pin(PORT_A, 2, False)
    sim.drive_pin(PORT_A, 3, False)
    return bus, sim, drv


def test_init_configures_inputs_pullups_and_polarity(
    parts: tuple[SimI2CBus, SimMcp23017, Mcp23017],
) -> None:
    _, sim, _ = parts
    assert sim.peek(Reg.IODIR, PORT_A) == 0xFF
    assert sim.peek(Reg.GPPU, PORT_A) == 0xFF
    assert sim.peek(Reg.IPOL, PORT_A) == IPOLA_VALUE == 0x03


def test_healthy_released_board(parts: tuple[SimI2CBus, SimMcp23017, Mcp23017]) -> None:
    _, _, drv = parts
    inputs = drv.read_inputs()
    assert (inputs.nfault_drv0, inputs.nfault_drv1) == (False, False)
    assert (inputs.relay_fb_k1, inputs.relay_fb_k2) == (False, False)


@pytest.mark.req("SAFE-NFAULT")
def test_sees_injected_nfault(parts: tuple[SimI2CBus, SimMcp23017, Mcp23017]) -> None:
    _, sim, drv = parts
    sim.drive_pin(PORT_A, 1, False)  # DRV8833 #1 pulls nFAULT low
    inputs = drv.read_inputs()
    assert inputs.nfault_drv1 and not inputs.nfault_drv0
    sim.drive_pin(PORT_A, 1, None)
    assert not drv.read_inputs().nfault_drv1


@pytest.mark.req("SAFE-RELAY")
def test_sees_relay_mirror_open(parts: tuple[SimI2CBus, SimMcp23017, Mcp23017]) -> None:
    _, sim, drv = parts
    sim.drive_pin(PORT_A, 2, None)  # K1 energised: mirror contact open, pull-up wins
    inputs = drv.read_inputs()
    assert inputs.relay_fb_k1 and not inputs.relay_fb_k2


def test_reset_chip_is_reported_and_reconfigured(
    parts: tuple[SimI2CBus, SimMcp23017, Mcp23017],
) -> None:
    _, sim, drv = parts
    sim.power_on_reset()
    with pytest.raises(Mcp23017ConfigLost, match="lost its configuration") as info:
        drv.read_inputs()
    assert isinstance(info.value, OSError)
    assert sim.peek(Reg.IPOL, PORT_A) == IPOLA_VALUE
    drv.read_inputs()


def test_bus_error_propagates_as_oserror(parts: tuple[SimI2CBus, SimMcp23017, Mcp23017]) -> None:
    bus, _, drv = parts
    bus.inject_nack(0x20, transactions=1)
    with pytest.raises(OSError) as info:
        drv.read_inputs()
    assert info.value.errno == errno.EREMOTEIO
    drv.read_inputs()
