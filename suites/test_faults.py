"""Fault injection: SAFE-RELAY (each channel, each failure mode, 3-fault escalation, latch
across power cycles, service through the ROM port), SAFE-NFAULT (2 cycles ignored, 3 stop),
SAFE-THERMAL (ramp to warning, to critical, hysteresis back)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from firmware_ref.net.control_proto import ResultCode
from rig.pytest_plugin import rom
from rig.target import PROVISIONING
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
    driven,
    duty_for,
)

RELAY_FAULT_LIMIT = 3
NFAULT_CYCLES = 3
WARNING_C, WARNING_CLEAR_C = 70.0, 60.0
CRITICAL_C, CRITICAL_CLEAR_C = 85.0, 75.0
# what the estimate may cool between the shutdown and the board's next telemetry datagram
BOARD_COOLING_C = 1.0


# -- SAFE-RELAY ------------------------------------------------------------------------------
# Each relay fault is counted in NVS and only physical service clears the count (and, at the
# third, the SAFETY_RELAY_FAULT latch): `provision-keys service clear-relay-fault` through the
# ROM port, the same command on an emulator and on a bench. Every relay test ends serviced, so
# the next one starts at count 0. Each ROM command resets the board: a boot with a self-test,
# so the relay fault is released before one (a stuck contact would count again).


class RelayService:
    """The technician with the USB cable: the relay repaired, then the service action."""

    def __init__(self, board: Any, faults: Any) -> None:
        self.board, self.faults = board, faults
        self.done = False

    def repair_and_service(self) -> dict[str, Any]:
        """Relay fault released, then the service (its JSON: what NVS held ``before``)."""
        self.faults.clear("relay")
        self.done = True
        return rom.service_relay(self.board)


@pytest.fixture(scope="module")
def _relay_history_serviced(rig_target: Any) -> None:
    """Serviced once before this module's first relay test: a fault counted by an earlier
    module (a starved host can see a relay mismatch too) must not be read as this test's."""
    if PROVISIONING in rig_target.capabilities:
        rom.service_relay(rig_target)


@pytest.fixture
def relay_service(_relay_history_serviced: None, board: Any, faults: Any
                  ) -> Iterator[RelayService]:
    service = RelayService(board, faults)
    yield service
    if not service.done:  # the test stopped early: later tests still start at count 0
        service.repair_and_service()


