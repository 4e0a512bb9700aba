"""SimBoard: every simulated part of the robot's board, wired as on the schematic.

Builds the chips, relay, motors, button, sensors and world, registers the physics tick on the
firmware's scheduler and hands the firmware a :class:`firmware_ref.board.BoardIO`; it also
offers the bench's fault-injection and ground-truth API. It knows nothing of the firmware's
internals (only the pins and buses it exposes).

Power path: 2S Li-ion pack (7.4 V, 50 mohm) -> INA219 shunt (0.01 ohm) -> K1 NO -> K2 NO ->
DRV8833 VM. The I2C chips run from the 3.3 V regulator, which drops out below ~4.0 V on the
pack: a brown-out under that resets the MCP23017, the INA219 and the BNO055 (the ESP32's own
brown-out reset is the emulator's business). Physics runs every ``physics_period_us``
(1 ms) on the scheduler; relay contacts, nFAULT lines and the INA219's conversions are
evaluated from the clock at the instant they are read, so they are exact between ticks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from firmware_ref.board import (
    BNO055_ADDR,
    INA219_ADDR,
    MCP23017_ADDR,
    MCP_PIN_NFAULT_DRV0,
    MCP_PIN_NFAULT_DRV1,
    MCP_PIN_RELAY_FB_K1,
    MCP_PIN_RELAY_FB_K2,
    BoardIO,
    MotorPins,
)
from firmware_ref.hal import Clock, Flash
from firmware_ref.motion.mecanum import WheelSpeeds
from firmware_ref.scheduler import Scheduler, Timer
from rig.sim.bno055 import SimBno055
from rig.sim.button import SimButton
from rig.sim.flash import MemoryFlash
from rig.sim.gpio import SimDigitalIn, SimDigitalOut, SimEchoTimer, SimPulseCounter, SimPwmOut
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.ina219 import SimIna219
from rig.sim.mcp23017 import PORT_A, SimMcp23017
from rig.sim.motors import MotorParams, SimDrv8833, SimMotor
from rig.sim.relay import RelayChannel, RelayChannelState, RelayFailure, SimRelay
from rig.sim.ultrasonic import SimUltrasonic
from rig.sim.world import Pose, World

PHYSICS_PERIOD_US = 1_000
MAX_SUBSTEP_US = 2_000  # a late tick on a real clock is split so the Euler steps stay stable
BATTERY_NOMINAL_V = 7.4
BATTERY_INTERNAL_OHMS = 0.05
CHIP_RESET_BELOW_V = 4.0
MOTOR_NAMES = ("FL", "FR", "RL", "RR")


class SimBattery:
    """The pack: open-circuit voltage, sag under load, and injected brown-outs."""

    def __init__(
        self,
        clock: Clock,
        nominal_v: float = BATTERY_NOMINAL_V,
        internal_ohms: float = BATTERY_INTERNAL_OHMS,
    ) -> None:
        self._clock = clock
        self.nominal_v = nominal_v
        self.internal_ohms = internal_ohms
        self._brownout_v: float | None = None
        self._brownout_until_us: int | None = None

    def brownout(self, volts: float, duration_us: int | None) -> None:
        if not math.isfinite(volts) or volts < 0:
            raise ValueError(f"brown-out voltage must be >= 0 V, got {volts}")
        if duration_us is not None and duration_us <= 0:
            raise ValueError(f"brown-out duration must be positive, got {duration_us} us")
        self._brownout_v = volts
        self._brownout_until_us = (
            None if duration_us is None else self._clock.now_us() + duration_us
        )

    def clear_brownout(self) -> None:
        self._brownout_v = None
        self._brownout_until_us = None

    def open_circuit_v(self) -> float:
        if self._brownout_v is not None:
            until = self._brownout_until_us
            if until is None or self._clock.now_us() < until:
                return min(self.nominal_v, self._brownout_v)
            self.clear_brownout()
        return self.nominal_v

    def terminal_v(self, load_a: float) -> float:
        return max(0.0, self.open_circuit_v() - load_a * self.internal_ohms)


def _pulls_low(asserted: Callable[[], bool]) -> Callable[[], bool | None]:
    """An open-drain / contact-to-GND line: low while ``asserted()``, released otherwise."""

    def level() -> bool | None:
        return False if asserted() else None

    return level


@dataclass(frozen=True)
class MotorOutput:
    """What one bridge actually applies to its motor right now."""

    in1: float
    in2: float
    drive: float  # signed fraction of the period driven (+ forward)
    mode: str  # "forward", "reverse", "brake", "coast"
    powered: bool  # the bridge is enabled and has motor power


class SimBoard:
    """The whole simulated robot board on ``clock`` and ``scheduler``."""

    def __init__(
        self,
        clock: Clock,
        scheduler: Scheduler,
        flash: Flash | None = None,
        seed: int = 0,
        physics_period_us: int = PHYSICS_PERIOD_US,
        motor_params: MotorParams | None = None,
        button_bounce: bool = True,
    ) -> None:
        self.clock = clock
        self.scheduler = scheduler
        self.seed = seed
        params = motor_params or MotorParams()
        self.bus = SimI2CBus()
        self.world = World()
        self.battery = SimBattery(clock)

        # ESP32 pins
        self.estop_pin = SimDigitalIn(level=False)
        self.relay_coil_pins = (SimDigitalOut(), SimDigitalOut())
        self.nsleep_pin = SimDigitalOut()
        self.motor_pins = tuple(MotorPins(SimPwmOut(), SimPwmOut()) for _ in range(4))
        self.counters = tuple(SimPulseCounter() for _ in range(4))

        # relay and button
        self.relay = SimRelay(clock)
        for coil_pin, channel in zip(self.relay_coil_pins, self.relay.channels, strict=True):
            coil_pin.on_change(channel.set_commanded)
        self.button = SimButton(
            scheduler, self.estop_pin, self.relay.set_coil_supply, seed=seed, bounce=button_bounce
        )

        # motors and drivers
        self.motors = tuple(
            SimMotor(name, counter, params)
            for name, counter in zip(MOTOR_NAMES, self.counters, strict=True)
        )
        p = self.motor_pins
        self.drivers = (
            SimDrv8833(
                "DRV8833#0", clock, (p[0], p[1]), (self.motors[0], self.motors[1]), self.nsleep_pin
            ),
            SimDrv8833(
                "DRV8833#1", clock, (p[2], p[3]), (self.motors[2], self.motors[3]), self.nsleep_pin
            ),
        )
        self._motor_supply_a = 0.0
        # loads outside the board on the motor supply (a bench's load steps), in amps now
        self._supply_loads: list[Callable[[], float]] = []

        # I2C chips
        self.mcp = SimMcp23017()
        self.ina = SimIna219(
            clock,
            lambda: self._motor_supply_a + self.external_load_a(),
            lambda: self.battery.terminal_v(self._drawn_a()),
        )
        self.imu = SimBno055(clock, self.world)
        self.bus.attach(MCP23017_ADDR, self.mcp)
        self.bus.attach(INA219_ADDR, self.ina)
        self.bus.attach(BNO055_ADDR, self.imu)
        # Both kinds of line pull the pin to GND when asserted and release it otherwise.
        self.mcp.connect_pin(
            PORT_A, MCP_PIN_NFAULT_DRV0, _pulls_low(self.drivers[0].nfault_asserted)
        )
        self.mcp.connect_pin(
            PORT_A, MCP_PIN_NFAULT_DRV1, _pulls_low(self.drivers[1].nfault_asserted)
        )
        self.mcp.connect_pin(
            PORT_A, MCP_PIN_RELAY_FB_K1, _pulls_low(self.relay.channels[0].mirror_closed)
        )
        self.mcp.connect_pin(
            PORT_A, MCP_PIN_RELAY_FB_K2, _pulls_low(self.relay.channels[1].mirror_closed)
        )

        self.ultrasonic = SimUltrasonic(self.world)
        self.echo = SimEchoTimer(clock, self.ultrasonic)
        self.flash: Flash = flash if flash is not None else MemoryFlash()

        m = self.motor_pins
        self.io = BoardIO(
            clock=clock,
            i2c=self.bus,
            estop_button=self.estop_pin,
            relay_coils=self.relay_coil_pins,
            driver_nsleep=self.nsleep_pin,
            motors=(m[0], m[1], m[2], m[3]),
            encoders=(self.counters[0], self.counters[1], self.counters[2], self.counters[3]),
            ultrasonic=self.echo,
            flash=self.flash,
        )
        self.physics_period_us = physics_period_us
        self._last_physics_us = clock.now_us()
        self._physics_timer: Timer = scheduler.call_every(
            physics_period_us, self._physics_tick, name="sim_physics"
        )

    # -- physics ----------------------------------------------------------------------
    def _physics_tick(self) -> None:
        now = self.clock.now_us()
        elapsed = now - self._last_physics_us
        self._last_physics_us = now
        if elapsed <= 0:
            return
        if self._at_rest():
            # an Euler step from rest with no drive changes nothing (an exact fixed point), so
            # a parked robot costs only the MCP23017's interrupt sampling below
            self.mcp.sample_inputs()
            return
        steps = -(-elapsed // MAX_SUBSTEP_US)
        dt_s = elapsed / steps / 1e6
        for _ in range(steps):
            self._step(dt_s)
        self.mcp.sample_inputs()

    def _at_rest(self) -> bool:
        """Whether a physics step would leave every state exactly as it is: no wheel turning,
        no winding or supply current, no bridge driving (IN1 == IN2 gives zero drive however
        the pins brake or coast), the base still and clear of the wall. Anything that could
        start motion (a duty, a relay, a fault) acts through these, so it is seen at the next
        tick."""
        for motor in self.motors:
            if motor.speed_radps or motor.winding_current_a or motor.supply_current_a:
                return False
        for pins in self.motor_pins:
            if pins.in1.duty() != pins.in2.duty():
                return False
        return self.world.still()

    def _drawn_a(self) -> float:
        """Everything the pack delivers: motors, external loads, injected current."""
        return self._motor_supply_a + self.external_load_a() + self.ina.injected_current_a()

    def add_supply_load(self, amps: Callable[[], float]) -> None:
        """Attach a load outside the board to the motor supply (``amps()`` asked at each
        reading, so it switches exactly when it is switched); the INA219 sees it."""
        self._supply_loads.append(amps)

    def external_load_a(self) -> float:
        return sum(load() for load in self._supply_loads)

    def _step(self, dt_s: float) -> None:
        vbat = self.battery.terminal_v(self._drawn_a())
        vm = vbat if self.relay.motor_power_closed() else 0.0
        for drv in self.drivers:
            drv.step(dt_s, vm)
        self._motor_supply_a = sum(drv.supply_current_a() for drv in self.drivers)
        self.world.step(dt_s, self.wheel_speeds_radps())

    def stop(self) -> None:
        """Stop the physics tick (the board is being torn down)."""
        self._physics_timer.cancel()

    # -- fault injection --------------------------------------------------------------
    def relay_fail(self, channel: int, failure: RelayFailure) -> None:
        """Make K1 (0) or K2 (1) fail: stuck_open, stuck_closed or welded."""
        self._relay(channel).inject(failure)

    def relay_clear(self, channel: int) -> None:
        self._relay(channel).clear()

    def nfault_inject(self, driver: int, duration_us: int | None = None) -> None:
        """Pull DRV8833 ``driver``'s nFAULT low for ``duration_us`` (None: until cleared)."""
        self._driver(driver).inject_fault(duration_us)

    def nfault_inject_cycles(self, driver: int, cycles: int, period_us: int) -> None:
        """nFAULT low for ``cycles`` control periods of ``period_us``."""
        if cycles <= 0 or period_us <= 0:
            raise ValueError(f"cycles and period must be positive, got {cycles} x {period_us} us")
        self._driver(driver).inject_fault(cycles * period_us)

    def nfault_clear(self, driver: int) -> None:
        self._driver(driver).clear_fault()

    def inject_current(self, amps: float) -> None:
        self.ina.inject_current(amps)

    def inject_current_ramp(self, start_a: float, end_a: float, duration_us: int) -> None:
        self.ina.inject_current_ramp(start_a, end_a, duration_us)

    def clear_injected_current(self) -> None:
        self.ina.clear_injected_current()

    def brownout(self, volts: float, duration_us: int | None) -> None:
        """Battery sags to ``volts`` for ``duration_us``; below 4.0 V the I2C chips reset."""
        self.battery.brownout(volts, duration_us)
        if volts < CHIP_RESET_BELOW_V:
            self.mcp.power_on_reset()
            self.ina.reset()
            self.imu.power_on()

    def clear_brownout(self) -> None:
        self.battery.clear_brownout()

    def i2c_nack(self, address: int, transactions: int | None = None) -> None:
        self.bus.inject_nack(address, transactions)

    def i2c_clear_nack(self, address: int | None = None) -> None:
        self.bus.clear_nack(address)

    def jam_motor(self, index: int, jammed: bool = True) -> None:
        """Lock a wheel's gearbox: zero speed, stall current while driven."""
        self.motors[index].jammed = jammed

    def press_button(self) -> None:
        self.button.press()

    def release_button(self) -> None:
        self.button.release()

    def set_obstacle_distance(self, distance_m: float | None) -> None:
        self.world.set_obstacle_distance(distance_m)

    def _relay(self, channel: int) -> RelayChannel:
        if channel not in (0, 1):
            raise ValueError(f"relay channel must be 0 (K1) or 1 (K2), got {channel}")
        return self.relay.channels[channel]

    def _driver(self, driver: int) -> SimDrv8833:
        if driver not in (0, 1):
            raise ValueError(f"DRV8833 index must be 0 (front) or 1 (rear), got {driver}")
        return self.drivers[driver]

    # -- ground truth -----------------------------------------------------------------
    @property
    def motor_power_present(self) -> bool:
        return self.relay.motor_power_closed() and self.battery.terminal_v(0.0) > 0

    def motor_output(self, index: int) -> MotorOutput:
        pins = self.motor_pins[index]
        drv = self.drivers[0 if index < 2 else 1]
        in1, in2 = pins.in1.duty(), pins.in2.duty()
        vm = self.battery.terminal_v(0.0) if self.relay.motor_power_closed() else 0.0
        powered = drv.outputs_enabled(vm) and vm > 0
        drive, brake, _ = SimDrv8833.bridge_phases(in1, in2) if powered else (0.0, 0.0, 1.0)
        if drive > 0:
            mode = "forward"
        elif drive < 0:
            mode = "reverse"
        else:
            mode = "brake" if brake > 0 else "coast"
        return MotorOutput(in1, in2, drive, mode, powered)

    def motor_drive_duties(self) -> tuple[float, float, float, float]:
        """Signed drive actually reaching each motor (0 without power, asleep or faulted)."""
        fl, fr, rl, rr = (self.motor_output(i).drive for i in range(4))
        return fl, fr, rl, rr

    def relay_state(self, channel: int) -> RelayChannelState:
        return self._relay(channel).state()

    def wheel_speeds_radps(self) -> WheelSpeeds:
        fl, fr, rl, rr = (m.speed_radps for m in self.motors)
        return WheelSpeeds(fl, fr, rl, rr)

    def encoder_counts(self) -> tuple[int, int, int, int]:
        """Unwrapped edge counts per wheel (the PCNT registers hold these mod 2^16)."""
        fl, fr, rl, rr = (c.total_counts for c in self.counters)
        return fl, fr, rl, rr

    @property
    def ina_true_current_a(self) -> float:
        return self.ina.true_current_a()

    @property
    def motor_supply_current_a(self) -> float:
        return self._motor_supply_a

    @property
    def battery_voltage_v(self) -> float:
        return self.battery.terminal_v(self._drawn_a())

    @property
    def pose(self) -> Pose:
        return self.world.pose

    @property
    def obstacle_distance_m(self) -> float | None:
        return self.world.obstacle_distance_m()

    @property
    def button_pressed(self) -> bool:
        return self.button.pressed
