"""SAFE-CLAMP on every channel: commands within the limit pass unscaled, commands above it are
scaled to it, the limit persists in NVS across power cycles and never exceeds the 1.2 m/s cap.

Observed from outside: the duty at the motor terminals (the bench's duty meter, resolution
about 0.0006: TOL_DUTY leaves room for the dividers' matching), the speed limit in the
board's telemetry and its DTLS / micro-ROS replies; the same on an emulator and a board."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.conftest import (
    CONTROL_PERIOD_MS,
    DEFAULT_LIMIT_MPS,
    FULL_DUTY_RIM_MPS,
    applied_drive,
    drive,
    duty_for,
    power_cycled,
    stopped_within,
    telemetry_speed_limit,
    timing_slack_ms,
    uros_cmd_vel_seen,
)

pytestmark = pytest.mark.req("SAFE-CLAMP")
TOL_DUTY = 0.005
# the duty meter's reading of "at most the limit": one of its LSBs over
METER_LSB = 0.001


@pytest.mark.needs("duty_meter")
def test_dtls_velocity_within_limit_is_applied_unscaled(board: Any, operator: Any) -> None:
    reply = operator.velocity(0.5)
    assert reply.result == ResultCode.ACCEPTED
    assert applied_drive(board) == pytest.approx(duty_for(0.5), abs=TOL_DUTY)


@pytest.mark.needs("duty_meter")
def test_dtls_velocity_above_limit_is_clamped_to_it(board: Any, operator: Any,
                                                    measure: Any) -> None:
    reply = operator.velocity(2.0)
    assert reply.result == ResultCode.CLAMPED
    rim = applied_drive(board) * FULL_DUTY_RIM_MPS
    measure("DTLS rim speed for a 2.0 m/s command", rim, DEFAULT_LIMIT_MPS, "m/s", 0.005)
    assert rim == pytest.approx(DEFAULT_LIMIT_MPS, abs=0.005)
    assert rim <= DEFAULT_LIMIT_MPS + METER_LSB * FULL_DUTY_RIM_MPS


@pytest.mark.needs("duty_meter")
@pytest.mark.parametrize("twist", [(1e30, -1e30, 5.0), (0.0, 3.0, 0.0), (0.9, 0.9, 2.0),
                                   (-5.0, 0.0, -40.0)])
def test_dtls_extreme_twists_never_exceed_the_limit(board: Any, operator: Any,
                                                    twist: tuple[float, float, float]) -> None:
    reply = operator.velocity(*twist)
    assert reply.result == ResultCode.CLAMPED
    assert 0 < applied_drive(board) <= duty_for(DEFAULT_LIMIT_MPS) + METER_LSB


@pytest.mark.needs("duty_meter")
def test_dtls_non_finite_velocity_stops_at_once(board: Any, operator: Any) -> None:
    operator.velocity(0.5)
    assert applied_drive(board) > 0
    reply = operator.velocity(float("nan"), 0.0, 0.0)
    assert reply.result == ResultCode.INVALID_VALUE
    # "at once": by the next control tick (plus what a real-clock bench can resolve)
    assert stopped_within(board, CONTROL_PERIOD_MS + timing_slack_ms(board)) is not None
    assert drive(board) == 0


@pytest.mark.needs("duty_meter")
def test_uros_cmd_vel_above_limit_is_clamped(board: Any, uros: Any, measure: Any) -> None:
    uros_cmd_vel_seen(board, uros, 3.0)
    rim = applied_drive(board) * FULL_DUTY_RIM_MPS
    measure("micro-ROS rim speed for a 3.0 m/s /cmd_vel", rim, DEFAULT_LIMIT_MPS, "m/s", 0.005)
    assert rim == pytest.approx(DEFAULT_LIMIT_MPS, abs=0.005)


@pytest.mark.needs("duty_meter")
def test_uros_cmd_vel_within_limit_is_applied_unscaled(board: Any, uros: Any) -> None:
    uros_cmd_vel_seen(board, uros, 0.3)
    assert applied_drive(board) == pytest.approx(duty_for(0.3), abs=TOL_DUTY)


def test_plaintext_velocity_above_limit_is_clamped(plain: tuple[Any, Any]) -> None:
    emu, sock = plain
    reply = sock.velocity(4.0)
    assert reply is not None and reply.result == ResultCode.CLAMPED
    assert applied_drive(emu) == pytest.approx(duty_for(DEFAULT_LIMIT_MPS), abs=TOL_DUTY)


@pytest.mark.needs("duty_meter")
@pytest.mark.needs("power_control")
def test_speed_limit_set_over_dtls_persists_across_power_cycle(
    board: Any, operator: Any, dtls: Any
) -> None:
    reply = operator.set_speed_limit(0.5)
    assert reply.result == ResultCode.ACCEPTED and reply.speed_limit_mps == pytest.approx(0.5)
    power_cycled(board)
    assert telemetry_speed_limit(board) == pytest.approx(0.5)
    again = dtls(identity="op-alice")
    assert again.velocity(1.0).result == ResultCode.CLAMPED
    assert applied_drive(board) == pytest.approx(duty_for(0.5), abs=TOL_DUTY)


@pytest.mark.needs("power_control")
def test_speed_limit_above_the_hard_cap_is_refused_and_unchanged(board: Any,
                                                                 operator: Any) -> None:
    reply = operator.set_speed_limit(1.3)
    assert reply.result == ResultCode.REFUSED_ABOVE_CAP
    assert reply.speed_limit_mps == pytest.approx(DEFAULT_LIMIT_MPS)
    for bad in (0.0, -1.0, float("inf")):
        assert operator.set_speed_limit(bad).result == ResultCode.INVALID_VALUE
    power_cycled(board)
    assert telemetry_speed_limit(board) == pytest.approx(DEFAULT_LIMIT_MPS)


@pytest.mark.needs("power_control")
def test_uros_speed_limit_service_sets_persists_and_refuses_above_cap(board: Any,
                                                                     uros: Any) -> None:
    assert uros.call("/safety/set_speed_limit", {"limit_mps": 1.5})["success"] is False
    assert uros.call("/safety/get_speed_limit")["limit_mps"] == pytest.approx(1.0)
    assert uros.call("/safety/set_speed_limit", {"limit_mps": 0.8})["success"] is True
    got = uros.call("/safety/get_speed_limit")
    assert got["limit_mps"] == pytest.approx(0.8) and got["hard_cap_mps"] == pytest.approx(1.2)
    power_cycled(board)
    assert telemetry_speed_limit(board) == pytest.approx(0.8)
