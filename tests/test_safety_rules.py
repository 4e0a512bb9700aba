"""Every SAFE-* timing rule on the pure SafetyCore with a stepped clock, asserted exactly."""

from __future__ import annotations

import math

import pytest
from safety_fakes import Rig

from firmware_ref.hal import ms
from firmware_ref.safety import RequestResult, SafetyReason, SafetyState
from firmware_ref.safety.thermal import ThermalModel
from firmware_ref.settings import MemorySettingsStore, PersistedSettings

S = SafetyState
R = SafetyReason
BOOTED_US = ms(100)  # boot self-test: 5 patterns x (20 ms settle on a 10 ms grid)


def booted() -> Rig:
    rig = Rig()
    rig.run_until(BOOTED_US)
    assert rig.core.state is S.SAFETY_NORMAL, rig.core.transitions
    return rig


def drive(rig: Rig, vx: float = 0.4) -> None:
    rig.core.cmd_vel_callback("test", vx, 0.0, 0.0)
    assert rig.outputs.moving


def recover(rig: Rig) -> None:
    assert rig.core.safety_reset() is RequestResult.ACCEPTED, rig.core.last_request
    rig.run_ms(200)  # a self-test, if one is due, finishes well inside this
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING, rig.core.transitions
    assert rig.core.safety_confirm_reset() is RequestResult.ACCEPTED, rig.core.last_request


# boot -----------------------------------------------------------------------------------------
def test_boot_runs_the_relay_self_test_then_normal() -> None:
    rig = Rig()
    assert rig.core.state is S.SAFETY_SELF_TEST
    rig.run_until(BOOTED_US - 1)
    assert rig.core.state is S.SAFETY_SELF_TEST
    rig.run_until(BOOTED_US)
    assert rig.core.state is S.SAFETY_NORMAL and rig.core.reason is R.SELF_TEST_PASSED
    assert rig.outputs.coils == (True, True)


def test_boot_with_button_pressed_stays_estopped_and_self_tests_on_release() -> None:
    rig = Rig(button_pressed=True)
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.BUTTON_PRESSED
    rig.run_ms(500)
    rig.release()
    rig.run_ms(49)
    assert rig.core.state is S.SAFETY_ESTOPPED
    rig.run_ms(1)
    assert rig.core.state is S.SAFETY_SELF_TEST
    rig.run_ms(200)
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING
    assert rig.core.safety_confirm_reset() is RequestResult.ACCEPTED


# SAFE-CMDVEL-TIMEOUT -------------------------------------------------------------------------
@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_motors_stop_on_first_tick_at_or_after_500_ms_between_ticks() -> None:
    rig = booted()
    rig.run_until(ms(105))
    drive(rig)
    rig.run_until(ms(600))  # tick at 600: 495 ms old, still driving
    assert rig.outputs.moving
    rig.run_until(ms(609.999))
    assert rig.outputs.moving
    rig.run_until(ms(610))  # first tick with age >= 500 ms
    assert not rig.outputs.moving
    assert rig.core.counters.cmd_vel_timeouts == 1
    assert rig.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_timeout_at_exactly_500_ms_on_a_tick_boundary() -> None:
    rig = booted()
    rig.run_until(ms(200))  # the 200 ms tick has run
    drive(rig)
    rig.run_until(ms(690))
    assert rig.outputs.moving
    rig.run_until(ms(699.999))
    assert rig.outputs.moving
    rig.run_until(ms(700))
    assert not rig.outputs.moving


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_a_fresh_command_before_the_timeout_keeps_driving_and_after_it_resumes() -> None:
    rig = booted()
    drive(rig)
    for _ in range(5):
        rig.run_ms(400)
        drive(rig)
    rig.run_ms(490)
    assert rig.outputs.moving
    rig.run_ms(20)
    assert not rig.outputs.moving
    drive(rig)  # still NORMAL: a new command drives at once
    assert rig.core.counters.cmd_vel_timeouts == 1


