"""Adapts the firmware application (firmware_ref.firmware.Firmware) to the ControlTarget protocol.

The one place that knows both the network result codes and the safety core's enums; the
channels themselves stay ignorant of the firmware. It knows nothing of transports.
"""

from __future__ import annotations

import math
from typing import Any

from firmware_ref.firmware import Firmware
from firmware_ref.net.control_interface import TargetStatus
from firmware_ref.net.control_proto import (
    MAX_TEST_HOOK_STALL_MS,
    ResultCode,
    TestHookKind,
    WireSafetyState,
    WireWifiState,
)
from firmware_ref.safety.clamp import SpeedLimitAboveCapError, SpeedLimitError
from firmware_ref.safety.state import CmdVelResult, RequestResult, SafetyState
from firmware_ref.wifi.manager import WifiStatus

# States in which an E-stop is what keeps the motors stopped (the button, the watchdog, or
# the permanent relay fault that cuts motor power); the others are NOT_NORMAL.
_ESTOP_STATES = frozenset({SafetyState.SAFETY_ESTOPPED, SafetyState.SAFETY_RELAY_FAULT})

_REQUEST_RESULTS: dict[RequestResult, ResultCode] = {
    RequestResult.ACCEPTED: ResultCode.ACCEPTED,
    RequestResult.REFUSED_WRONG_STATE: ResultCode.NOT_PENDING,
    RequestResult.REFUSED_BUTTON_PRESSED: ResultCode.ESTOPPED,
    RequestResult.REFUSED_CAUSE_ACTIVE: ResultCode.NOT_NORMAL,
    RequestResult.REFUSED_RELAY_FAULT: ResultCode.ESTOPPED,
    RequestResult.REFUSED_TOO_LATE: ResultCode.NOT_PENDING,
}


def _finite_or_nan(value: float | None) -> float:
    return float("nan") if value is None or not math.isfinite(value) else value


def _wifi_fields(wifi: WifiStatus | None) -> dict[str, Any]:
    if wifi is None:
        return {}
    return {
        "wifi_state": WireWifiState.from_name(wifi.state.value),
        "wifi_ssid": wifi.ssid,
        "wifi_rssi_dbm": wifi.rssi_dbm,
    }


class FirmwareControlTarget:
    """ControlTarget over a booted Firmware: every call goes through its safety core."""

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware

    def test_hook(self, source: str, hook: int, arg: int) -> ResultCode:
        """A TEST_HOOK request (docs/control-protocol.md): refused unless the build has
        CONFIG_ROBOT_TEST_HOOKS=y; a stall holds the control task, the watchdog keeps counting."""
        if not self.firmware.config.test_hooks:
            return ResultCode.NOT_ENABLED
        if hook == TestHookKind.PROBE:
            return ResultCode.ACCEPTED
        if hook == TestHookKind.STALL_CONTROL_LOOP:
            if not 0 < arg <= MAX_TEST_HOOK_STALL_MS:
                return ResultCode.INVALID_VALUE
            # the hook holds the firmware's own control task, as a starved task would be held;
            # the watchdog runs on its own one-shot and keeps counting
            timer = self.firmware.control_timer
            if timer is None:
                return ResultCode.NOT_NORMAL
            self.firmware.scheduler.postpone(timer, self.firmware.clock.now_us() + arg * 1000)
            return ResultCode.ACCEPTED
        return ResultCode.INVALID_VALUE

    def cmd_vel(self, source: str, vx_mps: float, vy_mps: float, wz_radps: float) -> ResultCode:
        result = self.firmware.cmd_vel_callback(source, vx_mps, vy_mps, wz_radps)
        match result:
            case CmdVelResult.ACCEPTED:
                return ResultCode.ACCEPTED
            case CmdVelResult.CLAMPED:
                return ResultCode.CLAMPED
            case CmdVelResult.INVALID:
                return ResultCode.INVALID_VALUE
            case CmdVelResult.NOT_NORMAL:
                if self.firmware.core.state in _ESTOP_STATES:
                    return ResultCode.ESTOPPED
                return ResultCode.NOT_NORMAL

    def request_reset(self, source: str) -> ResultCode:
        return self._request(self.firmware.safety_reset(source))

    def confirm_reset(self, source: str) -> ResultCode:
        return self._request(self.firmware.safety_confirm_reset(source))

    def soft_stop(self, source: str) -> ResultCode:
        return self._request(self.firmware.soft_stop(source))

    def set_speed_limit(self, source: str, speed_limit_mps: float) -> ResultCode:
        try:
            self.firmware.safety_set_speed_limit(speed_limit_mps, source)
        except SpeedLimitAboveCapError:
            return ResultCode.REFUSED_ABOVE_CAP
        except SpeedLimitError:
            return ResultCode.INVALID_VALUE
        return ResultCode.ACCEPTED

    @staticmethod
    def _request(result: RequestResult) -> ResultCode:
        return _REQUEST_RESULTS.get(result, ResultCode.REFUSED)

    def status(self) -> TargetStatus:
        status = self.firmware.status()
        safety = status.safety
        power = safety.power
        age_us = safety.last_command_age_us
        counters = safety.counters
        return TargetStatus(
            uptime_us=status.uptime_us,
            state=WireSafetyState.from_name(safety.state.value),
            reason=safety.reason.value,
            estop_active=safety.estop_active,
            speed_limit_mps=safety.speed_limit_mps,
            motor_duty=(
                safety.wheel_duties.fl,
                safety.wheel_duties.fr,
                safety.wheel_duties.rl,
                safety.wheel_duties.rr,
            ),
            wheel_radps=(
                status.wheel_speeds_radps.fl,
                status.wheel_speeds_radps.fr,
                status.wheel_speeds_radps.rl,
                status.wheel_speeds_radps.rr,
            ),
            range_m=_finite_or_nan(status.range_m),
            temperature_c=_finite_or_nan(safety.temperature_c),
            bus_voltage_v=_finite_or_nan(None if power is None else power.bus_voltage_v),
            current_a=_finite_or_nan(None if power is None else power.current_a),
            heading_deg=_finite_or_nan(status.heading_deg),
            last_cmd_age_ms=None if age_us is None else age_us // 1000,
            control_ticks=counters.ticks,
            cmds_accepted=counters.cmd_accepted,
            cmds_clamped=counters.cmd_clamped,
            cmds_refused=counters.cmd_refused + counters.cmd_invalid,
            **_wifi_fields(status.wifi),
        )
