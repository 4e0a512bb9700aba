"""Hypothesis state machine over the pure SafetyCore: any commands, faults, button events and
time steps keep the safety invariants (checked at every motor write, not only between steps)."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from safety_fakes import Rig

from firmware_ref.motion.drive import WheelDuties
from firmware_ref.safety import (
    SafetyReason,
    SafetyState,
    SpeedLimitError,
    Transition,
    max_rim_speed_mps,
)
from firmware_ref.settings import HARD_SPEED_CAP_MPS

S = SafetyState
any_float = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, 0.3, -0.7, 1.19, 1e6, -1e300, math.nan, math.inf]
)


class SafetyMachine(RuleBasedStateMachine):
    rig: Rig

    @initialize(
        relay_faults=st.sampled_from([0, 0, 0, 1, 2, 3]),
        button=st.sampled_from([False, False, False, True]),
        limit=st.sampled_from([1.0, 0.4]),
    )
    def boot(self, relay_faults: int, button: bool, limit: float) -> None:
        from firmware_ref.settings import PersistedSettings

        settings_ = PersistedSettings(
            speed_limit_mps=limit,
            relay_fault_count=relay_faults,
            relay_fault_latched=relay_faults >= 3,
        )
        self.rig = Rig(settings=settings_, button_pressed=button, boot=False)
        self.services = 0
        self.writes_checked = 0
        rig = self.rig
        core = rig.core
        original = rig.outputs.set_wheel_duties

        def checked(duties: WheelDuties) -> None:
            # the strongest form of the invariant: no motor write outside NORMAL, ever
            assert core.state is S.SAFETY_NORMAL, f"motor write in {core.state}"
            assert all(math.isfinite(d) and abs(d) <= 1.0 for d in duties)
            rim = [abs(d) * rig.config.motor_max_rim_speed_mps for d in duties]
            assert max(rim) <= core.effective_speed_limit_mps * (1 + 1e-9)
            self.writes_checked += 1
            original(duties)

        rig.outputs.set_wheel_duties = checked  # type: ignore[method-assign]

        def transition_checked(t: Transition) -> None:
            if t.from_state is S.SAFETY_RELAY_FAULT:
                assert t.reason is SafetyReason.SERVICE_CLEARED, t.describe()

        core.add_listener(transition_checked)
        rig.boot()
        self.prev_state = core.state

    # commands and requests ------------------------------------------------------------------
    @rule(vx=any_float, vy=any_float, wz=any_float)
    def cmd_vel(self, vx: float, vy: float, wz: float) -> None:
        self.rig.core.cmd_vel_callback("fuzz", vx, vy, wz)

    @rule(value=any_float)
    def set_limit(self, value: float) -> None:
        before = self.rig.core.safety_get_speed_limit()
        try:
            self.rig.core.safety_set_speed_limit(value)
        except SpeedLimitError:
            assert self.rig.core.safety_get_speed_limit() == before

    @rule()
    def reset(self) -> None:
        self.rig.core.safety_reset("fuzz")

    @rule()
    def confirm(self) -> None:
        self.rig.core.safety_confirm_reset("fuzz")

    @rule()
    def soft_stop(self) -> None:
        self.rig.core.soft_stop("fuzz")

    @rule()
    def service(self) -> None:
        self.services += 1
        self.rig.core.service_clear_relay_fault("fuzz")

    # the physical world ---------------------------------------------------------------------
    @rule(bounces=st.integers(0, 3))
    def press(self, bounces: int) -> None:
        self.rig.press(bounces=bounces)

    @rule(bounces=st.integers(0, 3))
    def release(self, bounces: int) -> None:
        self.rig.release(bounces=bounces)

    @rule(channel=st.integers(0, 1), mode=st.sampled_from([None, "stuck_open", "stuck_closed"]))
    def relay(self, channel: int, mode: str | None) -> None:
        self.rig.plant.relay_fault[channel] = mode

    @rule(line=st.integers(0, 1), active=st.booleans())
    def nfault(self, line: int, active: bool) -> None:
        self.rig.plant.nfault[line] = active

    @rule(fails=st.booleans())
    def mcp(self, fails: bool) -> None:
        self.rig.plant.mcp_fails = fails

    @rule(fails=st.booleans())
    def ina(self, fails: bool) -> None:
        self.rig.plant.ina_fails = fails

    @rule(
        current=st.sampled_from([0.0, 0.8, 2.5, 3.3, 4.99]) | st.floats(0.0, 6.0),
        volts=st.sampled_from([7.4, 7.4, 6.3]) | st.floats(5.0, 8.4),
    )
    def power(self, current: float, volts: float) -> None:
        self.rig.plant.current_a = current
        self.rig.plant.bus_voltage_v = volts

    @rule(stall_ms=st.integers(100, 2500))
    def stall(self, stall_ms: int) -> None:
        self.rig.stall(stall_ms * 1000)

    @rule()
    def heal(self) -> None:
        """The world becomes healthy again (faults cleared, button released)."""
        plant = self.rig.plant
        plant.relay_fault = [None, None]
        plant.nfault = [False, False]
        plant.mcp_fails = plant.ina_fails = False
        plant.current_a, plant.bus_voltage_v = 0.8, 7.4
        if plant.button_pressed:
            self.rig.release()

    @rule(confirm_after_ms=st.sampled_from([0, 100, 9_000, 10_500]))
    def operator_recovers(self, confirm_after_ms: int) -> None:
        """What an operator does: wait, reset, then confirm (maybe too late)."""
        self.rig.run_ms(100)
        self.rig.core.safety_reset("operator")
        self.rig.run_ms(200)
        self.rig.run_ms(confirm_after_ms)
        self.rig.core.safety_confirm_reset("operator")

    @rule(vx=st.floats(-2, 2), wz=st.floats(-5, 5))
    def heal_recover_and_drive(self, vx: float, wz: float) -> None:
        self.heal()
        self.operator_recovers(0)
        self.rig.run_ms(20)
        self.rig.core.cmd_vel_callback("operator", vx, 0.0, wz)

    @rule(
        step_us=st.integers(1, 30_000)
        | st.integers(1, 3_000_000)
        | st.sampled_from([10_000, 50_000, 500_000])
    )
    def wait(self, step_us: int) -> None:
        self.rig.run_for(step_us)

    @precondition(lambda self: self.rig.core.state is S.SAFETY_RECOVERY_PENDING)
    @rule()
    def wait_past_recovery(self) -> None:
        self.rig.run_for(self.rig.config.recovery_timeout_us)
        assert self.rig.core.state is not S.SAFETY_RECOVERY_PENDING

    # invariants -----------------------------------------------------------------------------
    @invariant()
    def motors_zero_unless_normal(self) -> None:
        core = self.rig.core
        if core.state is not S.SAFETY_NORMAL:
            assert not self.rig.outputs.moving
            assert core.applied_twist == (0.0, 0.0, 0.0)
        if core.state not in (S.SAFETY_NORMAL, S.SAFETY_SELF_TEST):
            assert self.rig.outputs.coils == (False, False)

    @invariant()
    def speed_within_limit(self) -> None:
        core = self.rig.core
        assert 0 < core.safety_get_speed_limit() <= HARD_SPEED_CAP_MPS
        assert max_rim_speed_mps(core.applied_twist) <= core.effective_speed_limit_mps

    @invariant()
    def relay_fault_left_only_by_service(self) -> None:
        core = self.rig.core
        if self.prev_state is S.SAFETY_RELAY_FAULT and core.state is not S.SAFETY_RELAY_FAULT:
            assert self.services > self._services_at_latch
        if core.state is S.SAFETY_RELAY_FAULT and self.prev_state is not S.SAFETY_RELAY_FAULT:
            self._services_at_latch = self.services
        if core.state is S.SAFETY_RELAY_FAULT:
            assert core.relay_fault_latched and self.rig.store.settings.relay_fault_latched
        self.prev_state = core.state

    _services_at_latch = 0


SafetyMachine.TestCase.settings = settings(
    max_examples=150,
    stateful_step_count=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TestSafetyStateMachine = SafetyMachine.TestCase
# 4-10 s on a busy 2-core box
TestSafetyStateMachine = pytest.mark.slow(TestSafetyStateMachine)
for _req in ("SAFE-CLAMP", "SAFE-ESTOP", "SAFE-RECOVERY", "SAFE-RELAY"):
    TestSafetyStateMachine = pytest.mark.req(_req)(TestSafetyStateMachine)
