"""SAFE-ESTOP and SAFE-RECOVERY: the button's 50 ms debounce, nothing re-enabling the motors
while it is held, and the two-step recovery (confirm in time, too late, from a non-authority
client) over DTLS and micro-ROS, and the operator's RECOVERY_REQUEST after a software stop.

Observed from outside: the duty at the motor terminals and the motor-supply sense (the
bench's instruments), the safety state in the board's DTLS ping replies (exact to the reply)
or its telemetry, and the channels' own replies. Timings are board time on a stepped emulator
(exact to its 1 ms steps) and wall time on a board, where a ping round trip, the duty meter's
~6 ms read and the host's scheduling add up to BOARD_TIMING_SLACK_MS (docs/bench-host.md)."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from rig.links.control_codec import TelemetryFlag
from suites.conftest import (
    CONTROL_PERIOD_MS,
    Stopwatch,
    board_state,
    drive,
    moved_within,
    state_within,
    stopped_within,
    telemetry_now,
    timing_slack_ms,
    uros_cmd_vel_seen,
    wait_until,
)

ESTOP_DEBOUNCE_MS = 50.0
RECOVERY_TIMEOUT_MS = 10_000.0


def _before_timeout_ms(board: Any) -> float:
    """How long before the recovery deadline a test still acts "in time": 200 ms on a stepped
    clock; on a board a second, as the moment PENDING was first seen may trail the real one
    by a slow ping on a busy host (the tight margin is the stepped run's to prove)."""
    return 200.0 if board.stepped else 1000.0

# every test here presses the button; most read the motors' duty too
pytestmark = pytest.mark.needs("estop_actuator")
needs_duty = pytest.mark.needs("duty_meter")


def _driving(board: Any, client: Any) -> None:
    assert client.velocity(0.4).result == ResultCode.ACCEPTED
    assert moved_within(board), "the motors did not move on an accepted velocity"


def _press(board: Any, client: Any | None, timeline: Any | None = None) -> float:
    """Press the button; board time (ms) until the board says SAFETY_ESTOPPED (its DTLS
    replies with a client, 1 ms steps; else its telemetry). A ``timeline`` gets the press
    as its mark and every reply as a sample."""
    watch = Stopwatch(board)
    board.actions.estop_press()
    within = 200 + timing_slack_ms(board)
    if timeline is not None:
        timeline.marks.append((0.0, "button pressed"))
    if client is not None:
        delay = state_within(board, client, "SAFETY_ESTOPPED", within, clock=watch,
                             timeline=timeline)
    else:
        delay = wait_until(board, lambda: board_state(board) == "SAFETY_ESTOPPED", within,
                           step_ms=5.0, clock=watch)
    assert delay is not None, f"no SAFETY_ESTOPPED within {within:g} ms of the press"
    return delay


@pytest.mark.req("SAFE-ESTOP")
@needs_duty
def test_button_press_estops_after_the_debounce_and_stops_motors(
    board: Any, operator: Any, measure: Any, timeline: Any
) -> None:
    _driving(board, operator)
    board.wait(30)
    delay = _press(board, operator, timeline("E-stop press: debounce then SAFETY_ESTOPPED"))
    tolerance = CONTROL_PERIOD_MS + timing_slack_ms(board)
    measure("button press -> SAFETY_ESTOPPED", delay, ESTOP_DEBOUNCE_MS, "ms", tolerance)
    assert abs(delay - ESTOP_DEBOUNCE_MS) <= tolerance
    assert drive(board) == 0
    senses = board.instruments().senses()
    assert not senses["motor_supply"] and not senses["estop_loop_closed"]
    assert telemetry_now(board).flags & TelemetryFlag.ESTOP_ACTIVE


@pytest.mark.req("SAFE-ESTOP")
@needs_duty
def test_a_bounce_shorter_than_the_debounce_is_ignored(board: Any, operator: Any) -> None:
    _driving(board, operator)
    board.actions.estop_press()
    board.wait(20)
    board.actions.estop_release()
    board.wait(100)
    assert board_state(board, operator) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-ESTOP")
@needs_duty
def test_while_pressed_no_channel_reenables_motors(board: Any, operator: Any,
                                                   uros: Any) -> None:
    _driving(board, operator)
    _press(board, operator)
    assert any(uros.next_sample("/emergency_stop_state")["data"] for _ in range(4))
    assert operator.velocity(0.5).result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    uros_cmd_vel_seen(board, uros, 0.5, moves=False)
    assert uros.call("/safety/reset")["success"] is False
    assert uros.call("/safety/confirm_reset")["success"] is False
    board.wait(100)
    assert drive(board) == 0 and board_state(board, operator) == "SAFETY_ESTOPPED"
    assert not board.instruments().senses()["motor_supply"]


@pytest.mark.req("SAFE-ESTOP")
def test_while_pressed_plaintext_velocity_is_estopped(plain: Any) -> None:
    emu, sock = plain
    _press(emu, None)  # until the board's telemetry says SAFETY_ESTOPPED
    reply = sock.velocity(0.5)
    assert reply is not None and reply.result == ResultCode.ESTOPPED
    emu.wait(20)
    assert drive(emu) == 0
    emu.actions.estop_release()
    emu.wait(100)  # past the debounce: the next test's power cycle boots with the button up


def _estop_and_release(board: Any, client: Any | None) -> Stopwatch:
    """Press, release; a stopwatch started when the board first said RECOVERY_PENDING."""
    _press(board, client)
    board.actions.estop_release()
    within = 500 + timing_slack_ms(board)
    if client is not None:
        at = state_within(board, client, "SAFETY_RECOVERY_PENDING", within)
    else:
        at = wait_until(board, lambda: board_state(board) == "SAFETY_RECOVERY_PENDING",
                        within, step_ms=5.0)
    assert at is not None, "release did not lead to SAFETY_RECOVERY_PENDING"
    return Stopwatch(board)


@pytest.mark.req("SAFE-RECOVERY")
@needs_duty
def test_release_then_confirm_in_time_returns_to_normal(board: Any, operator: Any) -> None:
    _driving(board, operator)
    pending = _estop_and_release(board, operator)
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    board.wait(RECOVERY_TIMEOUT_MS - _before_timeout_ms(board) - pending.elapsed_ms)
    assert drive(board) == 0 and board_state(board, operator) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_NORMAL"
    assert drive(board) == 0  # needs a fresh command
    _driving(board, operator)


@pytest.mark.req("SAFE-RECOVERY")
@needs_duty
def test_no_confirm_within_10_s_falls_back_to_estopped(board: Any, operator: Any,
                                                       measure: Any) -> None:
    _driving(board, operator)
    pending = _estop_and_release(board, operator)
    board.wait(RECOVERY_TIMEOUT_MS - _before_timeout_ms(board) / 2 - pending.elapsed_ms)
    assert board_state(board, operator) == "SAFETY_RECOVERY_PENDING"
    waited = state_within(board, operator, "SAFETY_ESTOPPED", RECOVERY_TIMEOUT_MS + 200,
                          clock=pending)
    assert waited is not None, "recovery never timed out"
    tolerance = CONTROL_PERIOD_MS + timing_slack_ms(board)
    measure("RECOVERY_PENDING -> ESTOPPED without confirm", waited, RECOVERY_TIMEOUT_MS, "ms",
            tolerance)
    assert abs(waited - RECOVERY_TIMEOUT_MS) <= tolerance
    reply = operator.confirm_recovery()
    assert reply.result != ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_ESTOPPED" and drive(board) == 0


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
@needs_duty
def test_confirm_from_a_non_authority_client_is_refused(board: Any, operator: Any,
                                                        operator2: Any, unlisted: Any) -> None:
    _driving(board, operator)  # alice holds authority
    _estop_and_release(board, operator)
    assert operator2.confirm_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.confirm_recovery().result == ResultCode.NOT_OPERATOR
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-RECOVERY")
def test_uros_confirm_service_completes_recovery(board: Any, uros: Any) -> None:
    # the node's graph first: a link that must wait out a re-login after the release could
    # spend the 10 s window on it, and the confirm would then be (rightly) too late
    uros.wait_graph()
    _estop_and_release(board, None)
    assert uros.call("/safety/confirm_reset")["success"] is True
    at = wait_until(board, lambda: board_state(board) == "SAFETY_NORMAL",
                    100 + timing_slack_ms(board), step_ms=5.0)
    assert at is not None, "the micro-ROS confirm did not bring the board back to NORMAL"


# -- RECOVERY_REQUEST (0x07) over DTLS: the operator's safety_reset() -------------------------

def _soft_stopped(board: Any, client: Any) -> None:
    _driving(board, client)  # the client now holds authority
    assert client.soft_stop().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, client) == "SAFETY_ESTOPPED"
    assert stopped_within(board, CONTROL_PERIOD_MS + timing_slack_ms(board)) is not None


