"""The Firmware on the register-level SimBoard: every SAFE-* rule through the real drivers,
faults injected into the simulated chips, ground truth read off the simulated hardware."""

from __future__ import annotations

import pytest

from firmware_ref.board import INA219_ADDR, MCP23017_ADDR
from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import ms
from firmware_ref.safety import RequestResult, SafetyReason, SafetyState
from rig.sim.relay import RelayFailure
from rig.sim.runner import SimRunner

S = SafetyState
R = SafetyReason


def booted(**kwargs: object) -> SimRunner:
    runner = SimRunner(**kwargs)  # type: ignore[arg-type]
    runner.boot()
    runner.run_until_us(ms(100))
    assert runner.firmware.core.state is S.SAFETY_NORMAL, runner.firmware.core.transitions
    return runner


def moving(runner: SimRunner) -> bool:
    return any(d != 0.0 for d in runner.board.motor_drive_duties())


def rim_mps(runner: SimRunner) -> float:
    return max(abs(w) for w in runner.board.wheel_speeds_radps()) * 0.030


def recover(runner: SimRunner) -> None:
    fw = runner.firmware
    assert fw.safety_reset() is RequestResult.ACCEPTED, fw.core.last_request
    runner.run_for_ms(200)
    assert fw.core.state is S.SAFETY_RECOVERY_PENDING
    assert fw.safety_confirm_reset() is RequestResult.ACCEPTED, fw.core.last_request


def test_boot_self_test_energises_the_relay_and_drives_open_loop() -> None:
    runner = booted()
    assert runner.board.motor_power_present
    assert runner.firmware.cmd_vel_callback("uros", 0.5, 0.0, 0.0).value == "accepted"
    for _ in range(5):  # keep the command fresh while the wheels spin up
        runner.run_for_ms(100)
        runner.firmware.cmd_vel_callback("uros", 0.5, 0.0, 0.0)
    assert rim_mps(runner) == pytest.approx(0.5, rel=0.05)
    assert runner.board.pose.x_m > 0.1
    status = runner.firmware.status()
    assert status.safety.power is not None and status.safety.power.bus_voltage_v > 7.0
    runner.run_for_ms(1000)  # BNO055: 650 ms power-on, then the mode switches
    status = runner.firmware.status()
    assert status.imu_ready and status.heading_deg is not None


@pytest.mark.req("SAFE-CLAMP")
def test_ground_truth_wheel_speed_stays_under_the_limit() -> None:
    runner = booted()
    fw = runner.firmware
    fw.safety_set_speed_limit(0.6)
    for _ in range(10):
        assert fw.cmd_vel_callback("dtls", 5.0, 5.0, 0.0).value == "clamped"
        runner.run_for_ms(100)
    assert 0.5 < rim_mps(runner) <= 0.6 * 1.02  # open loop: within the duty map's accuracy


@pytest.mark.req("SAFE-CLAMP")
def test_speed_limit_persists_in_nvs_across_a_power_cycle() -> None:
    runner = booted(nvs=True)
    runner.firmware.safety_set_speed_limit(0.8)
    with pytest.raises(ValueError, match="hard cap"):
        runner.firmware.safety_set_speed_limit(1.5)
    fw = runner.power_cycle()
    assert fw.safety_get_speed_limit() == 0.8


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_cmd_vel_timeout_on_the_first_tick_at_or_after_500_ms() -> None:
    runner = booted()
    runner.run_until_us(ms(205))
    runner.firmware.cmd_vel_callback("uros", 0.4, 0.0, 0.0)
    runner.run_until_us(ms(709.999))
    assert moving(runner)
    runner.run_until_us(ms(710))
    assert not moving(runner)
    assert runner.firmware.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-ESTOP")
def test_button_cuts_power_at_once_and_estops_50_ms_after_the_last_bounce() -> None:
    runner = booted()
    fw = runner.firmware
    runner.run_until_us(ms(300))
    fw.cmd_vel_callback("uros", 0.4, 0.0, 0.0)
    runner.board.press_button()
    runner.run_for_ms(10)  # the bounces are over after 5 ms
    last_edge = runner.board.button.last_edge_times_us[-1]
    assert len(runner.board.button.last_edge_times_us) >= 3  # it really bounced
    assert not runner.board.motor_power_present  # hardware: the coil supply is cut
    runner.run_until_us(last_edge + ms(50) - 1)
    assert fw.core.state is S.SAFETY_NORMAL
    runner.run_until_us(last_edge + ms(50))
    assert fw.core.state is S.SAFETY_ESTOPPED and fw.estop_active
    assert (
        not runner.board.relay_coil_pins[0].level() and not runner.board.relay_coil_pins[1].level()
    )
    assert fw.cmd_vel_callback("dtls", 0.4, 0.0, 0.0).value == "not_normal"
    runner.run_for_ms(100)
    assert not moving(runner)


