"""DRV8833 H-bridge chips, brushed gear motors and their quadrature encoders, as physics.

Knows the DRV8833 truth table, its fault pin and over-current protection, and a first-order DC
motor; it reads PWM duties and the nSLEEP level off the simulated pins and feeds the encoder
counters, and knows nothing of the firmware that set them.

Motor model (per wheel, averaged over the 20 kHz PWM period). With the bridge's IN1/IN2
duties d1, d2 the period splits into drive (|d1 - d2|, sign = direction), brake
(min(d1, d2): both low sides on) and coast (1 - max(d1, d2): Hi-Z)::

    V      = VM (the battery, present only with both relays closed)
    ke     = V_nom / w_nl          back-EMF constant
    R      = V_nom / I_stall       winding resistance
    active = |drive| + brake                       (time the winding is connected)
    i_w    = (drive * V / active - ke * w) / R      (inductance smooths it over the period)
    dw/dt  = (drive * w_nl(V) - active * w) / tau - coast * w / tau_coast
    i_sup  = |drive| * (s * i_w + I_0)              (what the INA219 shunt carries)

so slow-decay PWM gives a speed linear in duty with the supply current falling to the
no-load share at steady state, and fast decay lets the wheel coast down. A jammed wheel
(``jammed``) stays at 0 and draws stall current V / R at full duty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_ref.board import MotorPins
from firmware_ref.drivers.encoders import COUNTS_PER_WHEEL_REV
from firmware_ref.hal import Clock
from rig.sim.gpio import SimDigitalOut, SimPulseCounter

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class MotorParams:
    """A 30:1 gear motor with an 11 PPR encoder, as seen at the wheel."""

    nominal_v: float = 7.4
    no_load_speed_radps: float = 45.0  # at nominal_v, full duty (~430 rpm, 1.35 m/s rim)
    stall_current_a: float = 0.9
    no_load_current_a: float = 0.10
    tau_s: float = 0.050  # electromechanical time constant under drive or brake
    coast_tau_s: float = 0.250  # spin-down by friction alone
    counts_per_rev: int = COUNTS_PER_WHEEL_REV


@dataclass(frozen=True)
class Drv8833Params:
    ocp_threshold_a: float = 2.0  # I_OCP minimum per bridge
    ocp_retry_us: int = 1_600  # t_RETRY: outputs off and nFAULT low, then auto-retry
    uvlo_v: float = 2.6  # VM under-voltage lockout: outputs off (nFAULT not asserted)
    wake_us: int = 1_000  # nSLEEP high to outputs active


class SimMotor:
    """One wheel: speed state, supply current, encoder feed."""

    def __init__(self, name: str, counter: SimPulseCounter, params: MotorParams) -> None:
        self.name = name
        self.counter = counter
        self.p = params
        self.speed_radps = 0.0
        self.supply_current_a = 0.0
        self.winding_current_a = 0.0
        self.jammed = False
        self.drive = 0.0
        self.brake = 0.0
        self.coast = 1.0
        self._ke = params.nominal_v / params.no_load_speed_radps  # back-EMF, V per rad/s
        self._r = params.nominal_v / params.stall_current_a  # winding resistance, ohm
        self._w_per_v = params.no_load_speed_radps / params.nominal_v
        self._counts_per_rad = params.counts_per_rev / TWO_PI

    def step(self, dt_s: float, drive: float, brake: float, coast: float, vm: float) -> None:
        p = self.p
        self.drive, self.brake, self.coast = drive, brake, coast
        w = 0.0 if self.jammed else self.speed_radps
        mag = abs(drive)
        active = mag + brake
        # The winding inductance smooths the current over a 50 us PWM period, so during the
        # active (drive + brake) time it sees the average voltage drive * V / active.
        i_w = (drive * vm / active - self._ke * w) / self._r if active > 0 else 0.0
        if not self.jammed:
            w_nl = self._w_per_v * vm
            dw = (drive * w_nl - active * w) / p.tau_s - coast * w / p.coast_tau_s
            w += dw * dt_s
            if -1e-6 < w < 1e-6:
                w = 0.0
        self.speed_radps = w
        self.winding_current_a = i_w
        # Only the drive phase draws from the supply; friction adds the no-load current.
        sign = 1.0 if drive >= 0 else -1.0
        self.supply_current_a = mag * (sign * i_w + p.no_load_current_a)
        if w:
            self.counter.add_counts(w * dt_s * self._counts_per_rad)


class SimDrv8833:
    """One DRV8833: two bridges, the shared nSLEEP, an open-drain nFAULT, OCP and UVLO."""

    def __init__(
        self,
        name: str,
        clock: Clock,
        pins: tuple[MotorPins, MotorPins],
        motors: tuple[SimMotor, SimMotor],
        nsleep: SimDigitalOut,
        params: Drv8833Params | None = None,
    ) -> None:
        self.name = name
        self._clock = clock
        self.pins = pins
        self.motors = motors
        self._nsleep = nsleep
        self.p = params or Drv8833Params()
        self._awake_since_us: int | None = clock.now_us() if nsleep.level() else None
        nsleep.on_change(self._on_nsleep)
        self._fault_until_us = 0
        self._fault_permanent = False
        self._ocp_until_us = 0
        self.ocp_trips = 0

    def _on_nsleep(self, level: bool) -> None:
        self._awake_since_us = self._clock.now_us() if level else None
        if not level:
            self._ocp_until_us = 0  # sleep resets the fault logic

    # -- faults ---------------------------------------------------------------------------
    def inject_fault(self, duration_us: int | None) -> None:
        """Hold nFAULT low (and the outputs off, as a real fault does) for ``duration_us``,
        or until :meth:`clear_fault` when ``None``."""
        if duration_us is None:
            self._fault_permanent = True
        elif duration_us < 0:
            raise ValueError(f"fault duration must not be negative, got {duration_us} us")
        else:
            self._fault_until_us = max(self._fault_until_us, self._clock.now_us() + duration_us)

    def clear_fault(self) -> None:
        self._fault_permanent = False
        self._fault_until_us = 0
        self._ocp_until_us = 0

    def nfault_asserted(self) -> bool:
        now = self._clock.now_us()
        return self._fault_permanent or now < self._fault_until_us or now < self._ocp_until_us

    def fault_release_us(self) -> int | None:
        """When a timed fault ends (for an exact refresh of the line), None if none pending."""
        now = self._clock.now_us()
        pending = [t for t in (self._fault_until_us, self._ocp_until_us) if t > now]
        return max(pending) if pending else None

    @property
    def awake(self) -> bool:
        since = self._awake_since_us
        return since is not None and self._clock.now_us() - since >= self.p.wake_us

    # -- physics --------------------------------------------------------------------------
    @staticmethod
    def bridge_phases(in1: float, in2: float) -> tuple[float, float, float]:
        """(signed drive, brake, coast) fractions of a PWM period for IN1/IN2 duties."""
        return in1 - in2, min(in1, in2), 1.0 - max(in1, in2)

    def outputs_enabled(self, vm: float) -> bool:
        return self.awake and vm >= self.p.uvlo_v and not self.nfault_asserted()

    def step(self, dt_s: float, vm: float) -> None:
        enabled = self.outputs_enabled(vm)
        for pins, motor in zip(self.pins, self.motors, strict=True):
            if enabled:
                drive, brake, coast = self.bridge_phases(pins.in1.duty(), pins.in2.duty())
            else:
                drive, brake, coast = 0.0, 0.0, 1.0
            motor.step(dt_s, drive, brake, coast, vm if enabled else 0.0)
            if enabled and abs(motor.winding_current_a) > self.p.ocp_threshold_a:
                self.ocp_trips += 1
                self._ocp_until_us = self._clock.now_us() + self.p.ocp_retry_us

    def supply_current_a(self) -> float:
        return sum(m.supply_current_a for m in self.motors)
