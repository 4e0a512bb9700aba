"""Hypothesis state machine over the full Firmware on the SimBoard (a smaller budget than the
pure-core machine): ground-truth motor outputs stay zero outside SAFETY_NORMAL, whatever happens."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from firmware_ref.motion.drive import WheelDuties
from firmware_ref.safety import SafetyReason, SafetyState, SpeedLimitError, Transition
from firmware_ref.settings import HARD_SPEED_CAP_MPS
from rig.sim.relay import RelayFailure
from rig.sim.runner import SimRunner

S = SafetyState
velocity = st.sampled_from([0.0, 0.3, -0.5, 1.0, 2.5, 1e300, math.nan, math.inf, -math.inf]) | (
    st.floats(-3, 3)
)


class FirmwareMachine(RuleBasedStateMachine):
    runner: SimRunner

    @initialize(seed=st.integers(0, 3))
    def boot(self, seed: int) -> None:
        self.runner = SimRunner(seed=seed)
        fw = self.runner.firmware
        self.writes = 0
        original = fw.outputs.set_wheel_duties

        def checked(duties: WheelDuties) -> None:
            assert fw.core.state is S.SAFETY_NORMAL, f"motor write in {fw.core.state}"
            peak = max(abs(d) for d in duties) * fw.config.motor_max_rim_speed_mps
            assert peak <= fw.core.effective_speed_limit_mps * (1 + 1e-9)
            self.writes += 1
            original(duties)

        fw.outputs.set_wheel_duties = checked  # type: ignore[method-assign]

        def transition(t: Transition) -> None:
            if t.from_state is S.SAFETY_RELAY_FAULT:
                assert t.reason is SafetyReason.SERVICE_CLEARED, t.describe()

        fw.add_transition_listener(transition)
        self.runner.boot()

    @rule(vx=velocity, vy=velocity, wz=velocity)
    def cmd_vel(self, vx: float, vy: float, wz: float) -> None:
        self.runner.firmware.cmd_vel_callback("fuzz", vx, vy, wz)

    @rule(value=st.sampled_from([0.2, 1.2, 1.3, -1.0, math.nan]))
    def set_limit(self, value: float) -> None:
        before = self.runner.firmware.safety_get_speed_limit()
        try:
            self.runner.firmware.safety_set_speed_limit(value)
        except SpeedLimitError:
            assert self.runner.firmware.safety_get_speed_limit() == before

    @rule()
    def press(self) -> None:
        self.runner.board.press_button()

    @rule()
    def release(self) -> None:
        self.runner.board.release_button()

    @rule(channel=st.integers(0, 1), failure=st.sampled_from(list(RelayFailure)))
    def relay(self, channel: int, failure: RelayFailure) -> None:
        self.runner.board.relay_fail(channel, failure)

    @rule(driver=st.integers(0, 1), cycles=st.integers(1, 5))
    def nfault(self, driver: int, cycles: int) -> None:
        self.runner.board.nfault_inject_cycles(driver, cycles, 10_000)

    @rule(amps=st.sampled_from([0.0, 2.0, 3.5, 5.5]))
    def current(self, amps: float) -> None:
        self.runner.board.inject_current(amps)

    @rule(volts=st.sampled_from([3.5, 5.5, 6.2]), duration_ms=st.integers(5, 300))
    def brownout(self, volts: float, duration_ms: int) -> None:
        self.runner.board.brownout(volts, duration_ms * 1000)

    @rule(stall_ms=st.sampled_from([300, 990, 1000, 1500]))
    def stall(self, stall_ms: int) -> None:
        self.runner.stall_control_loop(stall_ms)

    @rule(wait_ms=st.sampled_from([3, 10, 49, 50, 60, 200, 500, 1100]))
    def wait(self, wait_ms: int) -> None:
        self.runner.run_for_ms(wait_ms)

    @rule()
    def heal_and_recover(self) -> None:
        board = self.runner.board
        for channel in (0, 1):
            board.relay_clear(channel)
        board.nfault_clear(0)
        board.nfault_clear(1)
        board.clear_injected_current()
        board.clear_brownout()
        if board.button_pressed:
            board.release_button()
        self.runner.run_for_ms(150)
        fw = self.runner.firmware
        fw.safety_reset("operator")
        self.runner.run_for_ms(200)
        fw.safety_confirm_reset("operator")

    @rule(
        fault=st.sampled_from(
            [
                "stuck_open",
                "stuck_closed",
                "welded",
                "nfault",
                "overcurrent",
                "brownout",
                "deep_brownout",
                "stall",
                "press",
                "nack",
            ]
        ),
        channel=st.integers(0, 1),
        wait_ms=st.sampled_from([5, 20, 40, 120, 1200]),
        vx=velocity,
    )
    def drive_then_fault(self, fault: str, channel: int, wait_ms: int, vx: float) -> None:
        """Get back to driving, then break one thing: every fault is met from NORMAL."""
        self.heal_and_recover()
        runner = self.runner
        board = runner.board
        runner.firmware.cmd_vel_callback("fuzz", vx, 0.0, 0.0)
        runner.run_for_ms(15)
        if fault in ("stuck_open", "stuck_closed", "welded"):
            board.relay_fail(channel, RelayFailure(fault))
            if fault != "stuck_open":
                runner.firmware.soft_stop("fuzz")  # these show once released
        elif fault == "nfault":
            if wait_ms >= 40:
                board.nfault_inject(channel, None)  # until healed: stops on the 3rd cycle
            else:
                board.nfault_inject_cycles(channel, 2, 10_000)  # a glitch: ignored
        elif fault == "overcurrent":
            board.inject_current(5.5)
        elif fault == "brownout":
            board.brownout(5.5, wait_ms * 1000)
        elif fault == "deep_brownout":
            board.brownout(3.0, wait_ms * 1000)
        elif fault == "stall":
            runner.stall_control_loop(900 + wait_ms % 200)
        elif fault == "press":
            board.press_button()
        else:
            board.i2c_nack(0x20 if channel == 0 else 0x40, transactions=wait_ms % 7)
        runner.run_for_ms(wait_ms)
        board.i2c_clear_nack()

    @rule()
    def service(self) -> None:
        self.runner.firmware.service_clear_relay_fault()

    @rule()
    def soft_stop(self) -> None:
        self.runner.firmware.soft_stop("fuzz")

    @invariant()
    def motors_dead_unless_normal(self) -> None:
        fw = self.runner.firmware
        if fw.core.state is not S.SAFETY_NORMAL:
            assert all(d == 0.0 for d in self.runner.board.motor_drive_duties())
            assert all(fw.motors.commanded_duty(i) == 0.0 for i in range(4))
        assert 0 < fw.safety_get_speed_limit() <= HARD_SPEED_CAP_MPS

    @invariant()
    def relay_fault_is_persisted(self) -> None:
        fw = self.runner.firmware
        if fw.core.state is S.SAFETY_RELAY_FAULT:
            assert self.runner.store.load().relay_fault_latched


FirmwareMachine.TestCase.settings = settings(
    max_examples=30,
    stateful_step_count=20,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TestFirmwareStateMachine = FirmwareMachine.TestCase
# 4-10 s on a busy 2-core box
TestFirmwareStateMachine = pytest.mark.slow(TestFirmwareStateMachine)
for _req in ("SAFE-ESTOP", "SAFE-RELAY", "SAFE-NFAULT", "SAFE-WATCHDOG"):
    TestFirmwareStateMachine = pytest.mark.req(_req)(TestFirmwareStateMachine)