# SAFE-ESTOP ---------------------------------------------------------------------------------
@pytest.mark.req("SAFE-ESTOP")
def test_estop_exactly_50_ms_after_the_last_bounce() -> None:
    rig = booted()
    rig.run_until(ms(200))
    drive(rig)
    rig.press(bounces=3, bounce_gap_us=1_000)  # edges at 200..206 ms, last one "pressed"
    last_bounce = rig.now_us
    assert last_bounce == ms(206)
    rig.run_until(last_bounce + ms(50) - 1)
    assert rig.core.state is S.SAFETY_NORMAL
    rig.run_until(last_bounce + ms(50))
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.BUTTON_PRESSED
    assert rig.core.last_transition_us == last_bounce + ms(50)
    assert not rig.outputs.moving
    assert rig.outputs.coils == (False, False)
    assert rig.core.status().estop_active


@pytest.mark.req("SAFE-ESTOP")
def test_a_short_glitch_does_not_estop() -> None:
    rig = booted()
    rig.edge(True)
    rig.run_ms(10)
    rig.edge(False)
    rig.run_ms(100)
    assert rig.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-ESTOP")
def test_no_software_path_reenables_motors_while_estopped() -> None:
    rig = booted()
    rig.press()
    rig.run_ms(60)
    assert rig.core.state is S.SAFETY_ESTOPPED
    core = rig.core
    assert core.cmd_vel_callback("dtls", 0.5, 0.0, 0.0).value == "not_normal"
    assert core.safety_reset() is RequestResult.REFUSED_BUTTON_PRESSED
    assert core.safety_confirm_reset() is RequestResult.REFUSED_WRONG_STATE
    core.safety_set_speed_limit(1.2)
    assert core.soft_stop() is RequestResult.ACCEPTED
    rig.run_ms(1000)
    assert not rig.outputs.moving and rig.outputs.coils == (False, False)
    assert core.state is S.SAFETY_ESTOPPED


# SAFE-RECOVERY ------------------------------------------------------------------------------
def _estopped_then_released() -> tuple[Rig, int]:
    rig = booted()
    rig.press()
    rig.run_ms(100)
    rig.run_until(ms(1000))
    rig.release()
    released = rig.now_us
    rig.run_until(released + ms(50))
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING
    return rig, released + ms(50)


@pytest.mark.req("SAFE-RECOVERY")
def test_release_leads_to_recovery_pending_with_motors_stopped() -> None:
    rig, pending_at = _estopped_then_released()
    assert rig.core.last_transition_us == pending_at
    assert rig.core.recovery_deadline_us == pending_at + ms(10_000)
    assert rig.core.cmd_vel_callback("t", 0.3, 0.0, 0.0).value == "not_normal"
    assert not rig.outputs.moving


@pytest.mark.req("SAFE-RECOVERY")
def test_confirm_just_inside_the_window_returns_to_normal() -> None:
    rig, pending_at = _estopped_then_released()
    rig.run_until(pending_at + ms(10_000) - 1)
    assert rig.core.safety_confirm_reset("console") is RequestResult.ACCEPTED
    assert rig.core.state is S.SAFETY_NORMAL and rig.core.reason is R.CONFIRMED
    rig.run_ms(100)
    drive(rig)


@pytest.mark.req("SAFE-RECOVERY")
def test_no_confirm_reverts_to_estopped_at_exactly_10_s() -> None:
    rig, pending_at = _estopped_then_released()
    rig.run_until(pending_at + ms(10_000) - 1)
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING
    rig.run_until(pending_at + ms(10_000))
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.RECOVERY_TIMEOUT
    assert rig.core.last_transition_us == pending_at + ms(10_000)
    assert rig.core.safety_confirm_reset() is RequestResult.REFUSED_WRONG_STATE
    # the operator may start again: the button is released
    assert rig.core.safety_reset() is RequestResult.ACCEPTED
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING


@pytest.mark.req("SAFE-RECOVERY")
def test_confirm_at_the_deadline_before_the_timer_ran_is_too_late() -> None:
    rig, pending_at = _estopped_then_released()
    rig.clock.set_us(pending_at + ms(10_000))  # the clock moved, the one-shot has not run
    assert rig.core.safety_confirm_reset() is RequestResult.REFUSED_TOO_LATE
    assert rig.core.state is S.SAFETY_ESTOPPED


