"""Timings and states read from what the board did, the same way on a stepped emulator and on
a real bench: never from the simulation, never from the test's own waits.

- On a stepped emulator time moves only when the rig says so: a delay is bisected on the
  stepped clock (its board time comes from the clock op itself), observing through the
  instruments (motor terminal senses) and the board's DTLS replies, so it resolves to the step
  (1 ms).
- On a board (the real clock) a delay is read from the board's own clock in its UDP telemetry:
  each datagram carries ``uptime_us``, the safety state and reason, the commanded duty and the
  age of the last command. A change is bracketed between the last datagram before it and the
  first after it, so the bench resolves it to one telemetry period (50 ms at 20 Hz), which is
  the board-mode tolerance the suites allow on top of the spec's own.

Fault pulses on a bench are given in milliseconds of wall clock (docs/bench-wiring.md):
:func:`nfault_pulse` picks, for N control periods, a pulse the fault board's own verdict calls
unambiguous at a 10 ms period.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rig.faultboard import NFAULT_DEBOUNCE_CYCLES, nfault_pulse_verdict
from rig.links.control_codec import Telemetry
from suites.conftest import driven

CONTROL_PERIOD_MS = 10.0
TELEMETRY_PERIOD_MS = 50.0  # 20 Hz: what a board-mode measurement can resolve
# How long the real-clock helpers listen at most; generous, for a busy bench host.
LISTEN_DEADLINE_S = 30.0
# Datagrams further apart than this around a change cannot time it (a starved board or host).
MAX_TELEMETRY_GAP_MS = 3 * TELEMETRY_PERIOD_MS
# A DTLS request's round trip on a busy host: what a board-mode start mark may lag the board.
DTLS_LATENCY_MS = 100.0


def stepped(target: Any) -> bool:
    """True on a stepped emulator: time moves only through ``target.wait``."""
    return bool(target.stepped)


def board_now_us(target: Any) -> int:
    """A stepped target's board time, from its clock op (advance by 0)."""
    return int(target.actions.advance_ms(0))


def reply_state(client: Any) -> str:
    """The safety state in a DTLS ping's reply (a ping is not a command: it claims nothing,
    feeds no command timeout)."""
    return str(client.ping(1).state.name)


def motors_stopped(message: Telemetry) -> bool:
    return all(abs(d) < 1e-6 for d in message.motor_duty)


def listener(target: Any) -> Any:
    """The target's telemetry listener (on a board the one shared listener of its port)."""
    return target.telemetry_listener()


def next_telemetry(target: Any, timeout_s: float = LISTEN_DEADLINE_S) -> Telemetry:
    """The board's next telemetry datagram (stepping a stepped clock until one comes)."""
    tl = listener(target)
    tl.drain()
    deadline = time.monotonic() + timeout_s
    while True:
        message: Telemetry | None = tl.receive(0.0 if stepped(target) else 1.0)
        if message is not None:
            return message
        if time.monotonic() > deadline:
            raise AssertionError(f"no telemetry from the board in {timeout_s:g} s")
        if stepped(target):
            target.wait(10)


@dataclass(frozen=True)
class TelemetryEdge:
    """A change seen in the board's telemetry: the last datagram before it, the first after."""

    before: Telemetry | None
    after: Telemetry

    def since_ms(self, start_uptime_us: int) -> float:
        """Board time (ms) from ``start_uptime_us`` to the first datagram showing the change."""
        return (self.after.uptime_us - start_uptime_us) / 1000


def telemetry_until(target: Any, done: Callable[[Telemetry], bool],
                    timeout_s: float = LISTEN_DEADLINE_S, drain: bool = True,
                    step_ms: float = 10.0) -> TelemetryEdge:
    """Listen to the board's telemetry until ``done(datagram)`` holds; a stepped clock is
    stepped ``step_ms`` at a time while listening (``timeout_s`` is wall time either way)."""
    tl = listener(target)
    if drain:
        tl.drain()
    before: Telemetry | None = None
    is_stepped = stepped(target)
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        message: Telemetry | None = tl.receive(0.0 if is_stepped else min(left, 0.2))
        if message is None and is_stepped:
            target.wait(step_ms)
            continue
        if not is_stepped:
            # the board fixture's wait drains the test's DTLS clients: the board sends them
            # telemetry too, and a socket nobody reads for 30 s drops the next reply
            target.wait(1)
        if message is None:
            continue
        if done(message):
            return TelemetryEdge(before, message)
        before = message
    raise AssertionError(f"the board's telemetry never showed the change in {timeout_s:g} s")


def telemetry_state(target: Any, state: str, timeout_s: float = LISTEN_DEADLINE_S) -> Telemetry:
    """The first telemetry datagram in ``state`` (listening from now)."""
    return telemetry_until(target, lambda m: m.state.name == state, timeout_s).after


def to_mid_period(target: Any) -> None:
    """Stepped clock, right after a command that starts the motors: step 1 ms at a time until
    the senses see them driven (a control tick applied it), then half a period more, so an
    injected pulse of N periods is read exactly N times."""
    for _ in range(int(10 * CONTROL_PERIOD_MS)):
        if driven(target):
            break
        target.wait(1)
    else:
        raise AssertionError("the motors were not seen driven within 10 control periods")
    target.wait(CONTROL_PERIOD_MS / 2)


