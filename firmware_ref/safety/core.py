"""The safety subsystem's state machine: every SAFE-* rule decided in one place, sans-I/O.

Takes per-cycle readings, button edges, commands and requests; drives a small output sink
(motors, relay coils) and the scheduler's one-shots. It knows nothing of I2C registers,
drivers, or the channel a command came in on (only its ``source`` tag, for the log).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.motion.drive import ZERO_DUTIES, WheelDuties, motor_mecanum_drive
from firmware_ref.motion.mecanum import DEFAULT_GEOMETRY, MecanumGeometry, Twist2D
from firmware_ref.safety.clamp import (
    SpeedLimitError,
    max_rim_speed_mps,
    restore_speed_limit,
    safety_clamp_speed,
    validate_speed_limit,
)
from firmware_ref.safety.estop import EstopDebouncer
from firmware_ref.safety.nfault import NFaultMonitor
from firmware_ref.safety.relay_monitor import Pair, RelayMismatch, RelayMonitor, SelfTestOutcome
from firmware_ref.safety.state import (
    CmdVelResult,
    RequestResult,
    SafetyReason,
    SafetyState,
    Transition,
)
from firmware_ref.safety.thermal import PowerEvent, PowerMonitor, PowerReading
from firmware_ref.safety.watchdog import Watchdog
from firmware_ref.scheduler import Scheduler, Timer
from firmware_ref.settings import SettingsStore

S = SafetyState
R = SafetyReason

# the stopped states safety_reset() may lead out of (RELAY_FAULT needs service first)
_STOPPED_STATES = frozenset({S.SAFETY_ESTOPPED, S.SAFETY_DRIVER_FAULT, S.SAFETY_THERMAL_SHUTDOWN})


class MotorOutputs(Protocol):
    """Where the core's decisions land: the DRV8833 pair and the relay coils."""

    def motor_stop_all(self) -> None: ...

    def set_wheel_duties(self, duties: WheelDuties) -> None: ...

    def set_relay_coils(self, k1: bool, k2: bool) -> None: ...


@dataclass(frozen=True)
class CycleReadings:
    """One control cycle's sensor view; ``None`` marks a failed I2C read."""

    nfault: Pair | None  # (driver 0, driver 1) fault active
    relay_mirrors: Pair | None  # (K1, K2) mirror says contact closed
    power: PowerReading | None


@dataclass(frozen=True)
class Command:
    source: str
    twist: Twist2D  # as received (finite); clamped afresh every cycle
    t_us: int


@dataclass
class SafetyCounters:
    ticks: int = 0
    cmd_accepted: int = 0
    cmd_clamped: int = 0
    cmd_refused: int = 0
    cmd_invalid: int = 0
    cmd_vel_timeouts: int = 0
    watchdog_expiries: int = 0
    relay_mismatches: int = 0
    nfault_events: int = 0
    nfault_glitches_ignored: int = 0
    overcurrent_events: int = 0
    brownout_events: int = 0
    thermal_shutdowns: int = 0
    power_monitor_failures: int = 0
    transitions: int = 0
    persist_failures: int = 0


@dataclass(frozen=True)
class SafetyStatus:
    """A ground-truth-friendly snapshot for telemetry, the console and the suites."""

    t_us: int
    state: SafetyState
    reason: SafetyReason
    last_transition_us: int
    last_transition: Transition | None
    estop_active: bool  # /emergency_stop_state: motors inhibited
    button_pressed: bool
    recovery_deadline_us: int | None
    speed_limit_mps: float
    effective_speed_limit_mps: float
    last_command: Command | None
    last_command_age_us: int | None
    cmd_vel_timed_out: bool
    applied_twist: Twist2D
    wheel_duties: WheelDuties
    motors_stopped: bool
    relay_commanded: Pair
    relay_mirrors: Pair | None
    relay_fault_count: int
    relay_fault_latched: bool
    self_test_passed: bool
    nfault: Pair | None
    temperature_c: float
    thermal_warning: bool
    power: PowerReading | None
    watchdog_armed: bool
    watchdog_deadline_us: int | None
    counters: SafetyCounters
    speed_limit_restore_rejected: bool
    last_request: str = ""


@dataclass
class _Boot:
    self_test_then: SafetyState = S.SAFETY_NORMAL
    done: bool = False