@pytest.mark.req("SAFE-RECOVERY")
def test_reset_outside_a_stopped_state_is_refused_and_changes_nothing() -> None:
    rig = booted()
    assert rig.core.safety_reset() is RequestResult.REFUSED_WRONG_STATE
    assert rig.core.state is S.SAFETY_NORMAL
    rig, pending_at = _estopped_then_released()
    rig.run_ms(5000)
    assert rig.core.safety_reset() is RequestResult.REFUSED_WRONG_STATE
    assert rig.core.recovery_deadline_us == pending_at + ms(10_000)  # window not extended
    assert "safety_reset from operator: refused" in rig.core.last_request


@pytest.mark.req("SAFE-RECOVERY")
def test_pressing_again_while_pending_estops() -> None:
    rig, _ = _estopped_then_released()
    rig.press()
    rig.run_ms(50)
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.BUTTON_PRESSED
    assert rig.core.recovery_deadline_us is None


@pytest.mark.req("SAFE-RECOVERY")
def test_soft_stop_recovers_by_reset_and_confirm() -> None:
    rig = booted()
    drive(rig)
    rig.core.soft_stop("dtls:op")
    assert rig.core.state is S.SAFETY_ESTOPPED and not rig.outputs.moving
    assert rig.core.safety_confirm_reset() is RequestResult.REFUSED_WRONG_STATE
    rig.run_ms(30)  # relay released and confirmed open
    recover(rig)
    assert rig.core.state is S.SAFETY_NORMAL
    assert not rig.outputs.moving  # needs a fresh command


# SAFE-WATCHDOG ------------------------------------------------------------------------------
@pytest.mark.req("SAFE-WATCHDOG")
def test_watchdog_fires_at_exactly_last_feed_plus_1000_ms_while_the_loop_is_stalled() -> None:
    rig = booted()
    rig.run_until(ms(500))  # tick at 500 fed the watchdog
    drive(rig)
    rig.stall(ms(2000))  # the loop will not run again before 2500 ms
    rig.run_until(ms(1500) - 1)
    assert rig.core.state is S.SAFETY_NORMAL
    rig.run_until(ms(1500))
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.WATCHDOG
    assert not rig.outputs.moving and rig.outputs.coils == (False, False)
    assert rig.ticks_at[-1] == ms(500)  # the stop came from the watchdog, not from the loop


@pytest.mark.req("SAFE-WATCHDOG")
def test_stall_just_under_1000_ms_is_tolerated() -> None:
    rig = booted()
    rig.run_until(ms(500))
    rig.stall(ms(990))
    rig.run_until(ms(3000))
    assert rig.core.state is S.SAFETY_NORMAL
    assert rig.core.counters.watchdog_expiries == 0


@pytest.mark.req("SAFE-WATCHDOG")
def test_watchdog_is_not_armed_before_the_first_feed() -> None:
    rig = Rig(boot=False)
    rig.core.boot(False)  # no control loop: nobody feeds
    rig.run_until(ms(5000))
    assert not rig.core.watchdog.armed
    assert rig.core.counters.watchdog_expiries == 0
    rig.core.safety_feed_watchdog()
    rig.run_until(ms(6000) - 1)
    assert rig.core.counters.watchdog_expiries == 0
    rig.run_until(ms(6000))
    assert rig.core.counters.watchdog_expiries == 1
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.WATCHDOG


@pytest.mark.req("SAFE-WATCHDOG")
def test_watchdog_estop_recovers_once_the_loop_runs_again() -> None:
    rig = booted()
    rig.stall(ms(1200))
    rig.run_until(rig.now_us + ms(1000))
    assert rig.core.reason is R.WATCHDOG
    assert rig.core.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE
    rig.run_ms(300)  # loop resumes and feeds
    recover(rig)
    assert rig.core.state is S.SAFETY_NORMAL


# SAFE-RELAY ---------------------------------------------------------------------------------
@pytest.mark.req("SAFE-RELAY")
@pytest.mark.parametrize(("channel", "mode"), [(0, "stuck_open"), (1, "stuck_open"),
                                               (0, "stuck_closed"), (1, "stuck_closed")])
def test_boot_self_test_catches_each_channel_and_mode(channel: int, mode: str) -> None:
    rig = Rig(boot=False)
    rig.plant.relay_fault[channel] = mode
    rig.boot()
    rig.run_ms(200)
    assert rig.core.state is S.SAFETY_ESTOPPED
    assert rig.core.reason is R.RELAY_SELF_TEST_FAILED
    assert f"K{channel + 1} expected" in rig.core.transitions[-1].detail
    assert rig.store.settings.relay_fault_count == 1
    assert rig.outputs.coils == (False, False)


