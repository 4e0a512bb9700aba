"""SAFE-CMDVEL-TIMEOUT on every channel and SAFE-WATCHDOG: stall under and over 1000 ms, and a
watchdog that is not armed before the first feed."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.conftest import (
    CONTROL_PERIOD_MS,
    board_time_when,
    drive,
    first_transition,
    last_seq,
    now_us,
    state,
    uros_cmd_vel,
)

CMD_VEL_TIMEOUT_MS = 500.0
WATCHDOG_MS = 1000.0


def _time_to_stop(board: Any, t_cmd_us: int, probe: Any, title: str) -> float:
    p = probe(title)
    p.mark("last command")
    p.run(CMD_VEL_TIMEOUT_MS - 20)
    assert drive(board) > 0, "motors stopped before the cmd_vel timeout"
    p.step_ms = 1.0
    at, gt = p.until(lambda g: all(m["drive"] == 0 for m in g["motors"]), 100)
    assert at is not None, "motors still running 580 ms after the last command"
    return (int(gt["now_us"]) - t_cmd_us) / 1000


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("ground_truth")
def test_dtls_commands_stop_500_ms_after_the_last_one(board: Any, operator: Any,
                                                      probe: Any, measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    t_cmd = now_us(board)
    waited = _time_to_stop(board, t_cmd, probe, "cmd_vel timeout (DTLS)")
    measure("last DTLS command -> motors stopped", waited, CMD_VEL_TIMEOUT_MS, "ms",
            CONTROL_PERIOD_MS)
    assert CMD_VEL_TIMEOUT_MS <= waited <= CMD_VEL_TIMEOUT_MS + CONTROL_PERIOD_MS
    assert state(board) == "SAFETY_NORMAL"  # a timeout is not a fault: the next command drives
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    board.wait(20)
    assert drive(board) > 0


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("ground_truth")
def test_commands_every_400_ms_keep_the_motors_running(board: Any, operator: Any) -> None:
    for _ in range(6):
        assert operator.velocity(0.4).result == ResultCode.ACCEPTED
        board.wait(400)
        assert drive(board) > 0


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("ground_truth")
def test_uros_cmd_vel_stops_500_ms_after_the_last_one(board: Any, uros: Any, probe: Any,
                                                      measure: Any) -> None:
    # the ticker moves time while the sample travels: t_cmd is when the firmware took it
    t_cmd = uros_cmd_vel(board, uros, 0.4)
    waited = _time_to_stop(board, t_cmd, probe, "cmd_vel timeout (micro-ROS)")
    measure("last /cmd_vel -> motors stopped", waited, CMD_VEL_TIMEOUT_MS, "ms",
            CONTROL_PERIOD_MS + 5)
    # t_cmd is known to one ticker step (5 ms) after the sample was applied
    assert CMD_VEL_TIMEOUT_MS - 5 <= waited <= CMD_VEL_TIMEOUT_MS + CONTROL_PERIOD_MS


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.req("NET-UDP")
def test_plaintext_commands_time_out_too(plain: tuple[Any, Any], measure: Any) -> None:
    emu, sock = plain
    reply = sock.velocity(0.4)
    assert reply is not None and reply.result == ResultCode.ACCEPTED
    # board time stands still between the reply and this read (stepped clock)
    t_cmd = now_us(emu)
    waited = board_time_when(emu, lambda: drive(emu) == 0, t_cmd, 2 * CMD_VEL_TIMEOUT_MS)
    assert waited is not None, "plaintext command never timed out"
    measure("last plaintext command -> motors stopped", waited, CMD_VEL_TIMEOUT_MS, "ms",
            CONTROL_PERIOD_MS)
    assert CMD_VEL_TIMEOUT_MS <= waited <= CMD_VEL_TIMEOUT_MS + CONTROL_PERIOD_MS


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.needs("ground_truth", "fault:stall")
def test_stall_under_1000_ms_is_tolerated(board: Any, faults: Any, probe: Any) -> None:
    p = probe("control loop stalled 990 ms")
    p.mark("stall 990 ms")
    faults.stall(990)
    p.run(1200)
    assert state(board) == "SAFETY_NORMAL"
    assert board.ground_truth()["safety"]["counters"]["watchdog_expiries"] == 0


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.needs("ground_truth", "firmware_internals", "fault:stall")
def test_stall_over_1000_ms_estops_at_1000_ms(board: Any, operator: Any, faults: Any,
                                             probe: Any, measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    seq = last_seq(board)
    p = probe("control loop stalled 1500 ms -> watchdog")
    t_stall = now_us(board)
    p.mark("stall 1500 ms")
    faults.stall(1500)
    at, gt = p.until(lambda g: g["safety"]["state"] == "SAFETY_ESTOPPED", 1400)
    assert at is not None, "the watchdog never fired"
    event = first_transition(board, seq, "SAFETY_ESTOPPED")
    assert event is not None and "WATCHDOG" in str(event["reason"]).upper()
    fired = (int(event["t_us"]) - t_stall) / 1000
    measure("stall start -> watchdog E-stop", fired, WATCHDOG_MS, "ms", CONTROL_PERIOD_MS)
    assert abs(fired - WATCHDOG_MS) <= CONTROL_PERIOD_MS
    assert all(m["drive"] == 0 for m in gt["motors"])


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth", "fault:stall")
def test_after_a_watchdog_estop_recovery_takes_reset_then_confirm(
    board: Any, faults: Any, uros: Any, operator: Any
) -> None:
    faults.stall(1500)
    board.wait(1600)
    assert state(board) == "SAFETY_ESTOPPED"
    assert operator.velocity(0.3).result == ResultCode.ESTOPPED
    reply = uros.call("/safety/reset")
    assert reply == {"success": True, "message": "accepted"}, reply
    board.wait(20)
    assert state(board) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth", "fault:stall")
def test_after_a_watchdog_estop_the_holder_recovers_over_dtls(
    board: Any, faults: Any, operator: Any, operator2: Any
) -> None:
    assert operator.velocity(0.3).result == ResultCode.ACCEPTED  # alice holds authority
    faults.stall(1500)
    board.wait(1600)
    assert state(board) == "SAFETY_ESTOPPED"
    assert operator.velocity(0.3).result == ResultCode.ESTOPPED
    assert operator2.request_recovery().result == ResultCode.NOT_AUTHORITY
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.needs("ground_truth", "firmware_internals", "fault:stall")
def test_watchdog_is_not_armed_before_the_first_feed(board: Any, faults: Any) -> None:
    board.actions.power_cycle()
    gt = board.ground_truth()
    assert gt["safety"]["watchdog_armed"] is False
    seq = last_seq(board)
    faults.stall(2000)  # the loop never ran: nothing was fed, so nothing may fire
    board.wait(1900)
    assert first_transition(board, seq, "SAFETY_ESTOPPED") is None
    board.wait(400)
    gt = board.ground_truth()
    assert gt["safety"]["watchdog_armed"] is True
    assert gt["safety"]["counters"]["watchdog_expiries"] == 0
