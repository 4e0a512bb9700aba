"""The bench's fault and instrument board, simulated: its two MCP23017s, its INA219 and its two
ADS1115 duty meters on a bench-side I2C bus, wired to a SimBoard's signals as
docs/bench-wiring.md wires the real one.

The output chip's latches pull the DUT's nFAULT lines, force its relay-mirror loops, switch
load resistors onto its motor supply, open its E-stop loop and switch its supply off; the
sense chip, the current monitor and the duty ADCs (each motor's terminals through a divider
and an RC low-pass) read the DUT from outside. Lines are evaluated when they
are read, so they are exact at any instant. It knows the wiring and the chips' pins, nothing
of the fault board's driver (rig/faultboard.py drives it through :class:`SimSMBus`).
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_ref.board import (
    MCP_PIN_NFAULT_DRV0,
    MCP_PIN_NFAULT_DRV1,
    MCP_PIN_RELAY_FB_K1,
    MCP_PIN_RELAY_FB_K2,
)
from rig import faultboard as fb
from rig.sim.ads1115 import SimAds1115
from rig.sim.board import SimBoard
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.ina219 import SimIna219
from rig.sim.mcp23017 import PORT_A, PORT_B, Reg, SimMcp23017
from rig.sim.motors import SimDrv8833
from rig.sim.relay import RelayChannel
from rig.sim.smbus_transport import SimSMBus

# an opto on the motor terminals conducts once the filtered PWM average passes this duty
DIRECTION_SENSE_MIN_DUTY = 0.05
BENCH_SUPPLY_V = fb.NOMINAL_SUPPLY_V


class _OutputMcp23017(SimMcp23017):
    """The output chip, telling the wiring when an output pin changes level."""

    def __init__(self, on_change: Callable[[int, int, bool], None]) -> None:
        self._on_change = on_change
        super().__init__()

    def _outputs(self, port: int) -> int:
        regs = self._regs[port]
        return regs[Reg.OLAT] & ~regs[Reg.IODIR] & 0xFF

    def write_register(self, kind: Reg, port: int, value: int) -> None:
        before = self._outputs(port)
        super().write_register(kind, port, value)
        after = self._outputs(port)
        for pin in range(8):
            if (before ^ after) >> pin & 1:
                self._on_change(port, pin, bool(after >> pin & 1))


def _low_when(asserted: Callable[[], bool]) -> Callable[[], bool | None]:
    """An opto or MOSFET to GND: pulls the line low while ``asserted()``, else releases it."""

    def level() -> bool | None:
        return False if asserted() else None

    return level


class SimBenchBoard:
    """The fault and instrument board on its own bus, wired to ``sim``.

    ``on_supply(False)`` / ``on_supply(True)`` is called when the DUT supply switch opens /
    closes (the emulator powers its board off and boots it again).
    """

    def __init__(self, sim: SimBoard, on_supply: Callable[[bool], None] | None = None) -> None:
        self.sim = sim
        self._on_supply = on_supply
        self.supply_on = True
        self.bus = SimI2CBus()
        self.outputs = _OutputMcp23017(self._output_changed)
        self.senses = SimMcp23017()
        self.monitor = SimIna219(sim.clock, self._supply_current_a, self._supply_voltage_v,
                                 shunt_ohms=fb.MONITOR_SHUNT_OHMS)
        self.bus.attach(fb.FAULTBOARD_ADDR, self.outputs)
        self.bus.attach(fb.SENSE_ADDR, self.senses)
        self.bus.attach(fb.MONITOR_ADDR, self.monitor)
        self.duty_adcs = tuple(
            SimAds1115(sim.clock, [self._terminal_input(motor, terminal)
                                   for motor in motors for terminal in (1, 2)])
            for motors in fb.DUTY_ADC_MOTORS
        )
        for address, adc in zip(fb.DUTY_ADC_ADDRS, self.duty_adcs, strict=True):
            self.bus.attach(address, adc)
        self._wire_dut_lines()
        self._wire_senses()
        sim.add_supply_load(self._load_current_a)

    def smbus(self, run: Callable[[Callable[[], object]], object] | None = None) -> SimSMBus:
        """An smbus2-compatible handle on this bench bus (``run``: where transactions run)."""
        return SimSMBus(self.bus, run)

    # -- what the output chip does to the DUT ----------------------------------------------------
    def _out(self, port: int, pin: int) -> bool:
        return self.outputs.pin_output(port, pin) is True

    def _wire_dut_lines(self) -> None:
        sim = self.sim
        dut = sim.mcp
        for pin, driver, bit in ((MCP_PIN_NFAULT_DRV0, sim.drivers[0], fb.NFAULT_FRONT),
                                 (MCP_PIN_NFAULT_DRV1, sim.drivers[1], fb.NFAULT_REAR)):
            def nfault(driver: SimDrv8833 = driver, bit: int = bit) -> bool:
                return driver.nfault_asserted() or self._out(PORT_A, bit)

            dut.connect_pin(PORT_A, pin, _low_when(nfault))
        for pin, channel, force_open, force_closed in (
            (MCP_PIN_RELAY_FB_K1, sim.relay.channels[0], fb.K1_MIRROR_FORCE_OPEN,
             fb.K1_MIRROR_FORCE_CLOSED),
            (MCP_PIN_RELAY_FB_K2, sim.relay.channels[1], fb.K2_MIRROR_FORCE_OPEN,
             fb.K2_MIRROR_FORCE_CLOSED),
        ):
            def mirror(channel: RelayChannel = channel, force_open: int = force_open,
                       force_closed: int = force_closed) -> bool | None:
                # the shorting switch sits across the whole loop, so it wins
                if self._out(PORT_A, force_closed):
                    return False
                if self._out(PORT_A, force_open):
                    return None
                return False if channel.mirror_closed() else None

            dut.connect_pin(PORT_A, pin, mirror)

    def _load_current_a(self) -> float:
        """The switched load resistors draw from VM, after K1 and K2 (so a trip cuts them)."""
        sim = self.sim
        if not self.supply_on or not sim.relay.motor_power_closed():
            return 0.0
        volts = sim.battery.open_circuit_v()
        return sum(
            volts / (step.ohms + sim.battery.internal_ohms)
            for step in fb.LOAD_STEPS.values() if self._out(PORT_B, step.bit)
        )

    def _output_changed(self, port: int, pin: int, high: bool) -> None:
        if port == PORT_B and pin == fb.ESTOP_LOOP_OPEN:
            # the loop relay's contact is in series with the button's two NC poles: opening it
            # is electrically a press (modelled by the button's own contacts, bounce and all)
            if high:
                self.sim.press_button()
            else:
                self.sim.release_button()
        elif port == PORT_B and pin == fb.DUT_SUPPLY_OFF:
            self.supply_on = not high
            if self._on_supply is not None:
                self._on_supply(self.supply_on)

    # -- what the sense chip and the monitor see ---------------------------------------------
    def _wire_senses(self) -> None:
        sim = self.sim
        for index in range(4):
            def forward(i: int = index) -> bool:
                return self.supply_on and sim.motor_output(i).drive > DIRECTION_SENSE_MIN_DUTY

            def reverse(i: int = index) -> bool:
                return self.supply_on and sim.motor_output(i).drive < -DIRECTION_SENSE_MIN_DUTY

            self.senses.connect_pin(PORT_A, fb.SENSE_MOTOR_FWD[index], _low_when(forward))
            self.senses.connect_pin(PORT_A, fb.SENSE_MOTOR_REV[index], _low_when(reverse))
        self.senses.connect_pin(PORT_B, fb.SENSE_MOTOR_SUPPLY, _low_when(
            lambda: self.supply_on and sim.motor_power_present))
        self.senses.connect_pin(PORT_B, fb.SENSE_K1_OUTPUT, _low_when(
            lambda: self.supply_on and sim.relay.channels[0].main_closed()))
        self.senses.connect_pin(PORT_B, fb.SENSE_ESTOP_LOOP, _low_when(
            lambda: not sim.button.contact_open))
        self.senses.connect_pin(PORT_B, fb.SENSE_DUT_SUPPLY, _low_when(lambda: self.supply_on))

    def _supply_current_a(self) -> float:
        """The monitor's shunt is in the DUT's battery input, before the supply switch."""
        return self.sim.ina.true_current_a() if self.supply_on else 0.0

    def _supply_voltage_v(self) -> float:
        return self.sim.battery_voltage_v if self.supply_on else BENCH_SUPPLY_V

    def terminal_average_v(self, motor: int, terminal: int) -> float:
        """The PWM average of one motor terminal (OUT1 or OUT2) to GND: the DRV8833 drives
        OUT1 for forward and OUT2 for reverse at the bridge's duty, from VM (the pack's
        terminal voltage under load, when K1 and K2 are closed)."""
        sim = self.sim
        if not self.supply_on or not sim.motor_power_present:
            return 0.0
        drive = sim.motor_output(motor).drive
        share = drive if terminal == 1 else -drive
        return max(0.0, share) * sim.battery_voltage_v

    def _terminal_input(self, motor: int, terminal: int) -> Callable[[], float]:
        """The ADC pin's voltage: the terminal through the divider (its RC settles in
        ~4 ms, not modelled: readings come tens of ms after a command)."""

        def volts() -> float:
            return self.terminal_average_v(motor, terminal) * fb.DUTY_DIVIDER_RATIO

        return volts
