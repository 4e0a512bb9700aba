"""The safety state machine's vocabulary: states, transition reasons, request results, records.

Plain enums and frozen records shared by the core, the firmware app and every channel; no
behaviour here and no knowledge of drivers, timers or transports.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class SafetyState(Enum):
    """The seed's states plus the ones the port needs; motors may run only in SAFETY_NORMAL."""

    SAFETY_SELF_TEST = "SAFETY_SELF_TEST"  # boot / post-service relay self-test running
    SAFETY_NORMAL = "SAFETY_NORMAL"
    SAFETY_ESTOPPED = "SAFETY_ESTOPPED"
    SAFETY_RECOVERY_PENDING = "SAFETY_RECOVERY_PENDING"
    SAFETY_DRIVER_FAULT = "SAFETY_DRIVER_FAULT"  # nFAULT, over-current, brown-out, INA219 lost
    SAFETY_THERMAL_SHUTDOWN = "SAFETY_THERMAL_SHUTDOWN"
    SAFETY_RELAY_FAULT = "SAFETY_RELAY_FAULT"  # permanent latch, left only by service


SAFETY_SELF_TEST = SafetyState.SAFETY_SELF_TEST
SAFETY_NORMAL = SafetyState.SAFETY_NORMAL
SAFETY_ESTOPPED = SafetyState.SAFETY_ESTOPPED
SAFETY_RECOVERY_PENDING = SafetyState.SAFETY_RECOVERY_PENDING
SAFETY_DRIVER_FAULT = SafetyState.SAFETY_DRIVER_FAULT
SAFETY_THERMAL_SHUTDOWN = SafetyState.SAFETY_THERMAL_SHUTDOWN
SAFETY_RELAY_FAULT = SafetyState.SAFETY_RELAY_FAULT


class SafetyReason(Enum):
    """Why the last transition happened (the console's "reason for the last transition")."""

    BOOT = "boot"
    SELF_TEST_PASSED = "relay self-test passed"
    RELAY_SELF_TEST_FAILED = "relay self-test failed"
    BUTTON_PRESSED = "E-stop button pressed"
    BUTTON_RELEASED = "E-stop button released"
    RESET_REQUESTED = "safety_reset requested"
    CONFIRMED = "safety_confirm_reset received"
    RECOVERY_TIMEOUT = "no confirmation within the recovery window"
    SOFT_STOP = "software stop requested"
    WATCHDOG = "control loop watchdog expired"
    RELAY_MISMATCH = "relay feedback disagrees with the coil command"
    RELAY_FAULT_ESCALATED = "relay fault limit reached"
    RELAY_FAULT_RESTORED = "relay fault latch restored from NVS"
    SERVICE_CLEARED = "relay fault cleared by service"
    NFAULT = "DRV8833 nFAULT asserted"
    OVERCURRENT = "motor supply over-current"
    BROWNOUT = "motor supply brown-out"
    POWER_MONITOR_FAILED = "INA219 unreadable"
    THERMAL_CRITICAL = "driver temperature estimate critical"


class CmdVelResult(Enum):
    """What cmd_vel_callback did with a command (returned to the channel that sent it)."""

    ACCEPTED = "accepted"
    CLAMPED = "clamped"  # accepted, scaled down to the speed limit
    NOT_NORMAL = "not_normal"  # refused: motors are inhibited in the current state
    INVALID = "invalid"  # non-finite component: treated as a stop command


class RequestResult(Enum):
    """Outcome of safety_reset / safety_confirm_reset / service requests."""

    ACCEPTED = "accepted"
    REFUSED_WRONG_STATE = "refused: not allowed in the current state"
    REFUSED_BUTTON_PRESSED = "refused: the E-stop button is pressed"
    REFUSED_CAUSE_ACTIVE = "refused: the fault that stopped the robot is still present"
    REFUSED_RELAY_FAULT = "refused: permanent relay fault, service required"
    REFUSED_TOO_LATE = "refused: the recovery window has closed"

    @property
    def ok(self) -> bool:
        return self is RequestResult.ACCEPTED


@dataclass(frozen=True)
class Transition:
    """One state change, as logged and published."""

    t_us: int
    from_state: SafetyState
    to_state: SafetyState
    reason: SafetyReason
    source: str = "firmware"
    detail: str = ""

    def describe(self) -> str:
        extra = f" ({self.detail})" if self.detail else ""
        return (
            f"{self.from_state.value} -> {self.to_state.value}: {self.reason.value}"
            f" [{self.source}]{extra}"
        )