class SafetyCore:
    """SAFE-CLAMP, -ESTOP, -RECOVERY, -CMDVEL-TIMEOUT, -WATCHDOG, -RELAY, -NFAULT, -THERMAL.

    Seed names kept: ``safety_clamp_speed``, ``safety_feed_watchdog``, ``safety_reset``,
    ``safety_confirm_reset``, ``safety_get_speed_limit``/``safety_set_speed_limit``,
    ``cmd_vel_callback``; the output sink's ``motor_stop_all``.
    """

    def __init__(
        self,
        scheduler: Scheduler,
        outputs: MotorOutputs,
        settings_store: SettingsStore,
        config: FirmwareConfig = DEFAULT_CONFIG,
        geometry: MecanumGeometry = DEFAULT_GEOMETRY,
    ) -> None:
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.outputs = outputs
        self.store = settings_store
        self.config = config
        self.geometry = geometry
        self.counters = SafetyCounters()
        self.transitions: deque[Transition] = deque(maxlen=64)
        self._listeners: list[Callable[[Transition], None]] = []

        self.state = S.SAFETY_ESTOPPED  # safe until boot() has looked at the world
        self.reason = R.BOOT
        self.last_transition_us = self.clock.now_us()
        self._boot = _Boot()
        self.self_test_passed = False

        self.speed_limit_mps = 1.0
        self.speed_limit_restore_rejected = False
        self.relay_fault_count = 0
        self.relay_fault_latched = False

        self.debouncer = EstopDebouncer(scheduler, config.estop_debounce_us, self._button_debounced)
        self.watchdog = Watchdog(scheduler, config.watchdog_timeout_us, self._watchdog_expired)
        self.relay = RelayMonitor(config.relay_settle_us)
        self.nfault = NFaultMonitor(config.nfault_debounce_cycles)
        self.power = PowerMonitor(config)

        self._recovery_timer: Timer | None = None
        self.recovery_deadline_us: int | None = None
        self.command: Command | None = None
        self.cmd_vel_timed_out = False
        self.applied_twist = Twist2D(0.0, 0.0, 0.0)
        self.wheel_duties = ZERO_DUTIES
        self.motors_stopped = True
        self.last_request = ""

    # lifecycle ----------------------------------------------------------------------------
    def add_listener(self, listener: Callable[[Transition], None]) -> None:
        """Called after every state change (micro-ROS publishes /emergency_stop_state here)."""
        self._listeners.append(listener)

    def boot(self, button_pressed: bool) -> None:
        """Restore persisted safety data, then self-test the relay (or stay stopped)."""
        if self._boot.done:
            raise RuntimeError("SafetyCore.boot() called twice; build a new core per power cycle")
        self._boot.done = True
        settings = self.store.load()
        self.speed_limit_mps, self.speed_limit_restore_rejected = restore_speed_limit(
            settings.speed_limit_mps
        )
        self.relay_fault_count = max(0, settings.relay_fault_count)
        self.relay_fault_latched = (
            settings.relay_fault_latched or self.relay_fault_count >= self.config.relay_fault_limit
        )
        self.debouncer.reset_level(button_pressed)
        self.relay.button_pressed = button_pressed
        self._outputs_off()
        if self.relay_fault_latched:
            self._enter(
                S.SAFETY_RELAY_FAULT,
                R.RELAY_FAULT_RESTORED,
                detail=f"{self.relay_fault_count} relay faults recorded",
            )
        elif button_pressed:
            self._enter(S.SAFETY_ESTOPPED, R.BUTTON_PRESSED, detail="pressed at boot")
        else:
            self._start_self_test(S.SAFETY_NORMAL, R.BOOT, "firmware")

    def power_off(self) -> None:
        """Cancel every one-shot (debounce, recovery window, watchdog): a dead core must not
        act on the pins of the board the next power cycle boots on."""
        self.debouncer.cancel()
        self.watchdog.disarm()
        self._cancel_recovery_timer()

    # inputs -------------------------------------------------------------------------------
    def button_edge(self, pressed: bool) -> None:
        """The E-stop GPIO ISR (every edge, bounces included)."""
        self.debouncer.on_edge(pressed)
        self.relay.button_edge(pressed, self.clock.now_us())

    def cmd_vel_callback(self, source: str, vx: float, vy: float, wz: float) -> CmdVelResult:
        """Record a /cmd_vel-style command from any channel and apply it if motors may run."""
        now = self.clock.now_us()
        if self.state is not S.SAFETY_NORMAL:
            self.counters.cmd_refused += 1
            return CmdVelResult.NOT_NORMAL
        try:
            values = (float(vx), float(vy), float(wz))
        except (TypeError, ValueError):
            values = (math.nan, math.nan, math.nan)
        if not all(math.isfinite(v) for v in values):
            # a stop, timed like any command: the robot halts now rather than coasting on
            self.counters.cmd_invalid += 1
            self.command = Command(source, Twist2D(0.0, 0.0, 0.0), now)
            self._drive(now)
            return CmdVelResult.INVALID
        self.command = Command(source, Twist2D(*values), now)
        clamped = self._drive(now)
        if clamped:
            self.counters.cmd_clamped += 1
            return CmdVelResult.CLAMPED
        self.counters.cmd_accepted += 1
        return CmdVelResult.ACCEPTED

    def safety_feed_watchdog(self) -> None:
        self.watchdog.safety_feed_watchdog()

    def control_tick(self, readings: CycleReadings) -> None:
        """One control cycle: feed, monitor, enforce the timeout, drive or stop."""
        now = self.clock.now_us()
        self.counters.ticks += 1
        self.safety_feed_watchdog()

        fired = self.nfault.update(readings.nfault)
        self.counters.nfault_glitches_ignored = self.nfault.glitches_ignored
        if fired is not None:
            self.counters.nfault_events += 1
            why = "MCP23017 unreadable" if readings.nfault is None else f"driver {fired}"
            self._trip(S.SAFETY_DRIVER_FAULT, R.NFAULT, detail=why)

        for event in self.power.update(now, readings.power):
            self._power_event(event)

        if self.state is S.SAFETY_SELF_TEST:
            outcome = self.relay.self_test_tick(now, readings.relay_mirrors)
            self._apply_coils()
            if outcome is SelfTestOutcome.PASSED:
                self._self_test_passed()
            elif outcome is SelfTestOutcome.FAILED:
                self._relay_fault(R.RELAY_SELF_TEST_FAILED, self.relay.self_test_detail)
        else:
            mismatch = self.relay.check(now, readings.relay_mirrors)
            if mismatch is not None:
                self._relay_mismatch(mismatch)

        self._drive(now)

    # requests from channels / the operator -------------------------------------------------
    def safety_get_speed_limit(self) -> float:
        return self.speed_limit_mps

    def safety_set_speed_limit(self, speed_limit_mps: float, source: str = "operator") -> float:
        """Validate, persist, then install; a refused or unpersistable value changes nothing."""
        limit = validate_speed_limit(speed_limit_mps)
        try:
            self.store.save_speed_limit(limit)
        except OSError as exc:
            self.counters.persist_failures += 1
            raise SpeedLimitError(
                f"could not store the speed limit in NVS ({exc.__class__.__name__}); "
                "limit unchanged, retry or check the flash"
            ) from None
        self.speed_limit_mps = limit
        self.last_request = f"speed limit {limit:.3f} m/s set by {source}"
        self._drive(self.clock.now_us())  # a lower limit applies now, not at the next cycle
        return limit

    @property
    def effective_speed_limit_mps(self) -> float:
        """The limit in force: halved (configurable) while the thermal warning is active."""
        if self.power.warning:
            return self.speed_limit_mps * self.config.thermal_warning_speed_factor
        return self.speed_limit_mps

    def soft_stop(self, source: str = "operator") -> RequestResult:
        """A software E-stop (e.g. the /emergency_stop service); recovered like any other."""
        if self.state is S.SAFETY_RELAY_FAULT:
            return self._answer(RequestResult.ACCEPTED, "soft_stop", source)
        self._trip(S.SAFETY_ESTOPPED, R.SOFT_STOP, source=source)
        return self._answer(RequestResult.ACCEPTED, "soft_stop", source)

    def reset_blockers(self) -> list[str]:
        """Everything that currently forbids leaving a stopped state (empty = reset allowed)."""
        out: list[str] = []
        if self.debouncer.pressed or self.debouncer.raw_pressed:
            out.append("E-stop button is pressed")
        if not self.watchdog.fed_since_expiry:
            out.append("control loop has not run since the watchdog expired")
        if not self.nfault.clear:
            out.append(
                "MCP23017 unreadable"
                if self.nfault.latest is None
                else "DRV8833 nFAULT still asserted"
            )
        out.extend(self.power.blockers())
        if not self.relay.agreeing:
            out.append("relay feedback has not confirmed the coils' state since the last change")
        return out

    def safety_reset(self, source: str = "operator") -> RequestResult:
        """Step 1 of recovery: a stopped state -> SAFETY_RECOVERY_PENDING (via the relay
        self-test if it has not passed since boot or service)."""
        if self.state is S.SAFETY_RELAY_FAULT:
            return self._answer(RequestResult.REFUSED_RELAY_FAULT, "safety_reset", source)
        if self.state not in _STOPPED_STATES:
            return self._answer(RequestResult.REFUSED_WRONG_STATE, "safety_reset", source)
        if self.debouncer.pressed or self.debouncer.raw_pressed:
            return self._answer(RequestResult.REFUSED_BUTTON_PRESSED, "safety_reset", source)
        blockers = self.reset_blockers()
        if blockers:
            return self._answer(
                RequestResult.REFUSED_CAUSE_ACTIVE, "safety_reset", source, "; ".join(blockers)
            )
        if not self.self_test_passed:
            self._start_self_test(S.SAFETY_RECOVERY_PENDING, R.RESET_REQUESTED, source)
        else:
            self._enter_recovery_pending(R.RESET_REQUESTED, source)
        return self._answer(RequestResult.ACCEPTED, "safety_reset", source)

    def safety_confirm_reset(self, source: str = "operator") -> RequestResult:
        """Step 2 of recovery: SAFETY_RECOVERY_PENDING -> SAFETY_NORMAL, strictly before the
        deadline."""
        if self.state is S.SAFETY_RELAY_FAULT:
            return self._answer(RequestResult.REFUSED_RELAY_FAULT, "safety_confirm_reset", source)
        if self.state is not S.SAFETY_RECOVERY_PENDING:
            return self._answer(RequestResult.REFUSED_WRONG_STATE, "safety_confirm_reset", source)
        now = self.clock.now_us()
        if self.recovery_deadline_us is not None and now >= self.recovery_deadline_us:
            # a real clock can reach the deadline before the one-shot has run
            self._recovery_timed_out()
            return self._answer(RequestResult.REFUSED_TOO_LATE, "safety_confirm_reset", source)
        blockers = self.reset_blockers()
        if blockers:
            return self._answer(
                RequestResult.REFUSED_CAUSE_ACTIVE,
                "safety_confirm_reset",
                source,
                "; ".join(blockers),
            )
        self._enter(S.SAFETY_NORMAL, R.CONFIRMED, source=source)
        return self._answer(RequestResult.ACCEPTED, "safety_confirm_reset", source)

    def service_clear_relay_fault(self, source: str = "service") -> RequestResult:
        """The technician's service action: clear the persisted relay fault count and latch.

        The robot stays stopped (SAFETY_ESTOPPED) and must pass the relay self-test again
        (run by the next safety_reset) before it can move.
        """
        try:
            self.store.save_relay_faults(0, latched=False)
        except OSError:
            self.counters.persist_failures += 1
            return self._answer(
                RequestResult.REFUSED_CAUSE_ACTIVE,
                "service_clear_relay_fault",
                source,
                "NVS write failed; the latch stays set",
            )
        self.relay_fault_count = 0
        self.relay_fault_latched = False
        self.self_test_passed = False
        if self.state is S.SAFETY_RELAY_FAULT:
            self._enter(S.SAFETY_ESTOPPED, R.SERVICE_CLEARED, source=source)
        return self._answer(RequestResult.ACCEPTED, "service_clear_relay_fault", source)

    # status -------------------------------------------------------------------------------
    @property
    def estop_active(self) -> bool:
        return self.state is not S.SAFETY_NORMAL

    def status(self) -> SafetyStatus:
        now = self.clock.now_us()
        cmd = self.command
        return SafetyStatus(
            t_us=now,
            state=self.state,
            reason=self.reason,
            last_transition_us=self.last_transition_us,
            last_transition=self.transitions[-1] if self.transitions else None,
            estop_active=self.estop_active,
            button_pressed=self.debouncer.pressed,
            recovery_deadline_us=self.recovery_deadline_us,
            speed_limit_mps=self.speed_limit_mps,
            effective_speed_limit_mps=self.effective_speed_limit_mps,
            last_command=cmd,
            last_command_age_us=None if cmd is None else now - cmd.t_us,
            cmd_vel_timed_out=self.cmd_vel_timed_out,
            applied_twist=self.applied_twist,
            wheel_duties=self.wheel_duties,
            motors_stopped=self.motors_stopped,
            relay_commanded=self.relay.commanded,
            relay_mirrors=self.relay.latest,
            relay_fault_count=self.relay_fault_count,
            relay_fault_latched=self.relay_fault_latched,
            self_test_passed=self.self_test_passed,
            nfault=self.nfault.latest,
            temperature_c=self.power.temperature_c,
            thermal_warning=self.power.warning,
            power=self.power.latest,
            watchdog_armed=self.watchdog.armed,
            watchdog_deadline_us=self.watchdog.deadline_us,
            counters=SafetyCounters(**vars(self.counters)),
            speed_limit_restore_rejected=self.speed_limit_restore_rejected,
            last_request=self.last_request,
        )

    # internals ----------------------------------------------------------------------------
    def _answer(
        self, result: RequestResult, what: str, source: str, detail: str = ""
    ) -> RequestResult:
        self.last_request = f"{what} from {source}: {result.value}" + (
            f" ({detail})" if detail else ""
        )
        return result

    def _enter(
        self, state: SafetyState, reason: SafetyReason, source: str = "firmware", detail: str = ""
    ) -> None:
        now = self.clock.now_us()
        if self.state is S.SAFETY_RECOVERY_PENDING and state is not S.SAFETY_RECOVERY_PENDING:
            self._cancel_recovery_timer()
        if self.state is S.SAFETY_SELF_TEST and state is not S.SAFETY_SELF_TEST:
            self.relay.abort_self_test()
        transition = Transition(now, self.state, state, reason, source, detail)
        self.state = state
        self.reason = reason
        self.last_transition_us = now
        self.transitions.append(transition)
        self.counters.transitions += 1
        if state is not S.SAFETY_NORMAL:
            # nothing stale may resume after recovery: a fresh command is needed
            self.command = None
            self._stop_motors()
            if state is not S.SAFETY_SELF_TEST:
                self.relay.command((False, False), now)
        else:
            self.relay.command((True, True), now)
        self._apply_coils()
        for listener in self._listeners:
            listener(transition)

    def _trip(
        self, state: SafetyState, reason: SafetyReason, source: str = "firmware", detail: str = ""
    ) -> None:
        """Stop for a fault; the latest cause is shown, RELAY_FAULT is never left this way."""
        if self.state is S.SAFETY_RELAY_FAULT:
            return
        if self.state is state and self.reason is reason:
            return
        self._enter(state, reason, source, detail)

    def _start_self_test(self, then: SafetyState, reason: SafetyReason, source: str) -> None:
        self._boot.self_test_then = then
        self._enter(S.SAFETY_SELF_TEST, reason, source)
        self.relay.start_self_test(self.clock.now_us())
        self._apply_coils()

    def _self_test_passed(self) -> None:
        self.self_test_passed = True
        if self._boot.self_test_then is S.SAFETY_RECOVERY_PENDING:
            self._enter_recovery_pending(R.SELF_TEST_PASSED, "firmware")
        else:
            self._enter(S.SAFETY_NORMAL, R.SELF_TEST_PASSED)

    def _enter_recovery_pending(self, reason: SafetyReason, source: str) -> None:
        self._enter(S.SAFETY_RECOVERY_PENDING, reason, source)
        deadline = self.clock.now_us() + self.config.recovery_timeout_us
        self.recovery_deadline_us = deadline
        self._recovery_timer = self.scheduler.call_at(
            deadline, self._recovery_timed_out, "recovery_timeout"
        )

    def _cancel_recovery_timer(self) -> None:
        if self._recovery_timer is not None:
            self._recovery_timer.cancel()
        self._recovery_timer = None
        self.recovery_deadline_us = None

    def _recovery_timed_out(self) -> None:
        if self.state is S.SAFETY_RECOVERY_PENDING:
            self._enter(S.SAFETY_ESTOPPED, R.RECOVERY_TIMEOUT)

    def _button_debounced(self, pressed: bool) -> None:
        if pressed:
            self._trip(S.SAFETY_ESTOPPED, R.BUTTON_PRESSED, source="button")
        elif self.state is S.SAFETY_ESTOPPED:
            # the seed's flow: release -> safety_reset() -> SAFETY_RECOVERY_PENDING
            self.safety_reset(source="button")

    def _watchdog_expired(self) -> None:
        # runs from its own one-shot, so the stop happens even while the loop is stalled
        self.counters.watchdog_expiries += 1
        self._trip(
            S.SAFETY_ESTOPPED,
            R.WATCHDOG,
            detail=f"no safety_feed_watchdog() for {self.config.watchdog_timeout_us // 1000} ms",
        )

    def _power_event(self, event: PowerEvent) -> None:
        cfg = self.config
        if event is PowerEvent.THERMAL_CRITICAL:
            self.counters.thermal_shutdowns += 1
            self._trip(
                S.SAFETY_THERMAL_SHUTDOWN,
                R.THERMAL_CRITICAL,
                detail=f"estimate {self.power.temperature_c:.1f} C >= {cfg.thermal_critical_c:g} C",
            )
        elif event is PowerEvent.OVERCURRENT:
            self.counters.overcurrent_events += 1
            current = self.power.latest.current_a if self.power.latest else math.nan
            self._trip(
                S.SAFETY_DRIVER_FAULT,
                R.OVERCURRENT,
                detail=f"{current:.2f} A > {cfg.overcurrent_limit_a:g} A",
            )
        elif event is PowerEvent.BROWNOUT:
            self.counters.brownout_events += 1
            volts = self.power.latest.bus_voltage_v if self.power.latest else math.nan
            self._trip(
                S.SAFETY_DRIVER_FAULT, R.BROWNOUT, detail=f"{volts:.2f} V < {cfg.brownout_v:g} V"
            )
        else:
            self.counters.power_monitor_failures += 1
            self._trip(S.SAFETY_DRIVER_FAULT, R.POWER_MONITOR_FAILED)

    def _relay_mismatch(self, mismatch: RelayMismatch) -> None:
        self._relay_fault(R.RELAY_MISMATCH, mismatch.describe())

    def _relay_fault(self, reason: SafetyReason, detail: str) -> None:
        self.counters.relay_mismatches += 1
        if self.relay_fault_latched:
            return
        self.relay_fault_count += 1
        latched = self.relay_fault_count >= self.config.relay_fault_limit
        self.relay_fault_latched = latched
        try:
            self.store.save_relay_faults(self.relay_fault_count, latched=latched)
        except OSError:
            # the RAM latch still holds; the failure shows in the counters and the log
            self.counters.persist_failures += 1
        detail = f"fault {self.relay_fault_count}/{self.config.relay_fault_limit}: {detail}"
        if latched:
            self._enter(S.SAFETY_RELAY_FAULT, R.RELAY_FAULT_ESCALATED, detail=detail)
        else:
            self._trip(S.SAFETY_ESTOPPED, reason, detail=detail)

    def _outputs_off(self) -> None:
        self._stop_motors()
        self.relay.command((False, False), self.clock.now_us())
        self._apply_coils()

    def _apply_coils(self) -> None:
        k1, k2 = self.relay.commanded
        self.outputs.set_relay_coils(k1, k2)

    def _stop_motors(self) -> None:
        self.applied_twist = Twist2D(0.0, 0.0, 0.0)
        self.wheel_duties = ZERO_DUTIES
        self.motors_stopped = True
        self.outputs.motor_stop_all()

    def _drive(self, now: int) -> bool:
        """Drive the latest command if allowed, else stop; returns whether it was clamped."""
        cmd = self.command
        if self.state is not S.SAFETY_NORMAL or cmd is None:
            self._stop_motors()  # re-asserted every cycle, not only on the transition
            return False
        if now - cmd.t_us >= self.config.cmd_vel_timeout_us:
            if not self.cmd_vel_timed_out:
                self.cmd_vel_timed_out = True
                self.counters.cmd_vel_timeouts += 1
            self._stop_motors()
            return False
        self.cmd_vel_timed_out = False
        result = safety_clamp_speed(*cmd.twist, self.effective_speed_limit_mps, self.geometry)
        twist = result.twist
        if max_rim_speed_mps(twist, self.geometry) == 0.0:
            self._stop_motors()
            return result.clamped
        duties = motor_mecanum_drive(twist, self.config.motor_max_rim_speed_mps, self.geometry)
        self.applied_twist = twist
        self.wheel_duties = duties
        self.motors_stopped = False
        self.outputs.set_wheel_duties(duties)
        return result.clamped


__all__ = [
    "Command",
    "CycleReadings",
    "MotorOutputs",
    "SafetyCore",
    "SafetyCounters",
    "SafetyStatus",
]
