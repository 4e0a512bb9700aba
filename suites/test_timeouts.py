"""SAFE-CMDVEL-TIMEOUT on every channel and SAFE-WATCHDOG: stall under and over 1000 ms, and a
watchdog that is not armed before the first feed."""

from __future__ import annotations

import time
from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.board_timing import (
    DTLS_LATENCY_MS,
    TELEMETRY_PERIOD_MS,
    board_now_us,
    next_telemetry,
    reply_state,
    stepped,
    stepped_when,
    stop_after_command,
    telemetry_until,
)
from suites.conftest import (
    CONTROL_PERIOD_MS,
    UART_DEADLINE_S,
    driven,
    first_transition,
    last_seq,
)

CMD_VEL_TIMEOUT_MS = 500.0
KEEPALIVE_MS = 400.0
WATCHDOG_MS = 1000.0


def _uros_taken(board: Any, uros: Any, vx: float) -> int | None:
    """Publish one /cmd_vel and wait until the motors are seen driven; on a stepped clock the
    board time it was seen at (to one 5 ms step), on a board None (the board's telemetry
    carries its own age of the command)."""
    uros.cmd_vel(vx, 0.0, 0.0)
    deadline = time.monotonic() + UART_DEADLINE_S
    while not driven(board):
        assert time.monotonic() < deadline, (
            f"the /cmd_vel sample never drove the motors in {UART_DEADLINE_S:g} s")
        board.wait(5)
    return board_now_us(board) if stepped(board) else None


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("instruments")
def test_dtls_commands_stop_500_ms_after_the_last_one(board: Any, operator: Any,
                                                      measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    # stepped: board time stands still between the reply and this read
    t_cmd = board_now_us(board) if stepped(board) else None
    stop = stop_after_command(board, CMD_VEL_TIMEOUT_MS, t_cmd)
    # stepped: to the 1 ms step; board: to the telemetry datagrams around the stop
    tol = CONTROL_PERIOD_MS + (0.0 if stepped(board) else stop.resolution_ms)
    measure("last DTLS command -> motors stopped", stop.at_ms, CMD_VEL_TIMEOUT_MS, "ms", tol)
    assert CMD_VEL_TIMEOUT_MS <= stop.at_ms <= CMD_VEL_TIMEOUT_MS + tol
    # a timeout is not a fault: the board stays NORMAL and the next command drives
    assert reply_state(operator) == "SAFETY_NORMAL"
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    board.wait(20)
    assert driven(board)


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("instruments")
def test_commands_every_400_ms_keep_the_motors_running(board: Any, operator: Any) -> None:
    for _ in range(6):
        sent = time.monotonic()
        assert operator.velocity(0.4).result == ResultCode.ACCEPTED
        # on the real clock the request's own round trip counts toward the 400 ms (the
        # senses read after it adds a little more: the gap is never shorter than 400 ms)
        took_ms = 0.0 if stepped(board) else (time.monotonic() - sent) * 1000
        board.wait(max(0.0, KEEPALIVE_MS - took_ms))
        assert driven(board)


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.needs("instruments")
def test_uros_cmd_vel_stops_500_ms_after_the_last_one(board: Any, uros: Any,
                                                      measure: Any) -> None:
    # stepped: the ticker moves time while the sample travels, so t_cmd is when the senses
    # first saw it drive (up to one 5 ms step and a control period after it was applied)
    t_cmd = _uros_taken(board, uros, 0.4)
    stop = stop_after_command(board, CMD_VEL_TIMEOUT_MS, t_cmd)
    tol = CONTROL_PERIOD_MS + (5.0 if stepped(board) else stop.resolution_ms)
    measure("last /cmd_vel -> motors stopped", stop.at_ms, CMD_VEL_TIMEOUT_MS, "ms", tol)
    low = CMD_VEL_TIMEOUT_MS - (CONTROL_PERIOD_MS + 5 if stepped(board) else 0)
    assert low <= stop.at_ms <= CMD_VEL_TIMEOUT_MS + tol


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
@pytest.mark.req("NET-UDP")
def test_plaintext_commands_time_out_too(plain: tuple[Any, Any], measure: Any) -> None:
    emu, sock = plain
    reply = sock.velocity(0.4)
    assert reply is not None and reply.result == ResultCode.ACCEPTED
    # as the DTLS test: stepped, board time stands still between the reply and this read;
    # board, the telemetry around the stop carries the board's own age of the command
    t_cmd = board_now_us(emu) if stepped(emu) else None
    stop = stop_after_command(emu, CMD_VEL_TIMEOUT_MS, t_cmd)
    tol = CONTROL_PERIOD_MS + (0.0 if stepped(emu) else stop.resolution_ms)
    measure("last plaintext command -> motors stopped", stop.at_ms, CMD_VEL_TIMEOUT_MS, "ms",
            tol)
    assert CMD_VEL_TIMEOUT_MS <= stop.at_ms <= CMD_VEL_TIMEOUT_MS + tol


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.needs("fault:stall")
def test_stall_under_1000_ms_is_tolerated(board: Any, faults: Any, operator: Any) -> None:
    # 980 ms, not 990: the last feed may be up to one control period before the stall starts
    # (on a board the hook lands anywhere in a period), and the watchdog counts from the feed
    faults.stall(WATCHDOG_MS - 2 * CONTROL_PERIOD_MS)
    board.wait(1200)
    assert reply_state(operator) == "SAFETY_NORMAL"
    assert operator.velocity(0.3).result == ResultCode.ACCEPTED  # and it still drives


def _watchdog_fired_after(board: Any, faults: Any, operator: Any) -> tuple[float, str]:
    """Stall the loop 1500 ms; (ms from the stall to the watchdog's E-stop, its reason).

    Stepped: the ping replies' state, read every 10 ms up to 980 ms then every 1 ms. Board:
    from the last telemetry datagram before the stall request to the first one in
    SAFETY_ESTOPPED, both on the board's own clock (so it may read up to two telemetry
    periods and the request's round trip long, never short)."""
    if stepped(board):
        t_stall = board_now_us(board)
        faults.stall(1500)

        def estopped() -> bool:
            return reply_state(operator) == "SAFETY_ESTOPPED"

        early = WATCHDOG_MS - 2 * CONTROL_PERIOD_MS
        at = stepped_when(board, estopped, t_stall, early, step_ms=CONTROL_PERIOD_MS)
        assert at is None, f"the watchdog fired {at} ms into the stall"
        at = stepped_when(board, estopped, t_stall, 1400)
        assert at is not None, "the watchdog never fired"
        message = next_telemetry(board)
        return at, message.reason
    start = next_telemetry(board).uptime_us
    faults.stall(1500)
    edge = telemetry_until(board, lambda m: m.state.name == "SAFETY_ESTOPPED", drain=False)
    return edge.since_ms(start), edge.after.reason


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.needs("fault:stall", "instruments")
def test_stall_over_1000_ms_estops_at_1000_ms(board: Any, operator: Any, faults: Any,
                                             measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    fired, reason = _watchdog_fired_after(board, faults, operator)
    assert "WATCHDOG" in reason.upper(), reason
    late = CONTROL_PERIOD_MS if stepped(board) else (
        CONTROL_PERIOD_MS + 2 * TELEMETRY_PERIOD_MS + DTLS_LATENCY_MS)
    measure("stall start -> watchdog E-stop", fired, WATCHDOG_MS, "ms", late)
    assert WATCHDOG_MS - CONTROL_PERIOD_MS <= fired <= WATCHDOG_MS + late
    board.wait(20)
    assert not driven(board)


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("fault:stall")
def test_after_a_watchdog_estop_recovery_takes_reset_then_confirm(
    board: Any, faults: Any, uros: Any, operator: Any
) -> None:
    faults.stall(1500)
    board.wait(1600)
    assert reply_state(operator) == "SAFETY_ESTOPPED"
    assert operator.velocity(0.3).result == ResultCode.ESTOPPED
    reply = uros.call("/safety/reset")
    assert reply == {"success": True, "message": "accepted"}, reply
    board.wait(20)
    assert reply_state(operator) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert reply_state(operator) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("fault:stall")
def test_after_a_watchdog_estop_the_holder_recovers_over_dtls(
    board: Any, faults: Any, operator: Any, operator2: Any
) -> None:
    assert operator.velocity(0.3).result == ResultCode.ACCEPTED  # alice holds authority
    faults.stall(1500)
    board.wait(1600)
    assert reply_state(operator) == "SAFETY_ESTOPPED"
    assert operator.velocity(0.3).result == ResultCode.ESTOPPED
    assert operator2.request_recovery().result == ResultCode.NOT_AUTHORITY
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert reply_state(operator) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert reply_state(operator) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-WATCHDOG")
# the stall must land before the first control tick after a boot, which only a stepped clock
# can place (a board's DTLS is up long after its loop ran), and "not armed" is read from the
# firmware's internals
@pytest.mark.needs("stepped_clock", "ground_truth", "firmware_internals", "fault:stall")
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
