"""Fault injection: SAFE-RELAY (each channel, each failure mode, 3-fault escalation, latch
across power cycles, service), SAFE-NFAULT (2 cycles ignored, 3 stop), SAFE-THERMAL (ramp to
warning, to critical, hysteresis back)."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from suites.conftest import (
    CONTROL_PERIOD_MS,
    drive,
    duty_for,
    first_transition,
    last_seq,
    now_us,
    safety,
    state,
    to_mid_period,
)

RELAY_FAULT_LIMIT = 3
NFAULT_CYCLES = 3
WARNING_C, WARNING_CLEAR_C = 70.0, 60.0
CRITICAL_C, CRITICAL_CLEAR_C = 85.0, 75.0


# -- SAFE-RELAY ------------------------------------------------------------------------------

@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("channel", ["K1", "K2"])
@pytest.mark.parametrize("mode", ["stuck_open", "stuck_closed", "welded"])
@pytest.mark.needs("ground_truth", "fault:relay")
def test_relay_feedback_mismatch_stops_motors_and_counts_one_fault(
    board: Any, operator: Any, faults: Any, channel: str, mode: str
) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    board.wait(20)
    faults.relay(channel, mode)
    board.wait(50)
    if mode != "stuck_open":
        # a welded / stuck-closed contact shows only once the coils are released
        assert state(board) == "SAFETY_NORMAL"
        assert operator.soft_stop().result == ResultCode.ACCEPTED
        board.wait(60)
    s = safety(board)
    assert s["state"] == "SAFETY_ESTOPPED", f"{channel} {mode}: state {s['state']}"
    assert "RELAY" in s["reason"].upper()
    assert s["relay_fault_count"] == 1 and not s["relay_fault_latched"]
    assert drive(board) == 0
    board.wait(500)  # a persisting mismatch is one episode, one fault
    assert safety(board)["relay_fault_count"] == 1


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.needs("ground_truth")
def test_healthy_relays_pass_the_boot_self_test_and_count_nothing(board: Any) -> None:
    board.actions.power_cycle()
    board.wait(300)
    s = safety(board)
    assert s["state"] == "SAFETY_NORMAL" and s["self_test_passed"] and s["relay_fault_count"] == 0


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
@pytest.mark.needs("ground_truth", "fault:nfault")
def test_nfault_glitches_shorter_than_3_cycles_are_ignored(
    board: Any, operator: Any, faults: Any, driver: str, cycles: int
) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    # injected half a period after a tick, an N-cycle pulse is read exactly N times
    to_mid_period(board)
    before = safety(board)["counters"]["nfault_glitches_ignored"]
    faults.nfault(driver, cycles=cycles)
    board.wait(100)
    assert state(board) == "SAFETY_NORMAL"
    assert drive(board) > 0
    assert safety(board)["counters"]["nfault_glitches_ignored"] == before + 1, (
        "the firmware never saw the glitch, so ignoring it proves nothing")


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize("driver", ["front", "rear"])
@pytest.mark.needs("ground_truth", "firmware_internals", "fault:nfault")
def test_nfault_for_3_cycles_stops_the_motors(board: Any, operator: Any, faults: Any,
                                              driver: str, probe: Any, measure: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    seq = last_seq(board)
    p = probe(f"nFAULT {driver} held 3 cycles")
    p.step_ms = 1.0
    to_mid_period(board)
    t0 = now_us(board)
    p.mark("nFAULT low")
    faults.nfault(driver, cycles=NFAULT_CYCLES)
    at, _ = p.until(lambda g: g["safety"]["state"] == "SAFETY_DRIVER_FAULT", 60)
    assert at is not None, "3 cycles of nFAULT did not stop the motors"
    p.run(20)
    event = first_transition(board, seq, "SAFETY_DRIVER_FAULT")
    assert event is not None and "NFAULT" in str(event["reason"]).upper()
    delay = (int(event["t_us"]) - t0) / 1000
    spec = NFAULT_CYCLES * CONTROL_PERIOD_MS
    measure("nFAULT low -> SAFETY_DRIVER_FAULT", delay, spec, "ms", CONTROL_PERIOD_MS)
    # injected mid-period, the 3rd read comes 2.5 periods later: a 2-cycle debounce would
    # stop at 15 ms, a 4-cycle one at 35 ms
    assert spec - CONTROL_PERIOD_MS <= delay <= spec, f"stopped {delay} ms after nFAULT"
    assert drive(board) == 0


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.needs("ground_truth", "fault:nfault")
def test_permanent_nfault_blocks_recovery_until_it_clears(board: Any, operator: Any,
                                                          faults: Any) -> None:
    faults.nfault("front")
    board.wait(50)
    assert state(board) == "SAFETY_DRIVER_FAULT"
    board.actions.estop_press()
    board.wait(100)
    board.actions.estop_release()
    board.wait(100)
    assert state(board) != "SAFETY_NORMAL"
    assert operator.velocity(0.3).result != ResultCode.ACCEPTED
    assert drive(board) == 0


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
@pytest.mark.needs("ground_truth", "fault:current")
def test_current_above_5_a_trips_over_current_at_once(board: Any, operator: Any,
                                                      faults: Any) -> None:
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    faults.current(6.0)
    board.wait(20)
    s = safety(board)
    assert s["state"] == "SAFETY_DRIVER_FAULT" and "CURRENT" in s["reason"].upper()
    assert drive(board) == 0


@pytest.mark.req("SAFE-THERMAL")
@pytest.mark.needs("ground_truth")
def test_normal_driving_current_never_warms_to_the_warning(board: Any, operator: Any) -> None:
    for _ in range(10):
        operator.velocity(1.0)
        board.wait(400)
    s = safety(board)
    assert not s["thermal_warning"] and s["temperature_c"] < 40