@pytest.mark.req("SAFE-RELAY")
def test_mismatch_in_normal_stops_motors_and_counts_one_fault_per_event() -> None:
    rig = booted()
    rig.run_until(ms(205))
    drive(rig)
    rig.plant.relay_fault[0] = "stuck_open"  # K1 drops out while energised
    rig.run_until(ms(210))
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.RELAY_MISMATCH
    assert not rig.outputs.moving
    rig.run_ms(500)
    assert rig.core.relay_fault_count == 1
    assert rig.store.settings.relay_fault_count == 1
    assert not rig.store.settings.relay_fault_latched


@pytest.mark.req("SAFE-RELAY")
def test_welded_channel_seen_while_released_counts_once_however_long_it_lasts() -> None:
    rig = booted()
    rig.core.soft_stop()
    rig.run_ms(100)
    rig.plant.relay_fault[1] = "stuck_closed"
    rig.run_ms(2000)
    assert rig.core.relay_fault_count == 1
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.RELAY_MISMATCH
    assert rig.core.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE


@pytest.mark.req("SAFE-RELAY")
def test_readings_inside_the_settle_window_are_not_judged() -> None:
    rig = Rig(boot=False)
    rig.plant.relay_operate_us = ms(15)  # slow, but inside the 20 ms settle window
    rig.boot()
    rig.run_ms(300)
    assert rig.core.state is S.SAFETY_NORMAL
    assert rig.core.relay_fault_count == 0


@pytest.mark.req("SAFE-RELAY")
def test_third_fault_latches_relay_fault_permanently_and_survives_reboot() -> None:
    rig = booted()
    for n in (1, 2):
        rig.plant.relay_fault[0] = "stuck_open"
        rig.run_ms(20)
        assert rig.core.relay_fault_count == n and rig.core.state is S.SAFETY_ESTOPPED
        rig.run_ms(30)
        recover(rig)
        rig.run_ms(10)
        rig.plant.relay_fault[0] = None
        rig.run_ms(40)
        assert rig.core.state is S.SAFETY_NORMAL
    rig.plant.relay_fault[0] = "stuck_open"
    rig.run_ms(20)
    assert rig.core.state is S.SAFETY_RELAY_FAULT and rig.core.reason is R.RELAY_FAULT_ESCALATED
    assert rig.store.settings.relay_fault_count == 3 and rig.store.settings.relay_fault_latched
    # nothing but service leaves it
    rig.plant.relay_fault[0] = None
    rig.run_ms(100)
    core = rig.core
    assert core.safety_reset() is RequestResult.REFUSED_RELAY_FAULT
    assert core.safety_confirm_reset() is RequestResult.REFUSED_RELAY_FAULT
    rig.press()
    rig.run_ms(100)
    rig.release()
    rig.run_ms(100)
    core.soft_stop()
    assert core.state is S.SAFETY_RELAY_FAULT
    rebooted = Rig(store=rig.store)
    rebooted.run_ms(500)
    assert rebooted.core.state is S.SAFETY_RELAY_FAULT
    assert rebooted.core.reason is R.RELAY_FAULT_RESTORED
    assert rebooted.outputs.coils == (False, False)


@pytest.mark.req("SAFE-RELAY")
def test_fault_count_survives_reboot_before_the_latch() -> None:
    store = MemorySettingsStore(PersistedSettings(relay_fault_count=2))
    rig = Rig(store=store)
    rig.run_until(BOOTED_US)
    assert rig.core.state is S.SAFETY_NORMAL
    rig.plant.relay_fault[1] = "stuck_open"
    rig.run_ms(10)
    assert rig.core.state is S.SAFETY_RELAY_FAULT