@pytest.mark.req("SAFE-RECOVERY")
def test_release_pending_then_revert_at_exactly_10_s() -> None:
    runner = booted()
    fw = runner.firmware
    runner.board.press_button()
    runner.run_for_ms(200)
    runner.board.release_button()
    runner.run_for_ms(10)
    pending_at = runner.board.button.last_edge_times_us[-1] + ms(50)
    runner.run_until_us(pending_at)
    assert fw.core.state is S.SAFETY_RECOVERY_PENDING
    assert not moving(runner)
    runner.run_until_us(pending_at + ms(10_000) - 1)
    assert fw.core.state is S.SAFETY_RECOVERY_PENDING
    runner.run_until_us(pending_at + ms(10_000))
    assert fw.core.state is S.SAFETY_ESTOPPED and fw.core.reason is R.RECOVERY_TIMEOUT


@pytest.mark.req("SAFE-RECOVERY")
def test_confirm_in_time_drives_again() -> None:
    runner = booted()
    fw = runner.firmware
    runner.board.press_button()
    runner.run_for_ms(200)
    runner.board.release_button()
    runner.run_for_ms(100)
    assert fw.safety_confirm_reset("console") is RequestResult.ACCEPTED
    runner.run_for_ms(20)  # relay pulls in
    fw.cmd_vel_callback("uros", 0.3, 0.0, 0.0)
    runner.run_for_ms(100)
    assert moving(runner) and runner.board.motor_power_present


@pytest.mark.req("SAFE-WATCHDOG")
@pytest.mark.parametrize(("stall_ms", "trips"), [(990, False), (1000, True), (1500, True)])
def test_stalled_loop_trips_the_watchdog_at_last_feed_plus_1000_ms(
    stall_ms: int, trips: bool
) -> None:
    runner = booted()
    fw = runner.firmware
    runner.run_until_us(ms(500))  # the 500 ms tick fed it
    fw.cmd_vel_callback("uros", 0.3, 0.0, 0.0)
    runner.stall_control_loop(stall_ms)
    runner.run_until_us(ms(1500) - 1)
    assert fw.core.state is S.SAFETY_NORMAL
    runner.run_until_us(ms(1500))
    if trips:
        assert fw.core.state is S.SAFETY_ESTOPPED and fw.core.reason is R.WATCHDOG
        runner.run_for_ms(5)
        assert not runner.board.motor_power_present
    else:
        assert fw.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("channel", [0, 1])
@pytest.mark.parametrize("failure", [RelayFailure.STUCK_OPEN, RelayFailure.STUCK_CLOSED])
def test_boot_self_test_catches_each_failure_on_each_channel(
    channel: int, failure: RelayFailure
) -> None:
    runner = SimRunner()
    runner.board.relay_fail(channel, failure)
    runner.boot()
    runner.run_for_ms(200)
    fw = runner.firmware
    assert fw.core.state is S.SAFETY_ESTOPPED and fw.core.reason is R.RELAY_SELF_TEST_FAILED
    assert f"K{channel + 1}" in fw.core.transitions[-1].detail
    assert fw.core.relay_fault_count == 1


@pytest.mark.req("SAFE-RELAY")
def test_stuck_open_is_seen_while_energised() -> None:
    runner = booted()
    runner.run_until_us(ms(205))
    runner.firmware.cmd_vel_callback("uros", 0.3, 0.0, 0.0)
    runner.board.relay_fail(1, RelayFailure.STUCK_OPEN)
    runner.run_until_us(ms(210))
    fw = runner.firmware
    assert fw.core.state is S.SAFETY_ESTOPPED and fw.core.reason is R.RELAY_MISMATCH
    assert not moving(runner)


@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize("failure", [RelayFailure.WELDED, RelayFailure.STUCK_CLOSED])
def test_welded_or_stuck_closed_is_seen_once_released(failure: RelayFailure) -> None:
    runner = booted()
    fw = runner.firmware
    runner.board.relay_fail(0, failure)
    runner.run_for_ms(100)
    assert fw.core.state is S.SAFETY_NORMAL  # energised: nothing to see yet
    fw.soft_stop("console")
    runner.run_for_ms(100)
    assert fw.core.reason is R.RELAY_MISMATCH
    assert fw.core.relay_fault_count == 1
    runner.run_for_ms(1000)
    assert fw.core.relay_fault_count == 1  # one episode, one fault
    assert fw.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE


