"""Fault injection: SAFE-RELAY (each channel, each failure mode, 3-fault escalation, latch
across power cycles, service), SAFE-NFAULT (2 cycles ignored, 3 stop), SAFE-THERMAL (ramp to
warning, to critical, hysteresis back)."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.board_timing import (
    board_now_us,
    next_telemetry,
    nfault_pulse,
    reply_state,
    stepped,
    stepped_when,
    telemetry_state,
    telemetry_until,
    to_mid_period,
)
from suites.conftest import (
    CONTROL_PERIOD_MS,
    drive,
    driven,
    duty_for,
    safety,
    state,
)

RELAY_FAULT_LIMIT = 3
NFAULT_CYCLES = 3
WARNING_C, WARNING_CLEAR_C = 70.0, 60.0
CRITICAL_C, CRITICAL_CLEAR_C = 85.0, 75.0


# -- SAFE-RELAY ------------------------------------------------------------------------------

@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("channel", ["K1", "K2"])
@pytest.mark.parametrize("mode", ["stuck_open", "stuck_closed", "welded"])
# firmware_internals: each relay fault is counted in NVS and only the technician's service
# action clears the count; a bench without it would latch SAFETY_RELAY_FAULT after three
# of these and fail everything after them
@pytest.mark.needs("fault:relay", "instruments", "firmware_internals")
def test_relay_feedback_mismatch_stops_motors_as_one_fault(
    board: Any, operator: Any, faults: Any, channel: str, mode: str
) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    board.wait(20)
    faults.relay(channel, mode)
    board.wait(50)
    if mode != "stuck_open":
        # a welded / stuck-closed contact shows only once the coils are released
        assert reply_state(operator) == "SAFETY_NORMAL"
        assert operator.soft_stop().result == ResultCode.ACCEPTED
        board.wait(60)
    message = next_telemetry(board)
    assert message.state.name == "SAFETY_ESTOPPED", f"{channel} {mode}: {message.state.name}"
    assert "RELAY" in message.reason.upper(), message.reason
    assert not driven(board)
    # a persisting mismatch is one episode, one fault: three would latch SAFETY_RELAY_FAULT
    board.wait(500)
    message = next_telemetry(board)
    assert message.state.name == "SAFETY_ESTOPPED", message.state.name
    assert "RELAY" in message.reason.upper(), message.reason


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.needs("power_control", "instruments")
def test_healthy_relays_pass_the_boot_self_test(board: Any) -> None:
    board.actions.power_cycle()
    # the first state after the self-test, from the fresh boot's own telemetry
    edge = telemetry_until(board, lambda m: m.state.name != "SAFETY_SELF_TEST")
    assert edge.after.state.name == "SAFETY_NORMAL", (edge.after.state.name, edge.after.reason)
    assert "SELF-TEST PASSED" in edge.after.reason.upper(), edge.after.reason
    assert board.instruments().senses()["motor_supply"], "K1/K2 closed: the motor supply is on"


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.needs("ground_truth", "firmware_internals", "fault:relay")
def test_third_fault_latches_relay_fault_across_power_cycles_until_service(
    board: Any, faults: Any, dtls: Any, probe: Any
) -> None:
    p = probe("relay K1 stuck open: three faults -> RELAY_FAULT")
    faults.relay("K1", "stuck_open")
    p.run(60)
    assert safety(board)["relay_fault_count"] == 1
    for expected in (2, 3):
        board.actions.power_cycle()  # boot self-test fails on the stuck contact
        p.run(300)
        assert safety(board)["relay_fault_count"] == expected
    s = safety(board)
    assert s["state"] == "SAFETY_RELAY_FAULT" and s["relay_fault_latched"]
    faults.clear("relay")  # the relay is repaired, but the latch stays until service
    board.actions.power_cycle()
    p.run(300)
    assert state(board) == "SAFETY_RELAY_FAULT"
    op = dtls(identity="op-alice")
    assert op.velocity(0.3).result != ResultCode.ACCEPTED
    assert op.confirm_recovery().result != ResultCode.ACCEPTED
    board.actions.estop_press()
    board.wait(100)
    board.actions.estop_release()
    board.wait(300)
    assert state(board) == "SAFETY_RELAY_FAULT", "the button must not clear the latch"
    assert board.actions.service_relay() == "accepted"
    board.wait(20)
    s = safety(board)
    assert s["state"] == "SAFETY_ESTOPPED" and not s["relay_fault_latched"]
    assert s["relay_fault_count"] == 0
    board.actions.power_cycle()
    p.run(300)
    assert state(board) == "SAFETY_NORMAL"


# -- SAFE-NFAULT -----------------------------------------------------------------------------

@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize("driver", ["front", "rear"])
@pytest.mark.parametrize("cycles", [1, 2])
@pytest.mark.needs("fault:nfault", "instruments")
def test_nfault_glitches_shorter_than_3_cycles_are_ignored(
    board: Any, operator: Any, faults: Any, driver: str, cycles: int
) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    if stepped(board):
        # injected half a period after a tick, an N-cycle pulse is read exactly N times
        to_mid_period(board)
    # on a bench, the pulse's measured length says a control tick read it (nfault_pulse)
    nfault_pulse(board, faults, driver, cycles)
    board.wait(100)
    assert reply_state(operator) == "SAFETY_NORMAL"
    assert driven(board)


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize("driver", ["front", "rear"])
@pytest.mark.needs("fault:nfault", "instruments")
def test_nfault_for_3_cycles_stops_the_motors(board: Any, operator: Any, faults: Any,
                                              driver: str, measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    if stepped(board):
        to_mid_period(board)
        t0 = board_now_us(board)
        nfault_pulse(board, faults, driver, NFAULT_CYCLES)
        delay = stepped_when(board, lambda: reply_state(operator) == "SAFETY_DRIVER_FAULT",
                             t0, 60)
        assert delay is not None, "3 cycles of nFAULT did not stop the motors"
        spec = NFAULT_CYCLES * CONTROL_PERIOD_MS
        measure("nFAULT low -> SAFETY_DRIVER_FAULT", delay, spec, "ms", CONTROL_PERIOD_MS)
        # injected mid-period, the 3rd read comes 2.5 periods later: a 2-cycle debounce would
        # stop at 15 ms, a 4-cycle one at 35 ms
        assert spec - CONTROL_PERIOD_MS <= delay <= spec, f"stopped {delay} ms after nFAULT"
    else:
        # a bench cannot place a pulse against the board's ticks: the contrast with the
        # ignored 15 ms pulse above is what shows the 3-cycle debounce
        nfault_pulse(board, faults, driver, NFAULT_CYCLES)
    message = telemetry_state(board, "SAFETY_DRIVER_FAULT", timeout_s=10.0)
    assert "NFAULT" in message.reason.upper(), message.reason
    board.wait(20)
    assert not driven(board)


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.needs("fault:nfault", "estop_actuator", "instruments")
def test_permanent_nfault_blocks_recovery_until_it_clears(board: Any, operator: Any,
                                                          faults: Any) -> None:
    faults.nfault("front")
    board.wait(50)
    assert reply_state(operator) == "SAFETY_DRIVER_FAULT"
    board.actions.estop_press()
    board.wait(100)
    board.actions.estop_release()
    board.wait(100)
    assert reply_state(operator) != "SAFETY_NORMAL"
    assert operator.velocity(0.3).result != ResultCode.ACCEPTED
    board.wait(20)
    assert not driven(board)


# -- SAFE-THERMAL ----------------------------------------------------------------------------

@pytest.mark.req("SAFE-THERMAL")
@pytest.mark.needs("ground_truth", "fault:current")
def test_thermal_ramp_warning_then_critical_then_hysteresis_back(
    board: Any, operator: Any, faults: Any, probe: Any, measure: Any, uros: Any
) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    p = probe("thermal: 4.0 A load heats the drivers, then cools")
    p.mark("4.0 A injected")
    # below the 5 A over-current trip even with the motors' own current on top
    faults.current(4.0)
    at, gt = p.until(lambda g: g["safety"]["thermal_warning"], 12000)
    assert at is not None, "no thermal warning within 12 s at 4.0 A"
    t_warn = gt["safety"]["temperature_c"]
    measure("temperature at the warning", t_warn, WARNING_C, "C", 0.5, "SAFE-THERMAL")
    assert WARNING_C <= t_warn < WARNING_C + 0.5
    assert gt["safety"]["effective_speed_limit_mps"] == pytest.approx(0.5)
    assert gt["safety"]["state"] == "SAFETY_NORMAL"
    assert operator.velocity(2.0).result == ResultCode.CLAMPED
    board.wait(20)
    assert drive(board) == pytest.approx(duty_for(0.5), abs=0.005)
    p.mark("warning")
    at, gt = p.until(lambda g: g["safety"]["state"] == "SAFETY_THERMAL_SHUTDOWN", 12000)
    assert at is not None, "no thermal shutdown within 24 s at 4.0 A"
    t_crit = gt["safety"]["temperature_c"]
    measure("temperature at the shutdown", t_crit, CRITICAL_C, "C", 0.5, "SAFE-THERMAL")
    assert CRITICAL_C <= t_crit < CRITICAL_C + 0.5
    assert all(m["drive"] == 0 for m in gt["motors"])
    p.mark("shutdown; load removed")
    faults.clear("current")
    # hysteresis: reset is refused until the estimate is below 75 C (it needs ~1.5 s of
    # board time to cool there from 85 C; the service call takes far less)
    assert uros.call("/safety/reset")["success"] is False, "reset accepted at >= 75 C"
    still = safety(board)
    assert still["temperature_c"] >= CRITICAL_CLEAR_C, still["temperature_c"]
    assert still["state"] == "SAFETY_THERMAL_SHUTDOWN"
    at, gt = p.until(lambda g: g["safety"]["temperature_c"] < CRITICAL_CLEAR_C, 10000)
    assert at is not None, "never cooled below 75 C"
    p.mark("below 75 C")
    reply = uros.call("/safety/reset")
    assert reply == {"success": True, "message": "accepted"}, reply
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    s = safety(board)
    assert s["state"] == "SAFETY_NORMAL"
    # just below 75 C is between 60 and 75 C: the warning (and the halved limit) stays on
    assert WARNING_CLEAR_C <= s["temperature_c"] < CRITICAL_CLEAR_C, s["temperature_c"]
    assert s["thermal_warning"]
    assert s["effective_speed_limit_mps"] == pytest.approx(0.5)
    at, gt = p.until(lambda g: not g["safety"]["thermal_warning"], 15000)
    assert at is not None, "the warning never cleared"
    assert gt["safety"]["temperature_c"] < WARNING_CLEAR_C
    assert gt["safety"]["effective_speed_limit_mps"] == pytest.approx(1.0)


@pytest.mark.req("SAFE-THERMAL")
@pytest.mark.needs("fault:current", "instruments")
def test_current_above_5_a_trips_over_current_at_once(board: Any, operator: Any,
                                                      faults: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    faults.current(6.0)  # on a bench: the over-current load step (~6.2 A)
    board.wait(20)
    assert reply_state(operator) == "SAFETY_DRIVER_FAULT"
    message = next_telemetry(board)
    assert message.state.name == "SAFETY_DRIVER_FAULT"
    assert "CURRENT" in message.reason.upper(), message.reason
    assert not driven(board)


@pytest.mark.req("SAFE-THERMAL")
@pytest.mark.needs("instruments")
def test_normal_driving_current_never_warms_to_the_warning(board: Any, operator: Any) -> None:
    for _ in range(10):
        operator.velocity(1.0)
        board.wait(400)
    message = next_telemetry(board)
    assert message.state.name == "SAFETY_NORMAL"
    assert message.temperature_c < 40, message.temperature_c
    # no warning: the full limit still drives (a warning would clamp 1.0 m/s to 0.5)
    assert operator.velocity(1.0).result == ResultCode.ACCEPTED
