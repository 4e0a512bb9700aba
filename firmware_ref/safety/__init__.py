"""The safety subsystem of the firmware port: states, clamp, E-stop, watchdog, relay, nFAULT,
thermal, and the SafetyCore state machine that combines them (SAFE-* in docs/requirements.md).

Pure logic over the scheduler and an output sink; it knows nothing of drivers or channels.
"""

from firmware_ref.safety.clamp import (
    SpeedLimitAboveCapError,
    SpeedLimitError,
    max_rim_speed_mps,
    safety_clamp_speed,
    validate_speed_limit,
)
from firmware_ref.safety.core import (
    Command,
    CycleReadings,
    MotorOutputs,
    SafetyCore,
    SafetyCounters,
    SafetyStatus,
)
from firmware_ref.safety.state import (
    SAFETY_DRIVER_FAULT,
    SAFETY_ESTOPPED,
    SAFETY_NORMAL,
    SAFETY_RECOVERY_PENDING,
    SAFETY_RELAY_FAULT,
    SAFETY_SELF_TEST,
    SAFETY_THERMAL_SHUTDOWN,
    CmdVelResult,
    RequestResult,
    SafetyReason,
    SafetyState,
    Transition,
)
from firmware_ref.safety.thermal import PowerReading, ThermalModel

__all__ = [
    "SAFETY_DRIVER_FAULT",
    "SAFETY_ESTOPPED",
    "SAFETY_NORMAL",
    "SAFETY_RECOVERY_PENDING",
    "SAFETY_RELAY_FAULT",
    "SAFETY_SELF_TEST",
    "SAFETY_THERMAL_SHUTDOWN",
    "CmdVelResult",
    "Command",
    "CycleReadings",
    "MotorOutputs",
    "PowerReading",
    "RequestResult",
    "SafetyCore",
    "SafetyCounters",
    "SafetyReason",
    "SafetyState",
    "SafetyStatus",
    "SpeedLimitAboveCapError",
    "SpeedLimitError",
    "ThermalModel",
    "Transition",
    "max_rim_speed_mps",
    "safety_clamp_speed",
    "validate_speed_limit",
]
