"""What the network channels need from the firmware: the ControlTarget protocol and its status.

The DTLS server and the plaintext handler call only this protocol, so they stay ignorant of the
safety core; the emulator adapts ``firmware_ref.firmware.Firmware`` to it (mapping below).

Mapping to the firmware application (one adapter, written where both are known)::

    ControlTarget.cmd_vel(source, vx, vy, wz) -> Firmware.cmd_vel_callback(source, vx, vy, wz)
    ControlTarget.request_reset(source)       -> Firmware.safety_reset()
    ControlTarget.confirm_reset(source)       -> Firmware.safety_confirm_reset()
    ControlTarget.set_speed_limit(source, v)  -> Firmware.safety_set_speed_limit(v) (persists)
    ControlTarget.soft_stop(source)           -> Firmware.soft_stop()
    ControlTarget.status()                    -> Firmware.status(), converted to TargetStatus

Each call returns a :class:`~firmware_ref.net.control_proto.ResultCode`; the adapter maps the
firmware's own result enum onto it (ACCEPTED, CLAMPED, ESTOPPED, NOT_NORMAL, INVALID_VALUE,
REFUSED_ABOVE_CAP, NOT_PENDING). Every safety rule (clamp, E-stop priority, cmd_vel timeout)
lives behind this protocol, so no channel can bypass it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from firmware_ref.net.control_proto import (
    NO_COMMAND_AGE,
    ResultCode,
    Telemetry,
    TelemetryFlag,
    WireSafetyState,
    WireWifiState,
)


@dataclass(frozen=True)
class TargetStatus:
    """The firmware's state as the channels report it in telemetry and replies."""

    uptime_us: int
    state: WireSafetyState
    reason: str
    estop_active: bool
    speed_limit_mps: float
    motor_duty: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    wheel_radps: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    range_m: float = float("nan")
    temperature_c: float = float("nan")
    bus_voltage_v: float = float("nan")
    current_a: float = float("nan")
    heading_deg: float = float("nan")
    last_cmd_age_ms: int | None = None
    control_ticks: int = 0
    cmds_accepted: int = 0
    cmds_clamped: int = 0
    cmds_refused: int = 0
    wifi_state: WireWifiState = WireWifiState.WIFI_UNKNOWN
    wifi_ssid: str = ""  # never a password: the status has no field for one
    wifi_rssi_dbm: int | None = None


@runtime_checkable
class ControlTarget(Protocol):
    """The operations a control channel may ask of the firmware; ``source`` tags the channel
    and peer for the firmware's log (for example ``"dtls:robot-AABBCCDDEEFF"``)."""

    def cmd_vel(self, source: str, vx_mps: float, vy_mps: float, wz_radps: float) -> ResultCode: ...

    def request_reset(self, source: str) -> ResultCode: ...

    def confirm_reset(self, source: str) -> ResultCode: ...

    def set_speed_limit(self, source: str, speed_limit_mps: float) -> ResultCode: ...

    def soft_stop(self, source: str) -> ResultCode: ...

    def status(self) -> TargetStatus: ...


@runtime_checkable
class TestHookTarget(Protocol):
    """A target that may take TEST_HOOK requests (the firmware decides whether its build has
    them: NOT_ENABLED without CONFIG_ROBOT_TEST_HOOKS); ``arg`` is the hook's argument."""

    def test_hook(self, source: str, hook: int, arg: int) -> ResultCode: ...


def _clip_u32(value: int) -> int:
    return max(0, min(value, 0xFFFF_FFFF))


def build_telemetry(
    status: TargetStatus,
    seq: int,
    *,
    authority_holder: str,
    sessions: int,
    datagrams_dropped: int,
    plaintext_ctrl: bool,
) -> Telemetry:
    """One telemetry message from the firmware status plus the network's own view."""
    flags = TelemetryFlag.NONE
    if status.estop_active:
        flags |= TelemetryFlag.ESTOP_ACTIVE
    if authority_holder:
        flags |= TelemetryFlag.AUTHORITY_HELD
    if plaintext_ctrl:
        flags |= TelemetryFlag.PLAINTEXT_CTRL
    age = NO_COMMAND_AGE if status.last_cmd_age_ms is None else status.last_cmd_age_ms
    return Telemetry(
        seq=seq & 0xFFFF_FFFF,
        uptime_us=max(0, status.uptime_us),
        state=status.state,
        reason=status.reason,
        flags=flags,
        sessions=max(0, min(sessions, 0xFF)),
        speed_limit_mps=status.speed_limit_mps,
        motor_duty=status.motor_duty,
        wheel_radps=status.wheel_radps,
        range_m=status.range_m,
        temperature_c=status.temperature_c,
        bus_voltage_v=status.bus_voltage_v,
        current_a=status.current_a,
        heading_deg=status.heading_deg,
        last_cmd_age_ms=min(_clip_u32(age), NO_COMMAND_AGE),
        control_ticks=status.control_ticks & 0xFFFF_FFFF,  # counters wrap
        cmds_accepted=status.cmds_accepted & 0xFFFF_FFFF,
        cmds_clamped=status.cmds_clamped & 0xFFFF_FFFF,
        cmds_refused=status.cmds_refused & 0xFFFF_FFFF,
        datagrams_dropped=datagrams_dropped & 0xFFFF_FFFF,
        authority_holder=authority_holder,
        wifi_state=status.wifi_state,
        wifi_ssid=status.wifi_ssid,
        wifi_rssi_dbm=status.wifi_rssi_dbm,
    )
