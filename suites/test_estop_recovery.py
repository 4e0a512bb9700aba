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


def _driving(target: Any, client: Any) -> None:
    assert client.velocity(0.4).result == ResultCode.ACCEPTED
    target.wait(20)
    assert drive(target) > 0


def _press(target: Any, probe: Any) -> dict[str, Any]:
    seq = last_seq(target)
    t_press = now_us(target)
    probe.mark("button pressed")
    target.actions.estop_press()
    at_ms, _ = probe.until(lambda gt: gt["safety"]["state"] == "SAFETY_ESTOPPED", 200)
    assert at_ms is not None, "no SAFETY_ESTOPPED within 200 ms of the press"
    event = first_transition(target, seq, "SAFETY_ESTOPPED")
    assert event is not None
    return {"delay_ms": (int(event["t_us"]) - t_press) / 1000, "event": event}


@pytest.mark.req("SAFE-ESTOP")
def test_button_press_estops_after_the_debounce_and_stops_motors(
    target: Any, operator: Any, probe: Any, measure: Any
) -> None:
    _driving(target, operator)
    p = probe("E-stop press: debounce then SAFETY_ESTOPPED")
    p.run(30)
    got = _press(target, p)
    p.run(60)
    measure("button press -> SAFETY_ESTOPPED", got["delay_ms"], ESTOP_DEBOUNCE_MS, "ms",
            CONTROL_PERIOD_MS)
    assert abs(got["delay_ms"] - ESTOP_DEBOUNCE_MS) <= CONTROL_PERIOD_MS
    assert drive(target) == 0
    gt = target.ground_truth()
    assert not gt["motor_power"] and gt["safety"]["estop_active"]


@pytest.mark.req("SAFE-ESTOP")
def test_a_bounce_shorter_than_the_debounce_is_ignored(target: Any, operator: Any) -> None:
    _driving(target, operator)
    target.actions.estop_press()
    target.wait(20)
    target.actions.estop_release()
    target.wait(100)
    assert state(target) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-ESTOP")
def test_while_pressed_no_channel_reenables_motors(target: Any, operator: Any, uros: Any,
                                                   plain: Any, probe: Any) -> None:
    _driving(target, operator)
    _press(target, probe("E-stop held"))
    assert any(uros.next_sample("/emergency_stop_state")["data"] for _ in range(4))
    assert operator.velocity(0.5).result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    uros_cmd_vel(target, uros, 0.5)
    assert uros.call("/safety/reset")["success"] is False
    assert uros.call("/safety/confirm_reset")["success"] is False
    target.wait(100)
    assert drive(target) == 0 and state(target) == "SAFETY_ESTOPPED"
    emu, sock = plain
    emu.actions.estop_press()
    emu.wait(80)
    reply = sock.velocity(0.5)
    assert reply is not None and reply.result == ResultCode.ESTOPPED
    emu.wait(20)
    assert drive(emu) == 0
    emu.actions.estop_release()


def _estop_and_release(target: Any, probe: Any) -> Any:
    p = probe("E-stop, release, recovery window")
    _press(target, p)
    target.actions.estop_release()
    at, _ = p.until(lambda gt: gt["safety"]["state"] == "SAFETY_RECOVERY_PENDING", 500)
    assert at is not None, "release did not lead to SAFETY_RECOVERY_PENDING"
    return p


@pytest.mark.req("SAFE-RECOVERY")
def test_release_then_confirm_in_time_returns_to_normal(target: Any, operator: Any,
                                                        probe: Any) -> None:
    _driving(target, operator)
    p = _estop_and_release(target, probe)
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    p.run(RECOVERY_TIMEOUT_MS - 200)
    assert drive(target) == 0 and state(target) == "SAFETY_RECOVERY_PENDING"
    p.mark("confirm")
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    p.run(20)
    assert state(target) == "SAFETY_NORMAL" and drive(target) == 0  # needs a fresh command
    _driving(target, operator)


