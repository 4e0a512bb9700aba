"""DRV8833 driver: two dual H-bridge chips, four motors, signed duty per motor, brake / coast.

Knows the DRV8833 input truth table and the LEDC PWM outputs it drives; it knows nothing of
speed limits or safety states (the safety layer decides what to command).

Truth table (datasheet 7.3.1), per bridge::

    IN1 IN2 | OUT1 OUT2 | function
     0   0  |  Z    Z   | coast (fast decay)
     0   1  |  L    H   | reverse
     1   0  |  H    L   | forward
     1   1  |  L    L   | brake (slow decay)

PWM with a signed duty d (datasheet 7.3.2): fast decay drives IN1=d, IN2=0 (forward) or
IN1=0, IN2=|d| (reverse) and coasts in the off time; slow decay holds one input high and
PWMs the other with 1-|d|, braking in the off time (speed roughly linear in duty).
"""

from __future__ import annotations

import math
from enum import Enum

from firmware_ref.board import MotorPins
from firmware_ref.hal import DigitalOut

MOTOR_NAMES = ("FL", "FR", "RL", "RR")
CHIP_OF_MOTOR = (0, 0, 1, 1)  # FL, FR on DRV8833 #0; RL, RR on DRV8833 #1


class Decay(Enum):
    FAST = "fast"  # off time coasts
    SLOW = "slow"  # off time brakes


class Drv8833Motors:
    """The four motor bridges and the shared nSLEEP line.

    Starts with every bridge coasting and both chips asleep (outputs Hi-Z): nothing moves
    until the application calls :meth:`sleep` ``(False)`` and commands a duty.
    """

    def __init__(
        self,
        motors: tuple[MotorPins, MotorPins, MotorPins, MotorPins],
        nsleep: DigitalOut,
    ) -> None:
        self._motors = motors
        self._nsleep = nsleep
        self._duty = [0.0, 0.0, 0.0, 0.0]
        for index in range(4):
            self.coast(index)
        self.sleep(True)

    @staticmethod
    def _check_index(index: int) -> None:
        if not isinstance(index, int) or not 0 <= index < 4:
            raise ValueError(f"motor index must be 0..3 (FL, FR, RL, RR), got {index!r}")

    def _set_inputs(self, index: int, in1: float, in2: float) -> None:
        pins = self._motors[index]
        pins.in1.set_duty(in1)
        pins.in2.set_duty(in2)

    def set_motor(self, index: int, duty_signed: float, decay: Decay = Decay.SLOW) -> None:
        """Drive motor ``index`` at ``duty_signed`` in -1..1 (positive: forward).

        Raises ValueError for a non-finite or out-of-range duty (the safety layer never
        passes one; a bug must not turn into a PWM value).
        """
        self._check_index(index)
        if not isinstance(duty_signed, int | float) or not math.isfinite(duty_signed):
            raise ValueError(f"motor {MOTOR_NAMES[index]} duty must be finite, got {duty_signed}")
        if not -1.0 <= duty_signed <= 1.0:
            raise ValueError(
                f"motor {MOTOR_NAMES[index]} duty must be within -1..1, got {duty_signed}"
            )
        if not isinstance(decay, Decay):
            raise ValueError(f"decay must be Decay.FAST or Decay.SLOW, got {decay!r}")
        magnitude = abs(float(duty_signed))
        forward = duty_signed >= 0
        if decay is Decay.FAST:
            in1, in2 = (magnitude, 0.0) if forward else (0.0, magnitude)
        else:
            in1, in2 = (1.0, 1.0 - magnitude) if forward else (1.0 - magnitude, 1.0)
        self._set_inputs(index, in1, in2)
        self._duty[index] = float(duty_signed)

    def brake(self, index: int) -> None:
        """IN1 = IN2 = 1: both low-side FETs on, the winding shorted (fast stop)."""
        self._check_index(index)
        self._set_inputs(index, 1.0, 1.0)
        self._duty[index] = 0.0

    def coast(self, index: int) -> None:
        """IN1 = IN2 = 0: outputs Hi-Z, the wheel free-wheels."""
        self._check_index(index)
        self._set_inputs(index, 0.0, 0.0)
        self._duty[index] = 0.0

    def stop_all(self) -> None:
        """``motor_stop_all``: brake all four bridges (zero drive, windings shorted)."""
        for index in range(4):
            self.brake(index)

    motor_stop_all = stop_all

    def sleep(self, asleep: bool) -> None:
        """nSLEEP low puts both chips to sleep (outputs Hi-Z, fault logic reset)."""
        self._nsleep.write(not asleep)

    @property
    def asleep(self) -> bool:
        return not self._nsleep.level()

    def commanded_duty(self, index: int) -> float:
        """The signed drive duty last commanded (0.0 after brake/coast/stop_all)."""
        self._check_index(index)
        return self._duty[index]

    def is_stopped(self) -> bool:
        """True when no bridge is commanded to drive (braking or coasting, or asleep)."""
        return self.asleep or all(d == 0.0 for d in self._duty)