@pytest.mark.req("SAFE-RELAY")
def test_three_faults_latch_through_nvs_and_only_service_clears() -> None:
    runner = booted(nvs=True)
    for n in (1, 2, 3):
        runner.board.relay_fail(0, RelayFailure.STUCK_OPEN)
        runner.run_for_ms(30)
        assert runner.firmware.core.relay_fault_count == n
        runner.board.relay_clear(0)
        if n < 3:
            runner.run_for_ms(30)
            recover(runner)
            runner.run_for_ms(50)
    fw = runner.firmware
    assert fw.core.state is S.SAFETY_RELAY_FAULT
    runner.board.press_button()
    runner.run_for_ms(100)
    runner.board.release_button()
    runner.run_for_ms(100)
    assert fw.safety_reset() is RequestResult.REFUSED_RELAY_FAULT
    fw = runner.power_cycle()
    runner.run_for_ms(300)
    assert fw.core.state is S.SAFETY_RELAY_FAULT and fw.core.reason is R.RELAY_FAULT_RESTORED
    assert not runner.board.motor_power_present
    assert fw.service_clear_relay_fault() is RequestResult.ACCEPTED
    fw = runner.power_cycle()
    runner.run_for_ms(200)
    assert fw.core.state is S.SAFETY_NORMAL and fw.core.relay_fault_count == 0


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize(("cycles", "stops"), [(1, False), (2, False), (3, True), (5, True)])
def test_nfault_debounce_through_the_mcp23017(cycles: int, stops: bool) -> None:
    runner = booted()
    fw = runner.firmware
    period = fw.config.control_period_us
    runner.run_until_us(ms(205))
    fw.cmd_vel_callback("uros", 0.3, 0.0, 0.0)
    runner.board.nfault_inject_cycles(1, cycles, period)
    runner.run_until_us(ms(205) + cycles * period)
    assert (fw.core.state is S.SAFETY_DRIVER_FAULT) is stops
    if stops:
        assert fw.core.last_transition_us == ms(230)  # the third cycle that saw it
        assert not moving(runner)
    runner.run_for_ms(100)
    assert moving(runner) is not stops


@pytest.mark.req("SAFE-NFAULT")
def test_mcp23017_that_stops_answering_stops_the_motors() -> None:
    runner = booted()
    runner.run_until_us(ms(205))
    runner.board.i2c_nack(MCP23017_ADDR)
    runner.run_until_us(ms(230))
    fw = runner.firmware
    assert fw.core.state is S.SAFETY_DRIVER_FAULT and fw.core.reason is R.NFAULT
    runner.board.i2c_clear_nack()
    runner.run_for_ms(50)
    recover(runner)


@pytest.mark.req("SAFE-THERMAL")
def test_sustained_current_reaches_warning_then_critical_then_cools() -> None:
    cfg = FirmwareConfig()
    runner = booted()
    fw = runner.firmware
    runner.board.inject_current(3.2)  # steady state 82 C: warning only
    runner.run_for_ms(30_000)
    assert fw.core.power.warning and fw.core.state is S.SAFETY_NORMAL
    assert fw.core.effective_speed_limit_mps == pytest.approx(0.5)
    runner.board.inject_current(3.7)  # steady state 102 C
    runner.run_for_ms(15_000)
    assert fw.core.state is S.SAFETY_THERMAL_SHUTDOWN
    runner.board.clear_injected_current()
    runner.run_for_ms(500)
    assert fw.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE
    while fw.core.power.temperature_c >= cfg.thermal_critical_clear_c:
        runner.run_for_ms(100)
    recover(runner)
    assert fw.core.power.warning  # hysteresis: 75 C is still above the 60 C warning clear


@pytest.mark.req("SAFE-THERMAL")
def test_over_current_and_brown_out_stop_the_motors() -> None:
    runner = booted()
    fw = runner.firmware
    runner.board.inject_current(5.5)
    runner.run_for_ms(20)
    assert fw.core.state is S.SAFETY_DRIVER_FAULT and fw.core.reason is R.OVERCURRENT
    runner.board.clear_injected_current()
    runner.run_for_ms(50)
    recover(runner)
    runner.run_for_ms(50)
    runner.board.brownout(5.6, None)
    runner.run_for_ms(20)
    assert fw.core.state is S.SAFETY_DRIVER_FAULT and fw.core.reason is R.BROWNOUT
    runner.board.clear_brownout()
    runner.run_for_ms(50)
    recover(runner)


@pytest.mark.req("SAFE-THERMAL")
def test_deep_brown_out_resets_the_chips_and_the_firmware_fails_safe() -> None:
    runner = booted()
    fw = runner.firmware
    runner.board.brownout(3.5, ms(50))  # MCP23017, INA219 and BNO055 lose their registers
    runner.run_for_ms(100)
    assert fw.core.state is S.SAFETY_DRIVER_FAULT
    runner.run_for_ms(100)
    recover(runner)  # the drivers re-initialised the chips on their own
    assert fw.core.state is S.SAFETY_NORMAL


def test_ina219_that_stops_answering_is_a_driver_fault() -> None:
    runner = booted()
    runner.board.i2c_nack(INA219_ADDR)
    runner.run_for_ms(40)
    assert runner.firmware.core.reason is R.POWER_MONITOR_FAILED


@pytest.mark.req("SAFE-RECOVERY")
def test_a_power_cycle_leaves_no_timer_of_the_old_firmware_behind() -> None:
    runner = booted()
    runner.board.press_button()
    runner.run_for_ms(100)
    runner.board.release_button()
    runner.run_for_ms(100)
    assert runner.firmware.core.state is S.SAFETY_RECOVERY_PENDING
    fw = runner.power_cycle()
    runner.run_for_ms(150)
    assert fw.core.state is S.SAFETY_NORMAL
    for _ in range(120):  # past the old recovery deadline, driving all along
        fw.cmd_vel_callback("uros", 0.2, 0.0, 0.0)
        runner.run_for_ms(100)
    assert fw.core.state is S.SAFETY_NORMAL and fw.core.relay_fault_count == 0
    assert moving(runner)