@pytest.mark.req("SAFE-RELAY")
def test_service_clears_the_latch_then_self_test_and_two_step_recovery() -> None:
    store = MemorySettingsStore(PersistedSettings(relay_fault_count=3, relay_fault_latched=True))
    rig = Rig(store=store)
    rig.run_ms(100)
    assert rig.core.service_clear_relay_fault() is RequestResult.ACCEPTED
    assert rig.core.state is S.SAFETY_ESTOPPED and rig.core.reason is R.SERVICE_CLEARED
    assert store.settings.relay_fault_count == 0 and not store.settings.relay_fault_latched
    rig.run_ms(30)
    assert rig.core.safety_reset() is RequestResult.ACCEPTED
    assert rig.core.state is S.SAFETY_SELF_TEST
    rig.run_ms(200)
    assert rig.core.state is S.SAFETY_RECOVERY_PENDING
    assert rig.core.safety_confirm_reset() is RequestResult.ACCEPTED


# SAFE-NFAULT --------------------------------------------------------------------------------
@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize("cycles", [1, 2])
def test_nfault_for_one_or_two_cycles_is_ignored(cycles: int) -> None:
    rig = booted()
    rig.run_until(ms(205))
    drive(rig)
    rig.plant.nfault[1] = True
    rig.run_until(ms(205 + 10 * cycles))
    rig.plant.nfault[1] = False
    rig.run_ms(100)
    assert rig.core.state is S.SAFETY_NORMAL and rig.outputs.moving
    assert rig.core.counters.nfault_glitches_ignored == 1


@pytest.mark.req("SAFE-NFAULT")
def test_nfault_on_three_consecutive_cycles_stops_on_the_third() -> None:
    rig = booted()
    rig.run_until(ms(205))
    drive(rig)
    rig.plant.nfault[0] = True  # seen by the ticks at 210, 220, 230
    rig.run_until(ms(229.999))
    assert rig.core.state is S.SAFETY_NORMAL
    rig.run_until(ms(230))
    assert rig.core.state is S.SAFETY_DRIVER_FAULT and rig.core.reason is R.NFAULT
    assert not rig.outputs.moving
    assert rig.core.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE
    rig.plant.nfault[0] = False
    rig.run_ms(30)
    recover(rig)


@pytest.mark.req("SAFE-NFAULT")
def test_alternating_lines_do_not_add_up() -> None:
    rig = booted()
    for line in (0, 1, 0, 1):
        rig.plant.nfault = [line == 0, line == 1]
        rig.run_ms(10)
    rig.plant.nfault = [False, False]
    rig.run_ms(50)
    assert rig.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-NFAULT")
def test_unreadable_mcp23017_counts_as_a_fault_reading() -> None:
    rig = booted()
    rig.run_until(ms(205))
    rig.plant.mcp_fails = True
    rig.run_until(ms(220))
    assert rig.core.state is S.SAFETY_NORMAL
    rig.run_until(ms(230))
    assert rig.core.state is S.SAFETY_DRIVER_FAULT
    assert "MCP23017 unreadable" in rig.core.transitions[-1].detail
    assert rig.core.relay_fault_count == 0  # a bus failure never counts toward the latch


# SAFE-THERMAL -------------------------------------------------------------------------------
def test_thermal_model_matches_the_first_order_solution() -> None:
    model = ThermalModel(ambient_c=25.0, gain_c_per_a2=5.6, tau_s=10.0)
    for _ in range(1000):  # 10 s in 10 ms steps at 3 A
        model.update(3.0, 10_000)
    steady = 25.0 + 5.6 * 9
    expected = steady + (25.0 - steady) * math.exp(-1.0)
    assert model.temperature_c == pytest.approx(expected, rel=1e-9)


def _time_to_reach(target_c: float, current_a: float) -> float:
    """Seconds from 25 C to ``target_c`` under the documented model (G 5.6 C/A^2, tau 8 s)."""
    ambient, gain, tau = 25.0, 5.6, 8.0
    steady = ambient + gain * current_a**2
    return -tau * math.log((steady - target_c) / (steady - ambient))


def _tick_until(rig: Rig, condition: object, limit_s: float = 120.0) -> float:
    """Step one control period at a time until ``condition()``; the temperature then."""
    assert callable(condition)
    for _ in range(int(limit_s * 100)):
        rig.run_ms(10)
        if condition():
            return rig.core.power.temperature_c
    raise AssertionError("condition never became true")


STEP_C = 0.15  # the estimate moves less than this per 10 ms cycle at these currents