def boot_state(board: Any) -> Any:
    """The first telemetry of a boot past its relay self-test (listening from now)."""
    return telemetry_until(board, lambda m: m.state.name != "SAFETY_SELF_TEST").after


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("channel", ["K1", "K2"])
@pytest.mark.parametrize("mode", ["stuck_open", "stuck_closed", "welded"])
@pytest.mark.needs("fault:relay", "instruments", "provisioning")
def test_relay_feedback_mismatch_stops_motors_as_one_fault(
    board: Any, operator: Any, faults: Any, relay_service: RelayService, channel: str,
    mode: str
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
    # the count the board persisted, read from its NVS by the service action that clears it
    serviced = relay_service.repair_and_service()
    assert serviced["before"] == {"relay_faults": 1, "relay_latch": 0}, serviced
    assert serviced["written"] is True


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
@pytest.mark.needs("fault:relay", "power_control", "estop_actuator", "instruments",
                   "provisioning")
def test_third_fault_latches_relay_fault_across_power_cycles_until_service(
    board: Any, faults: Any, dtls: Any, relay_service: RelayService
) -> None:
    faults.relay("K1", "stuck_open")  # fault 1: the running board sees the mismatch
    message = telemetry_state(board, "SAFETY_ESTOPPED")
    assert "RELAY" in message.reason.upper(), message.reason
    board.actions.power_cycle()  # fault 2: the boot self-test fails on the stuck contact
    message = boot_state(board)
    assert message.state.name == "SAFETY_ESTOPPED", "latched after 2 faults: " + \
        f"{message.state.name} ({message.reason})"
    assert "RELAY" in message.reason.upper(), message.reason
    board.actions.power_cycle()  # fault 3: latched
    message = boot_state(board)
    assert message.state.name == "SAFETY_RELAY_FAULT", f"{message.state.name} ({message.reason})"
    assert not driven(board)
    faults.clear("relay")  # the relay is repaired, but the latch stays until service
    board.actions.power_cycle()
    message = boot_state(board)
    assert message.state.name == "SAFETY_RELAY_FAULT", "the latch did not survive a power cycle"
    op = dtls(identity="op-alice")
    assert op.velocity(0.3).result != ResultCode.ACCEPTED
    assert op.confirm_recovery().result != ResultCode.ACCEPTED
    board.actions.estop_press()
    board.wait(100)
    board.actions.estop_release()
    board.wait(300)
    assert reply_state(op) == "SAFETY_RELAY_FAULT", "the button must not clear the latch"
    assert not driven(board)
    # the service: NVS held 3 faults and the latch; cleared, the board boots and self-tests
    serviced = relay_service.repair_and_service()
    assert serviced["before"] == {"relay_faults": 3, "relay_latch": 1}, serviced
    after = next_telemetry(board)  # the service's reset booted it: past its self-test
    assert after.state.name == "SAFETY_NORMAL", (after.state.name, after.reason)
    board.actions.power_cycle()  # count and latch are 0 in NVS: a normal boot, self-tested
    message = boot_state(board)
    assert message.state.name == "SAFETY_NORMAL", (message.state.name, message.reason)
    assert "SELF-TEST PASSED" in message.reason.upper(), message.reason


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

PROBE_MPS = 0.6  # above the halved limit, and light enough to stay below the 5 A trip


def _probe_duty(board: Any, operator: Any) -> tuple[ResultCode, float, float]:
    """Ask for 0.6 m/s; (the reply, the largest duty and the temperature in the board's next
    telemetry): accepted at the full limit, clamped to 0.5 m/s while the thermal warning
    halves it."""
    result = operator.velocity(PROBE_MPS).result
    board.wait(20)
    message = next_telemetry(board)
    return result, max(abs(d) for d in message.motor_duty), message.temperature_c


def _full_limit(board: Any, operator: Any) -> None:
    result, duty, temp = _probe_duty(board, operator)
    assert result == ResultCode.ACCEPTED and duty == pytest.approx(duty_for(PROBE_MPS),
                                                                   abs=0.005), (result, duty, temp)


def _halved_limit(board: Any, operator: Any) -> None:
    result, duty, temp = _probe_duty(board, operator)
    assert result == ResultCode.CLAMPED and duty == pytest.approx(duty_for(0.5),
                                                                  abs=0.005), (result, duty, temp)


@pytest.mark.req("SAFE-THERMAL")
@pytest.mark.needs("fault:current", "instruments")
def test_thermal_ramp_warning_then_critical_then_hysteresis_back(
    board: Any, operator: Any, faults: Any, measure: Any, uros: Any
) -> None:
    # the board's own telemetry carries its temperature estimate and state, read as it heats
    # (a stepped clock is stepped one telemetry period at a time)
    assert operator.velocity(0.4).result == ResultCode.ACCEPTED
    # below the 5 A over-current trip even with the motors' own current on top (on a bench:
    # the thermal_critical load step, ~4.1 A)
    faults.current(4.0)
    # just below the warning the full limit still drives: the threshold is bracketed (on the
    # real clock further below, as the estimate keeps rising while the probe goes out)
    below = WARNING_C - (1.5 if stepped(board) else 5.0)
    telemetry_until(board, lambda m: m.temperature_c >= below, 40.0, step_ms=50)
    result, duty, temp = _probe_duty(board, operator)
    assert temp < WARNING_C, f"the probe came too late to bracket the warning ({temp:.2f} C)"
    assert result == ResultCode.ACCEPTED and duty == pytest.approx(duty_for(PROBE_MPS),
                                                                   abs=0.005), (result, duty)
    warm = telemetry_until(board, lambda m: m.temperature_c >= WARNING_C, 40.0, step_ms=50)
    t_warn = warm.after.temperature_c
    measure("temperature at the warning", t_warn, WARNING_C, "C", 0.5, "SAFE-THERMAL")
    assert WARNING_C <= t_warn < WARNING_C + 0.5
    assert warm.after.state.name == "SAFETY_NORMAL"
    _halved_limit(board, operator)  # the warning halves the limit
    crit = telemetry_until(board, lambda m: m.state.name == "SAFETY_THERMAL_SHUTDOWN", 40.0,
                           step_ms=50)
    t_crit = crit.after.temperature_c
    if stepped(board):
        measure("temperature at the shutdown", t_crit, CRITICAL_C, "C", 0.5, "SAFE-THERMAL")
        assert CRITICAL_C <= t_crit < CRITICAL_C + 0.5
    else:
        # the shutdown opens K2 and with it the load: the estimate cools until the next
        # datagram, so the trip lies between the last NORMAL datagram and that one
        assert crit.before is not None and crit.before.temperature_c < CRITICAL_C + 0.5
        measure("temperature at the shutdown", t_crit, CRITICAL_C, "C", BOARD_COOLING_C,
                "SAFE-THERMAL")
        assert CRITICAL_C - BOARD_COOLING_C <= t_crit < CRITICAL_C + 0.5
    assert "THERMAL" in crit.after.reason.upper() or "TEMPERATURE" in crit.after.reason.upper()
    board.wait(20)
    assert not driven(board)
    faults.clear("current")
    # hysteresis: reset is refused until the estimate is below 75 C (it needs ~1.5 s of
    # board time to cool there from 85 C; the service call takes far less)
    assert uros.call("/safety/reset")["success"] is False, "reset accepted at >= 75 C"
    still = next_telemetry(board)
    assert still.temperature_c >= CRITICAL_CLEAR_C, still.temperature_c
    assert still.state.name == "SAFETY_THERMAL_SHUTDOWN"
    telemetry_until(board, lambda m: m.temperature_c < CRITICAL_CLEAR_C, 40.0, step_ms=50)
    reply = uros.call("/safety/reset")
    assert reply == {"success": True, "message": "accepted"}, reply
    assert operator.confirm_recovery().result == ResultCode.ACCEPTED
    board.wait(20)
    now = next_telemetry(board)
    assert now.state.name == "SAFETY_NORMAL"
    # just below 75 C is between 60 and 75 C: the warning (and the halved limit) stays on
    assert WARNING_CLEAR_C <= now.temperature_c < CRITICAL_CLEAR_C, now.temperature_c
    _halved_limit(board, operator)
    cool = telemetry_until(board, lambda m: m.temperature_c < WARNING_CLEAR_C, 40.0,
                           step_ms=50)
    assert cool.after.state.name == "SAFETY_NORMAL"
    board.wait(20)  # the warning clears on the next control tick
    _full_limit(board, operator)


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
