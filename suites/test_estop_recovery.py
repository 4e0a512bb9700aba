"""SAFE-ESTOP and SAFE-RECOVERY: the button's 50 ms debounce, nothing re-enabling the motors
while it is held, and the two-step recovery (confirm in time, too late, from a non-authority
client) over DTLS and micro-ROS, and the operator's RECOVERY_REQUEST after a software stop."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.conftest import (
    CONTROL_PERIOD_MS,
    drive,
    first_transition,
    last_seq,
    now_us,
    state,
    uros_cmd_vel,
)

ESTOP_DEBOUNCE_MS = 50.0
RECOVERY_TIMEOUT_MS = 10_000.0


def _driving(board: Any, client: Any) -> None:
    assert client.velocity(0.4).result == ResultCode.ACCEPTED
    board.wait(20)
    assert drive(board) > 0


def _press(board: Any, probe: Any) -> dict[str, Any]:
    seq = last_seq(board)
    t_press = now_us(board)
    probe.mark("button pressed")
    board.actions.estop_press()
    at_ms, _ = probe.until(lambda gt: gt["safety"]["state"] == "SAFETY_ESTOPPED", 200)
    assert at_ms is not None, "no SAFETY_ESTOPPED within 200 ms of the press"
    event = first_transition(board, seq, "SAFETY_ESTOPPED")
    assert event is not None
    return {"delay_ms": (int(event["t_us"]) - t_press) / 1000, "event": event}


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.needs("ground_truth")
def test_button_press_estops_after_the_debounce_and_stops_motors(
    board: Any, operator: Any, probe: Any, measure: Any
) -> None:
    _driving(board, operator)
    p = probe("E-stop press: debounce then SAFETY_ESTOPPED")
    p.run(30)
    got = _press(board, p)
    p.run(60)
    measure("button press -> SAFETY_ESTOPPED", got["delay_ms"], ESTOP_DEBOUNCE_MS, "ms",
            CONTROL_PERIOD_MS)
    assert abs(got["delay_ms"] - ESTOP_DEBOUNCE_MS) <= CONTROL_PERIOD_MS
    assert drive(board) == 0
    gt = board.ground_truth()
    assert not gt["motor_power"] and gt["safety"]["estop_active"]


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.needs("ground_truth")
def test_a_bounce_shorter_than_the_debounce_is_ignored(board: Any, operator: Any) -> None:
    _driving(board, operator)
    board.actions.estop_press()
    board.wait(20)
    board.actions.estop_release()
    board.wait(100)
    assert state(board) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.needs("ground_truth")
def test_while_pressed_no_channel_reenables_motors(board: Any, operator: Any, uros: Any,
                                                   plain: Any, probe: Any) -> None:
    _driving(board, operator)
    _press(board, probe("E-stop held"))
    assert any(uros.next_sample("/emergency_stop_state")["data"] for _ in range(4))
    assert operator.velocity(0.5).result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    uros_cmd_vel(board, uros, 0.5)
    assert uros.call("/safety/reset")["success"] is False
    assert uros.call("/safety/confirm_reset")["success"] is False
    board.wait(100)
    assert drive(board) == 0 and state(board) == "SAFETY_ESTOPPED"
    emu, sock = plain
    emu.actions.estop_press()
    emu.wait(80)
    reply = sock.velocity(0.5)
    assert reply is not None and reply.result == ResultCode.ESTOPPED
    emu.wait(20)
    assert drive(emu) == 0
    emu.actions.estop_release()


def _estop_and_release(board: Any, probe: Any) -> Any:
    p = probe("E-stop, release, recovery window")
    _press(board, p)
    board.actions.estop_release()
    at, _ = p.until(lambda gt: gt["safety"]["state"] == "SAFETY_RECOVERY_PENDING", 500)
    assert at is not None, "release did not lead to SAFETY_RECOVERY_PENDING"
    return p


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth")
def test_release_then_confirm_in_time_returns_to_normal(board: Any, operator: Any,
                                                        probe: Any) -> None:
    _driving(board, operator)
    p = _estop_and_release(board, probe)
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    p.run(RECOVERY_TIMEOUT_MS - 200)
    assert drive(board) == 0 and state(board) == "SAFETY_RECOVERY_PENDING"
    p.mark("confirm")
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    p.run(20)
    assert state(board) == "SAFETY_NORMAL" and drive(board) == 0  # needs a fresh command
    _driving(board, operator)


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth", "firmware_internals")
def test_no_confirm_within_10_s_falls_back_to_estopped(board: Any, operator: Any, probe: Any,
                                                       measure: Any) -> None:
    _driving(board, operator)
    seq = last_seq(board)
    p = _estop_and_release(board, probe)
    pending = first_transition(board, seq, "SAFETY_RECOVERY_PENDING")
    assert pending is not None
    at, _ = p.until(lambda gt: gt["safety"]["state"] == "SAFETY_ESTOPPED",
                    RECOVERY_TIMEOUT_MS + 200)
    assert at is not None, "recovery never timed out"
    back = first_transition(board, int(pending["seq"]), "SAFETY_ESTOPPED")
    assert back is not None
    waited = (int(back["t_us"]) - int(pending["t_us"])) / 1000
    measure("RECOVERY_PENDING -> ESTOPPED without confirm", waited, RECOVERY_TIMEOUT_MS, "ms",
            CONTROL_PERIOD_MS)
    assert abs(waited - RECOVERY_TIMEOUT_MS) <= CONTROL_PERIOD_MS
    reply = operator.confirm_recovery()
    assert reply.result != ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_ESTOPPED" and drive(board) == 0


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
@pytest.mark.needs("ground_truth")
def test_confirm_from_a_non_authority_client_is_refused(board: Any, operator: Any,
                                                        operator2: Any, unlisted: Any,
                                                        probe: Any) -> None:
    _driving(board, operator)  # alice holds authority
    _estop_and_release(board, probe)
    assert operator2.confirm_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.confirm_recovery().result == ResultCode.NOT_OPERATOR
    board.wait(20)
    assert state(board) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth")
def test_uros_confirm_service_completes_recovery(board: Any, uros: Any, probe: Any) -> None:
    _estop_and_release(board, probe)
    assert uros.call("/safety/confirm_reset")["success"] is True
    board.wait(20)
    assert state(board) == "SAFETY_NORMAL"


# -- RECOVERY_REQUEST (0x07) over DTLS: the operator's safety_reset() -------------------------

def _soft_stopped(board: Any, client: Any) -> None:
    _driving(board, client)  # the client now holds authority
    assert client.soft_stop().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_ESTOPPED" and drive(board) == 0


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth")
def test_after_a_soft_stop_the_holder_recovers_with_request_then_confirm(
    board: Any, operator: Any
) -> None:
    _soft_stopped(board, operator)
    assert operator.velocity(0.4).result == ResultCode.ESTOPPED
    # confirming before asking is not a shortcut: the stop needs the request first
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_RECOVERY_PENDING" and drive(board) == 0
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_NORMAL" and drive(board) == 0  # needs a fresh command
    _driving(board, operator)


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
@pytest.mark.needs("ground_truth")
def test_a_recovery_request_from_a_non_holder_is_refused(
    board: Any, operator: Any, operator2: Any, unlisted: Any
) -> None:
    _soft_stopped(board, operator)  # alice holds authority
    assert operator2.request_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.request_recovery().result == ResultCode.NOT_OPERATOR
    board.wait(20)
    assert state(board) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    assert state(board) == "SAFETY_RECOVERY_PENDING"


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.needs("ground_truth")
def test_a_recovery_request_while_the_button_is_held_is_estopped(
    board: Any, operator: Any, probe: Any
) -> None:
    _driving(board, operator)
    _press(board, probe("E-stop held: RECOVERY_REQUEST refused"))
    assert operator.request_recovery().result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    board.wait(100)
    assert state(board) == "SAFETY_ESTOPPED" and drive(board) == 0