@pytest.mark.req("SAFE-RECOVERY")
def test_no_confirm_within_10_s_falls_back_to_estopped(target: Any, operator: Any, probe: Any,
                                                       measure: Any) -> None:
    _driving(target, operator)
    seq = last_seq(target)
    p = _estop_and_release(target, probe)
    pending = first_transition(target, seq, "SAFETY_RECOVERY_PENDING")
    assert pending is not None
    at, _ = p.until(lambda gt: gt["safety"]["state"] == "SAFETY_ESTOPPED",
                    RECOVERY_TIMEOUT_MS + 200)
    assert at is not None, "recovery never timed out"
    back = first_transition(target, int(pending["seq"]), "SAFETY_ESTOPPED")
    assert back is not None
    waited = (int(back["t_us"]) - int(pending["t_us"])) / 1000
    measure("RECOVERY_PENDING -> ESTOPPED without confirm", waited, RECOVERY_TIMEOUT_MS, "ms",
            CONTROL_PERIOD_MS)
    assert abs(waited - RECOVERY_TIMEOUT_MS) <= CONTROL_PERIOD_MS
    reply = operator.confirm_recovery()
    assert reply.result != ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_ESTOPPED" and drive(target) == 0


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
def test_confirm_from_a_non_authority_client_is_refused(target: Any, operator: Any,
                                                        operator2: Any, unlisted: Any,
                                                        probe: Any) -> None:
    _driving(target, operator)  # alice holds authority
    _estop_and_release(target, probe)
    assert operator2.confirm_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.confirm_recovery().result == ResultCode.NOT_OPERATOR
    target.wait(20)
    assert state(target) == "SAFETY_RECOVERY_PENDING"
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-RECOVERY")
def test_uros_confirm_service_completes_recovery(target: Any, uros: Any, probe: Any) -> None:
    _estop_and_release(target, probe)
    assert uros.call("/safety/confirm_reset")["success"] is True
    target.wait(20)
    assert state(target) == "SAFETY_NORMAL"


# -- RECOVERY_REQUEST (0x07) over DTLS: the operator's safety_reset() -------------------------

def _soft_stopped(target: Any, client: Any) -> None:
    _driving(target, client)  # the client now holds authority
    assert client.soft_stop().result == ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_ESTOPPED" and drive(target) == 0


@pytest.mark.req("SAFE-RECOVERY")
def test_after_a_soft_stop_the_holder_recovers_with_request_then_confirm(
    target: Any, operator: Any
) -> None:
    _soft_stopped(target, operator)
    assert operator.velocity(0.4).result == ResultCode.ESTOPPED
    # confirming before asking is not a shortcut: the stop needs the request first
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_RECOVERY_PENDING" and drive(target) == 0
    assert operator.velocity(0.4).result == ResultCode.NOT_NORMAL
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_NORMAL" and drive(target) == 0  # needs a fresh command
    _driving(target, operator)


@pytest.mark.req("SAFE-RECOVERY")
@pytest.mark.req("NET-AUTH")
def test_a_recovery_request_from_a_non_holder_is_refused(
    target: Any, operator: Any, operator2: Any, unlisted: Any
) -> None:
    _soft_stopped(target, operator)  # alice holds authority
    assert operator2.request_recovery().result == ResultCode.NOT_AUTHORITY
    assert unlisted.request_recovery().result == ResultCode.NOT_OPERATOR
    target.wait(20)
    assert state(target) == "SAFETY_ESTOPPED"
    assert operator.request_recovery().result == ResultCode.ACCEPTED
    target.wait(20)
    assert state(target) == "SAFETY_RECOVERY_PENDING"


@pytest.mark.req("SAFE-ESTOP")
@pytest.mark.req("SAFE-RECOVERY")
def test_a_recovery_request_while_the_button_is_held_is_estopped(
    target: Any, operator: Any, probe: Any
) -> None:
    _driving(target, operator)
    _press(target, probe("E-stop held: RECOVERY_REQUEST refused"))
    assert operator.request_recovery().result == ResultCode.ESTOPPED
    assert operator.confirm_recovery().result != ResultCode.ACCEPTED
    target.wait(100)
    assert state(target) == "SAFETY_ESTOPPED" and drive(target) == 0
