"""The emulator's "stall" fault: the simulated board holds the firmware's control task back.

A fault of the board around the firmware (a task starved by a higher-priority one), not a
feature of the firmware, so it lives here and reaches the firmware only through its public
scheduler and control timer.
"""

from __future__ import annotations

import math

from firmware_ref.firmware import Firmware
from firmware_ref.hal import ms


def stall_control_loop(firmware: Firmware, duration_ms: float) -> None:
    """Hold the control task for ``duration_ms`` (the watchdog keeps running on its own
    one-shot, as a hardware timer would)."""
    if firmware.control_timer is None:
        raise RuntimeError("the control loop is not running; call boot() first")
    if not math.isfinite(duration_ms) or duration_ms <= 0:
        raise ValueError(f"stall duration must be a positive number of ms, got {duration_ms}")
    firmware.scheduler.postpone(firmware.control_timer, firmware.clock.now_us() + ms(duration_ms))