def stepped_when(target: Any, done: Callable[[], bool], since_us: int, until_ms: float,
                 step_ms: float = 1.0) -> float | None:
    """Stepped clock: board time in ms since ``since_us`` at which ``done()`` first holds,
    checked now and then every ``step_ms`` up to ``until_ms``; None if it never did. ``done``
    must observe without changing what it observes (senses, a ping)."""
    while True:
        elapsed = (board_now_us(target) - since_us) / 1000
        if done():
            return elapsed
        if elapsed >= until_ms:
            return None
        target.wait(min(step_ms, until_ms - elapsed))


@dataclass(frozen=True)
class StopTime:
    """When the motors stopped after the last command: ``at_ms`` of board time, known to
    ``resolution_ms`` (the step on a stepped clock; on a board the spacing of the two
    telemetry datagrams around the stop)."""

    at_ms: float
    resolution_ms: float


def stop_after_command(target: Any, spec_ms: float, since_us: int | None = None) -> StopTime:
    """How long after the last command the motors stopped (board time).

    Stepped: ``since_us`` is the board time the command was taken (the clock stands still
    between a reply and the next wait); the motors must still run 20 ms before the spec, then
    the senses are read every 1 ms. Board: the first telemetry datagram with zero commanded
    duty carries the board's own age of the last command; the one before it must still drive,
    so the stop lies between the two datagrams' ages (one telemetry period apart on a board
    that keeps its 20 Hz; more on a starved one, which the resolution then says)."""
    if stepped(target):
        start = board_now_us(target) if since_us is None else since_us
        target.wait(max(0.0, spec_ms - 20 - (board_now_us(target) - start) / 1000))
        assert driven(target), "motors stopped before the command timeout"
        at = stepped_when(target, lambda: not driven(target), start, spec_ms + 100)
        assert at is not None, f"motors still running {spec_ms + 100:g} ms after the command"
        return StopTime(at, 1.0)
    edge = telemetry_until(target, motors_stopped)
    assert edge.before is not None and not motors_stopped(edge.before), (
        "the board's telemetry showed no drive before the stop")
    gap = float(edge.after.last_cmd_age_ms - edge.before.last_cmd_age_ms)
    assert gap <= MAX_TELEMETRY_GAP_MS, (
        f"telemetry {gap:g} ms apart around the stop: too coarse to time it (a starved board "
        f"or host; it sends every {TELEMETRY_PERIOD_MS:g} ms)")
    assert edge.before.last_cmd_age_ms < spec_ms + CONTROL_PERIOD_MS, (
        f"still driving {edge.before.last_cmd_age_ms} ms after the last command")
    return StopTime(float(edge.after.last_cmd_age_ms), gap)


def board_tolerance_ms(target: Any, spec_tolerance_ms: float) -> float:
    """The spec's tolerance plus what the bench cannot resolve (one telemetry period on a
    board; nothing more on a stepped clock read every 1 ms)."""
    return spec_tolerance_ms + (0.0 if stepped(target) else TELEMETRY_PERIOD_MS)


def nfault_pulse(target: Any, faults: Any, driver: str, cycles: int) -> dict[str, Any]:
    """nFAULT low for ``cycles`` control periods. On a stepped emulator (call
    :func:`to_mid_period` first) exactly that many reads. On a bench, a pulse in ms that the
    fault board's own verdict calls unambiguous at a 10 ms period with 5 ms of jitter:
    below the 3-cycle debounce the longest that is read at least once and never 3 times
    (15 ms: read 1 or 2 times, so cycles=1 and 2 are the same pulse there), at or above it
    one that is always read at least 3 times (35 ms). The bench's reply is checked."""
    if stepped(target):
        result: dict[str, Any] = faults.nfault(driver, cycles=cycles)
        return result
    ms = nfault_pulse_ms(cycles)
    result = faults.nfault(driver, ms=ms)
    want = "ignored" if cycles < NFAULT_DEBOUNCE_CYCLES else "trips"
    assert result.get("verdict") == want, f"the bench's {ms:g} ms pulse: {result}"
    fewest, most = (int(n) for n in result["samples"])  # from the pulse's measured length
    assert fewest >= 1, f"a pulse no control tick can read: {result}"
    if want == "ignored":
        assert most < NFAULT_DEBOUNCE_CYCLES, f"the bench host overran the pulse: {result}"
    return result


def nfault_pulse_ms(cycles: int) -> float:
    """The bench pulse (ms) for ``cycles`` periods (see :func:`nfault_pulse`)."""
    below = cycles < NFAULT_DEBOUNCE_CYCLES
    ms = (NFAULT_DEBOUNCE_CYCLES - 1.5 if below else cycles + 0.5) * CONTROL_PERIOD_MS
    verdict = nfault_pulse_verdict(ms)
    want = "ignored" if below else "trips"
    assert verdict == want, f"a {ms:g} ms pulse is {verdict} at a 10 ms period, not {want}"
    return ms