@pytest.mark.req("SAFE-RECOVERY")
@needs_duty
def test_after_a_soft_stop_the_holder_recovers_with_request_then_confirm(
    board: Any, operator: Any
) -> None:
    _soft_stopped(board, operator)
    assert operator.velocity(0.4).result == ResultCode.ESTOPPED
    # confirming before asking is not a shortcut: the stop needs the request first
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_RECOVERY_PENDING" and drive(board) == 0
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_NORMAL"
    assert drive(board) == 0  # needs a fresh command
    _driving(board, operator)


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
@needs_duty
def test_a_recovery_request_from_a_non_holder_is_refused(
    board: Any, operator: Any, operator2: Any, unlisted: Any
) -> None:
    _soft_stopped(board, operator)  # alice holds authority
    assert operator2.request_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.request_recovery().result == ResultCode.NOT_OPERATOR
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert board_state(board, operator) == "SAFETY_RECOVERY_PENDING"


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.req("SAFE-RECOVERY")
@needs_duty
def test_a_recovery_request_while_the_button_is_held_is_estopped(
    board: Any, operator: Any
) -> None:
    _driving(board, operator)
    _press(board, operator)
    assert operator.request_recovery().result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    board.wait(100)
    assert board_state(board, operator) == "SAFETY_ESTOPPED" and drive(board) == 0