@pytest.mark.req("SAFE-THERMAL")
def test_warning_at_70_c_halves_the_limit_and_clears_below_60_c() -> None:
    rig = booted()
    cfg = rig.config
    t0_us = rig.now_us
    rig.plant.current_a = 3.2  # steady state 82.3 C: above warning, below critical
    t_warn = _time_to_reach(70.0, 3.2)
    rig.run_ms(t_warn * 1000 - 200)
    assert not rig.core.power.warning
    temp = _tick_until(rig, lambda: rig.core.power.warning)
    assert 70.0 <= temp < 70.0 + STEP_C
    # the discrete model follows the analytic solution (stepped in 10 ms off the tick grid)
    assert rig.now_us - t0_us == pytest.approx(t_warn * 1e6, abs=2 * cfg.control_period_us)
    assert rig.core.effective_speed_limit_mps == pytest.approx(0.5)
    rig.core.cmd_vel_callback("t", 1.0, 0.0, 0.0)
    assert rig.core.applied_twist.vx_mps == pytest.approx(0.5)
    rig.run_ms(60_000)
    assert rig.core.state is S.SAFETY_NORMAL  # never reaches critical
    rig.plant.current_a = 0.0
    temp = _tick_until(rig, lambda: not rig.core.power.warning)
    assert 60.0 - STEP_C < temp < 60.0  # hysteresis: held from 70 C down to 60 C
    assert rig.core.effective_speed_limit_mps == 1.0


@pytest.mark.req("SAFE-THERMAL")
def test_critical_at_85_c_shuts_down_and_reset_waits_for_75_c() -> None:
    rig = booted()
    rig.plant.current_a = 3.6  # steady state 97.6 C
    temp = _tick_until(rig, lambda: rig.core.state is S.SAFETY_THERMAL_SHUTDOWN)
    assert 85.0 <= temp < 85.0 + STEP_C
    assert rig.core.reason is R.THERMAL_CRITICAL
    assert rig.core.counters.thermal_shutdowns == 1
    rig.plant.current_a = 0.0  # relay off: motors draw nothing
    rig.run_ms(1000)
    assert rig.core.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE
    temp = _tick_until(rig, lambda: rig.core.safety_reset() is RequestResult.ACCEPTED)
    assert 75.0 - STEP_C < temp < 75.0
    rig.run_ms(200)
    assert rig.core.safety_confirm_reset() is RequestResult.ACCEPTED
    assert rig.core.state is S.SAFETY_NORMAL


@pytest.mark.req("SAFE-THERMAL")
def test_instantaneous_over_current_is_a_driver_fault() -> None:
    rig = booted()
    rig.run_until(ms(205))
    rig.plant.current_a = 5.0  # at the limit: fine
    rig.run_until(ms(210))
    assert rig.core.state is S.SAFETY_NORMAL
    rig.plant.current_a = 5.5
    rig.run_until(ms(220))
    assert rig.core.state is S.SAFETY_DRIVER_FAULT and rig.core.reason is R.OVERCURRENT
    rig.plant.current_a = 0.0
    rig.run_ms(30)
    recover(rig)


@pytest.mark.req("SAFE-THERMAL")
def test_brown_out_stops_and_needs_the_clear_voltage_to_recover() -> None:
    rig = booted()
    rig.run_until(ms(205))
    rig.plant.bus_voltage_v = 5.9
    rig.run_until(ms(210))
    assert rig.core.state is S.SAFETY_DRIVER_FAULT and rig.core.reason is R.BROWNOUT
    rig.plant.bus_voltage_v = 6.2  # above the trip, below the clear level
    rig.run_ms(50)
    assert rig.core.safety_reset() is RequestResult.REFUSED_CAUSE_ACTIVE
    rig.plant.bus_voltage_v = 7.2
    rig.run_ms(20)
    recover(rig)


@pytest.mark.req("SAFE-THERMAL")
def test_lost_power_monitor_stops_after_three_cycles() -> None:
    rig = booted()
    rig.run_until(ms(205))
    rig.plant.ina_fails = True
    rig.run_until(ms(220))
    assert rig.core.state is S.SAFETY_NORMAL
    rig.run_until(ms(230))
    assert rig.core.state is S.SAFETY_DRIVER_FAULT and rig.core.reason is R.POWER_MONITOR_FAILED
