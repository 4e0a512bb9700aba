"""`rig sim-demo`: the safety core on the simulated board, a scripted scenario, printed live.

A newcomer's first look: drive, clamp, cmd_vel timeout, a bouncing E-stop press, release ->
recovery pending, confirm -> normal, and (optionally) a relay fault. Knows the SimRunner and
the Firmware's public API only; every expectation is checked so a broken core fails loudly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import click

from firmware_ref.hal import ms
from firmware_ref.safety.state import SafetyReason, SafetyState, Transition
from rig.errors import UserError
from rig.sim.relay import RelayFailure
from rig.sim.runner import ClockKind, SimRunner

S = SafetyState
SAMPLE_PERIOD_MS = 500


class DemoFailed(UserError):
    """The scenario did not behave as the safety rules say it must."""


@dataclass
class DemoResult:
    transitions: list[Transition] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    end_us: int = 0
    estop_lag_ms: list[float] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


@dataclass(frozen=True)
class _Step:
    at_ms: int
    label: str
    action: Callable[[], object]
    expect: SafetyState | None = None  # state required right after the action
    moving: bool | None = None  # ground truth: motors driven right after the action


def run_sim_demo(
    clock: ClockKind = "stepped",
    relay_fault: bool = True,
    seed: int = 0,
    echo: Callable[[str], None] = print,
) -> DemoResult:
    """Run the scenario; ``echo`` receives each printed line as it happens."""
    runner = SimRunner(clock=clock, seed=seed)
    board = runner.board
    result = DemoResult()
    start_us = runner.now_us

    def say(text: str) -> None:
        line = f"{(runner.now_us - start_us) / 1e6:7.3f} s  {text}"
        result.lines.append(line)
        echo(line)

    def motors() -> str:
        duty = " ".join(
            f"{name} {d:+.2f}"
            for name, d in zip(("FL", "FR", "RL", "RR"), board.motor_drive_duties(), strict=True)
        )
        speed = sum(board.wheel_speeds_radps()) / 4 * 0.030
        power = "on" if board.motor_power_present else "off"
        return f"duty {duty} | wheels {speed:4.2f} m/s | motor power {power}"

    fw = runner.firmware

    def on_transition(t: Transition) -> None:
        result.transitions.append(t)
        say(f"STATE  {t.describe()}")
        edges = board.button.last_edge_times_us
        if t.reason is SafetyReason.BUTTON_PRESSED and edges:
            lag_ms = (t.t_us - edges[-1]) / 1000
            result.estop_lag_ms.append(lag_ms)
            say(
                f"       E-stop latched {lag_ms:.3f} ms after the last contact bounce (spec: 50 ms)"
            )

    fw.add_transition_listener(on_transition)

    def cmd(vx: float, vy: float = 0.0, wz: float = 0.0) -> Callable[[], object]:
        def send() -> object:
            res = fw.cmd_vel_callback("demo", vx, vy, wz)
            say(f"       cmd_vel({vx:g}, {vy:g}, {wz:g}) -> {res.value}")
            return res

        return send

    def quiet(vx: float) -> Callable[[], object]:
        return lambda: fw.cmd_vel_callback("demo", vx, 0.0, 0.0)

    def joystick(vx: float, from_ms: int, to_ms: int, every_ms: int = 100) -> list[_Step]:
        """A joystick held steady: a command every ``every_ms``, printed only once."""
        return [_Step(t, "", quiet(vx)) for t in range(from_ms, to_ms, every_ms)]

    def confirm() -> None:
        say(f"       safety_confirm_reset() -> {fw.safety_confirm_reset('demo').value}")

    def nothing() -> None:
        return None

    last_cmd = 1150
    steps: list[_Step] = [
        _Step(150, "drive forward at 0.5 m/s (joystick at 10 Hz)", cmd(0.5), S.SAFETY_NORMAL, True),
        *joystick(0.5, 250, last_cmd),
        _Step(
            last_cmd,
            "ask for 2.0 m/s: clamped to the 1.0 m/s limit",
            cmd(2.0),
            S.SAFETY_NORMAL,
            True,
        ),
        _Step(
            last_cmd + 100, "joystick released: no more commands", nothing, S.SAFETY_NORMAL, True
        ),
        _Step(last_cmd + 400, "400 ms after the last command: still driving", nothing, None, True),
        _Step(
            last_cmd + 600,
            "600 ms after: stopped by the 500 ms cmd_vel timeout",
            nothing,
            S.SAFETY_NORMAL,
            False,
        ),
        _Step(2000, "drive again", cmd(0.4), S.SAFETY_NORMAL, True),
        *joystick(0.4, 2100, 2400),
        _Step(2400, "press the E-stop (the contact bounces)", board.press_button),
        _Step(
            2550, "E-stop latched: relay open, motors stopped", nothing, S.SAFETY_ESTOPPED, False
        ),
        _Step(2600, "a command while E-stopped", cmd(0.4), S.SAFETY_ESTOPPED, False),
        _Step(
            3000,
            "release the E-stop (the contact bounces)",
            board.release_button,
            S.SAFETY_ESTOPPED,
            False,
        ),
        _Step(
            3200, "a command while recovery is pending", cmd(0.4), S.SAFETY_RECOVERY_PENDING, False
        ),
        _Step(3500, "operator confirms", confirm, S.SAFETY_NORMAL, False),
        _Step(3600, "drive again", cmd(0.3), S.SAFETY_NORMAL, True),
        *joystick(0.3, 3700, 4000),
    ]
    end_ms = 4300
    if relay_fault:
        steps += [
            *joystick(0.3, 4000, 4300),
            _Step(
                4200,
                "relay K1 drops out (stuck open) while driving",
                lambda: board.relay_fail(0, RelayFailure.STUCK_OPEN),
            ),
            _Step(4300, "relay fault counted, motors stopped", nothing, S.SAFETY_ESTOPPED, False),
        ]
        end_ms = 4500

    def make(step: _Step) -> Callable[[], None]:
        def run() -> None:
            if step.label:
                say(f"ACTION {step.label}")
            step.action()
            state = fw.core.state
            moving = any(d != 0.0 for d in board.motor_drive_duties())
            problems = []
            if step.expect is not None and state is not step.expect:
                problems.append(f"state {state.value}, expected {step.expect.value}")
            if step.moving is not None and moving != step.moving:
                problems.append(f"motors {_moving(moving)}, expected {_moving(step.moving)}")
            result.failures.extend(f"at {step.at_ms} ms ({step.label}): {p}" for p in problems)
            if step.expect is not None or step.moving is not None:
                verdict = "ok" if not problems else "FAILED: " + "; ".join(problems)
                say(f"       check: {state.value}, motors {_moving(moving)} -> {verdict}")

        return run

    def sample() -> None:
        say(f"       {fw.core.state.value:<24} {motors()}")

    was_moving = False

    def watch_motors() -> None:
        # ground truth after every control cycle: print the instant the wheels start/stop
        nonlocal was_moving
        moving = any(d != 0.0 for d in board.motor_drive_duties())
        if moving != was_moving:
            was_moving = moving
            say(f"MOTORS {'driving' if moving else 'stopped'}  {motors()}")

    fw.add_tick_hook(watch_motors)
    say("BOOT   firmware boots on the simulated board (relay self-test first)")
    runner.boot()
    for step in steps:
        runner.scheduler.call_at(start_us + ms(step.at_ms), make(step), "demo_step")
    runner.scheduler.call_every(ms(SAMPLE_PERIOD_MS), sample, "demo_sample")
    runner.run_until_us(start_us + ms(end_ms))
    result.end_us = runner.now_us - start_us

    seen = {t.to_state for t in result.transitions}
    for needed in (S.SAFETY_NORMAL, S.SAFETY_ESTOPPED, S.SAFETY_RECOVERY_PENDING):
        if needed not in seen:
            result.failures.append(f"the scenario never reached {needed.value}")
    status = fw.status().safety
    say(
        f"DONE   state {status.state.value}, cmd accepted {status.counters.cmd_accepted}, "
        f"clamped {status.counters.cmd_clamped}, refused {status.counters.cmd_refused}, "
        f"timeouts {status.counters.cmd_vel_timeouts}, relay faults {status.relay_fault_count}/3"
    )
    return result


@click.command("sim-demo")
@click.option(
    "--clock",
    type=click.Choice(["real", "stepped"]),
    default="real",
    show_default=True,
    help="real: runs in real time (about 5 s); stepped: runs instantly on a stepped clock.",
)
@click.option(
    "--relay-fault/--no-relay-fault",
    default=True,
    show_default=True,
    help="End the scenario with a relay channel failing while driving.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of the simulated button's contact bounce.",
)
def sim_demo(clock: str, relay_fault: bool, seed: int) -> None:
    """Run the safety core on simulated hardware through a scripted scenario."""
    kind: ClockKind = "real" if clock == "real" else "stepped"
    result = run_sim_demo(kind, relay_fault=relay_fault, seed=seed, echo=click.echo)
    if not result.ok:
        raise DemoFailed("the safety scenario misbehaved: " + "; ".join(result.failures))
    click.echo("OK     every step behaved as the SAFE-* rules require")


def _moving(moving: bool) -> str:
    return "driving" if moving else "stopped"
