"""Helpers shared by the HIL suites: observing the board from outside (the bench's duty meter
and senses, the board's telemetry and DTLS replies, conditions waited on with a deadline in
board time), the older ground-truth readers, the documented duty map, and the plaintext-build
emulator.

Suites see the target only through the plugin's fixtures (bench API, links); they never
import the firmware port. The observation helpers work the same on a stepped emulator (time
moves only as they wait) and on a board (the wall clock).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from rig.pytest_plugin import spawn_emulator
from rig.pytest_plugin.links import PlaintextControl
from rig.pytest_plugin.recorder import TimelineSample

# docs/safety.md: duty = rim speed / 1.35 m/s (full-duty rim speed on the nominal pack)
FULL_DUTY_RIM_MPS = 1.35
CONTROL_PERIOD_MS = 10.0
DEFAULT_LIMIT_MPS = 1.0
HARD_CAP_MPS = 1.2


# How much later than its spec a timing may be seen on a real-clock target: a DTLS ping's
# round trip, the polling step and the scheduling of a busy bench host (docs/bench-host.md).
BOARD_TIMING_SLACK_MS = 25.0
# Wall time any wait for the board's own channels may take on a busy host.
CHANNEL_DEADLINE_S = 30.0


def duties(target: Any) -> dict[str, float]:
    """Each motor's signed duty, measured at its terminals by the bench's duty meter
    (target.instruments().duty(): ADS1115s on a bench, the same arithmetic on an emulator)."""
    reading: dict[str, float] = target.instruments().duty()["duty"]
    return reading


def drive(target: Any) -> float:
    """Largest |duty| on the four motors right now (0 when motor power is cut), from the
    bench's duty meter."""
    return max(abs(d) for d in duties(target).values())


def timing_slack_ms(target: Any) -> float:
    """Extra tolerance for a timing measured on ``target``: none on a stepped clock (board
    time is exact), BOARD_TIMING_SLACK_MS on the wall clock."""
    return 0.0 if target.stepped else BOARD_TIMING_SLACK_MS


def _advanced_ms(target: Any) -> float:
    """Board time a stepped target has been advanced through its ``wait`` since the wrapper
    went in (every advance goes through it: the suites', the micro-ROS ticker's)."""
    current = target.wait
    counter: dict[str, float] | None = getattr(current, "advanced", None)
    if counter is None:
        counter = {"ms": 0.0}

        def counted(ms: float) -> None:
            current(ms)
            counter["ms"] += ms

        counted.advanced = counter  # type: ignore[attr-defined]
        target.wait = counted
    return counter["ms"]


class Stopwatch:
    """Board time since it started: the stepped clock's advances on a stepped target (exact,
    whoever advanced it), the wall clock on a real-clock one (the board's time runs with it)."""

    def __init__(self, target: Any) -> None:
        self.target = target
        self._start_ms = _advanced_ms(target) if target.stepped else time.monotonic() * 1000

    def wait(self, ms: float) -> None:
        self.target.wait(ms)

    @property
    def elapsed_ms(self) -> float:
        if self.target.stepped:
            return _advanced_ms(self.target) - self._start_ms
        return time.monotonic() * 1000 - self._start_ms


def wait_until(target: Any, done: Callable[[], bool], within_ms: float, step_ms: float = 1.0,
               clock: Stopwatch | None = None) -> float | None:
    """Board time in ms (from ``clock``, or from now) at which ``done()`` first held, checked
    now and then every ``step_ms``, up to ``within_ms``; None if it never did. On a stepped
    target each step advances its clock; on a board it sleeps (and a wall deadline bounds
    ``done()`` calls that block)."""
    watch = clock or Stopwatch(target)
    give_up = time.monotonic() + within_ms / 1000 + CHANNEL_DEADLINE_S
    while True:
        if done():
            return watch.elapsed_ms
        left = within_ms - watch.elapsed_ms
        if left <= 0 or time.monotonic() > give_up:
            return None
        watch.wait(min(step_ms, left))


def telemetry_now(target: Any, listener: Any | None = None) -> Any:
    """The board's next telemetry datagram sent after this call (UDP 9999: state, counters,
    uptime, speed limit): what was queued is dropped and so is the first one after (it may
    have left the board before the call); on a stepped target board time moves in 5 ms steps
    while waiting."""
    source = listener if listener is not None else _listener(target)
    source.drain()
    deadline = time.monotonic() + CHANNEL_DEADLINE_S
    skipped = False
    while time.monotonic() < deadline:
        message = source.receive(0.0 if target.stepped else 0.5)
        if message is None:
            if target.stepped:
                target.wait(5)
            continue
        if skipped:
            return message
        skipped = True
    raise AssertionError(f"no telemetry from the board on UDP {target.info.telemetry_port} "
                         f"within {CHANNEL_DEADLINE_S:g} s")


def _listener(target: Any) -> Any:
    """The target's one telemetry listener (shared with the plugin's ``telemetry`` fixture)."""
    return target.telemetry_listener()


def board_state(target: Any, client: Any | None = None) -> str:
    """The safety state as the board itself reports it: the ``state`` of a DTLS ping reply
    when ``client`` is given (no authority needed, exact to the reply), else its telemetry."""
    if client is not None:
        return str(client.ping().state.name)
    return str(telemetry_now(target).state.name)


def state_within(target: Any, client: Any, wanted: str, within_ms: float,
                 step_ms: float = 1.0, clock: Stopwatch | None = None,
                 timeline: Any | None = None) -> float | None:
    """Board time (ms) at which the board's DTLS replies first say ``wanted``; None if not
    within ``within_ms``. With a ``timeline`` (the plugin's fixture) every reply is plotted
    with the drive the bench saw at that moment (see :func:`seen_drive`)."""
    watch = clock or Stopwatch(target)

    def reached() -> bool:
        seen = board_state(target, client)
        if timeline is not None:
            timeline.samples.append(TimelineSample(watch.elapsed_ms, seen, seen_drive(target)))
        return seen == wanted

    return wait_until(target, reached, within_ms, step_ms, watch)


def seen_drive(target: Any) -> float:
    """The drive a timeline plots: the duty meter's largest |duty| on a stepped emulator;
    on a board the direction senses (1 driven, 0 not), one fast read that keeps a 1 ms poll
    close to 1 ms where the duty meter's conversions would not."""
    if target.stepped:
        return drive(target)
    return 1.0 if driven(target) else 0.0


# How long after a command the suites look for its effect at the motors: the firmware applies
# it on its next 10 ms control tick; a busy real-clock host may run that tick, and the bench
# its reads, late (well inside the 500 ms command timeout).
APPLY_WITHIN_MS = 300.0
# Power cycle: off this long, then the board must report NORMAL within BOOT_WITHIN_S.
POWER_OFF_MS = 500.0
BOOT_WITHIN_S = 20.0


def applied_drive(target: Any) -> float:
    """The largest |duty| once a command took effect: wait (in 5 ms steps, up to
    APPLY_WITHIN_MS) for a motor to be driven, then two more control periods so every wheel
    has its new duty, then read the duty meter; 0 if nothing was driven in that time."""
    # the direction senses (one chip read) see it sooner than a duty read (four conversions)
    if wait_until(target, lambda: driven(target), APPLY_WITHIN_MS, step_ms=5.0) is None:
        return 0.0
    target.wait(2 * CONTROL_PERIOD_MS)
    return drive(target)


def stopped_within(target: Any, within_ms: float, step_ms: float = 1.0) -> float | None:
    """Board time (ms) until no motor is driven (the direction senses, the bench's quickest
    read: a stop from a command's duty is seen at once); None if not in time."""
    return wait_until(target, lambda: not driven(target), within_ms, step_ms)


def moved_within(target: Any, within_ms: float = APPLY_WITHIN_MS) -> bool:
    """Whether a motor is seen driven (direction senses) at any time within ``within_ms``."""
    return wait_until(target, lambda: driven(target), within_ms, step_ms=5.0) is not None


def power_cycled(target: Any) -> None:
    """Cut and restore the board's supply, then wait for its telemetry to say NORMAL (on a
    stepped emulator: 300 ms of board time, past the relay self-test)."""
    target.actions.power_cycle()
    if target.stepped:
        target.wait(300)
        return
    watch = Stopwatch(target)
    deadline_ms = BOOT_WITHIN_S * 1000
    reached = wait_until(target, lambda: telemetry_now(target).state.name == "SAFETY_NORMAL",
                         deadline_ms, step_ms=50.0, clock=watch)
    assert reached is not None, f"the board did not report SAFETY_NORMAL {BOOT_WITHIN_S:g} s " \
                                "after a power cycle"


def telemetry_speed_limit(target: Any) -> float:
    """The speed limit (m/s) the board's telemetry reports."""
    return float(telemetry_now(target).speed_limit_mps)


def cmd_counters(target: Any) -> int:
    """Commands the firmware has taken (accepted + clamped + refused), from its telemetry."""
    t = telemetry_now(target)
    return int(t.cmds_accepted) + int(t.cmds_clamped) + int(t.cmds_refused)


def uros_cmd_vel_seen(target: Any, uros: Any, vx: float, vy: float = 0.0,
                      wz: float = 0.0, moves: bool = True) -> None:
    """Publish one /cmd_vel and wait until the firmware took it: a motor driven (the direction
    senses: quick, well inside the 500 ms command timeout) when it ``moves``, else until its
    telemetry counts it taken (accepted, clamped or refused). The sample crosses a real UART
    or pty."""
    if moves:
        uros.cmd_vel(vx, vy, wz)
        seen = wait_until(target, lambda: driven(target), UART_DEADLINE_S * 1000, step_ms=5.0)
        if seen is None:
            raise AssertionError(f"the /cmd_vel sample moved no motor in {UART_DEADLINE_S:g} s")
        return
    before = cmd_counters(target)
    uros.cmd_vel(vx, vy, wz)
    deadline = time.monotonic() + UART_DEADLINE_S
    while cmd_counters(target) == before:
        if time.monotonic() > deadline:
            raise AssertionError(f"the /cmd_vel sample never reached the firmware in "
                                 f"{UART_DEADLINE_S:g} s")


def driven(target: Any) -> bool:
    """Whether the bench sees a motor driven: the motor supply present and a motor terminal
    sense reading forward or reverse (target.instruments(); a bench resolves drives above
    rig.target.DIRECTION_SENSE_MIN_DUTY), the same reading on an emulator and a board."""
    senses = target.instruments().senses()
    return bool(senses["motor_supply"]) and any(
        d != "stopped" for d in senses["motors"].values())


def safety(target: Any) -> dict[str, Any]:
    gt = target.ground_truth()
    value: dict[str, Any] = gt["safety"]
    return value


def state(target: Any) -> str:
    return str(safety(target)["state"])


def now_us(target: Any) -> int:
    return int(target.ground_truth()["now_us"])


def last_seq(target: Any) -> int:
    events = target.actions.events()
    return max((int(e["seq"]) for e in events), default=0)


def transitions_since(target: Any, seq: int) -> list[dict[str, Any]]:
    return [e for e in target.actions.events(since=seq) if int(e["seq"]) > seq]


def first_transition(target: Any, seq: int, to: str) -> dict[str, Any] | None:
    return next((e for e in transitions_since(target, seq) if e["to"] == to), None)


def duty_for(speed_mps: float) -> float:
    return speed_mps / FULL_DUTY_RIM_MPS


CMD_COUNTERS = ("cmd_accepted", "cmd_clamped", "cmd_refused", "cmd_invalid")
UART_DEADLINE_S = 30.0  # wall time a /cmd_vel sample may take over the pty on a busy host


def uros_cmd_vel(target: Any, uros: Any, vx: float, vy: float = 0.0, wz: float = 0.0) -> int:
    """Publish one /cmd_vel and step board time (5 ms at a time) until the firmware has
    taken it (any of its command counters moved); returns the board time it was taken at.
    The sample crosses a real pty, so how long that takes depends on the host's load."""
    def taken() -> int:
        counters = safety(target)["counters"]
        return sum(int(counters[k]) for k in CMD_COUNTERS)

    before = taken()
    uros.cmd_vel(vx, vy, wz)
    deadline = time.monotonic() + UART_DEADLINE_S
    while taken() == before:
        if time.monotonic() > deadline:
            raise AssertionError(f"the /cmd_vel sample never reached the firmware in "
                                 f"{UART_DEADLINE_S:g} s")
        target.wait(5)
    return now_us(target)


def to_mid_period(target: Any) -> None:
    """Step a stepped target to half a control period after a control tick (read from the
    board's own tick counter), so an injected pulse of N periods is read exactly N times and
    a measured delay does not depend on where the test happened to start."""
    ticks = int(safety(target)["counters"]["ticks"])
    for _ in range(int(CONTROL_PERIOD_MS) + 1):
        target.wait(1)
        if int(safety(target)["counters"]["ticks"]) != ticks:
            break
    else:
        raise AssertionError(f"the control loop did not tick within {CONTROL_PERIOD_MS:g} ms")
    target.wait(CONTROL_PERIOD_MS / 2)


def board_time_when(target: Any, done: Any, since_us: int, until_ms: float,
                    step_ms: float = 1.0) -> float | None:
    """Board time in ms since ``since_us`` at which ``done()`` first holds, checked now and
    then every ``step_ms`` of board time up to ``until_ms``; None if it never did by then.
    ``done`` must not change what it observes (a ping, a ground-truth read)."""
    while True:
        elapsed = (now_us(target) - since_us) / 1000
        if done():
            return elapsed
        if elapsed >= until_ms:
            return None
        target.wait(min(step_ms, until_ms - elapsed))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The plaintext-build tests run last and together: on a board the build is flashed once
    before the first of them and the production build restored once after the last."""
    items.sort(key=lambda item: "plain" in getattr(item, "fixturenames", ()))


@pytest.fixture(scope="session")
def plain_emulator(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[Any]:
    """A target running the CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y build with no allow-list (with
    one, plaintext peers can never claim authority). The emulator: a second emulator of that
    build. A board: the bench's plaintext image flashed through its ROM port (NVS saved and
    erased), and the production image and NVS flashed back at the end, pass or fail."""
    if str(request.config.getoption("rig_target")) == "emu":
        folder = tmp_path_factory.mktemp("plain")
        emu = spawn_emulator(request.config, folder, ["CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y"],
                             operators=())
        try:
            yield emu
        finally:
            emu.close()
            emu.log_file.close()
        return
    from rig.bench_images import PlaintextBuild
    from rig.target import PLAINTEXT_IMAGE

    target = request.getfixturevalue("rig_target")
    images = getattr(target, "images", None)
    if PLAINTEXT_IMAGE not in target.capabilities or images is None:
        pytest.skip(f"needs {PLAINTEXT_IMAGE!r}: the {target.kind} target lacks it (give the "
                    "bench's plain_image and prod_image, and a rom port)")
    build = PlaintextBuild(str(target.info.rom), *images)
    try:
        build.flash()
        _booted_normal(target)
        yield target
    finally:
        build.restore()
        _booted_normal(target)


def _booted_normal(target: Any) -> None:
    """After a reset through the ROM port: the board's telemetry says NORMAL again."""
    reached = target.wait_telemetry_state("SAFETY_NORMAL", BOOT_WITHIN_S)
    assert reached is not None, f"the board did not report SAFETY_NORMAL {BOOT_WITHIN_S:g} s " \
                                "after it was flashed"


@pytest.fixture
def plain(plain_emulator: Any) -> Iterator[tuple[Any, PlaintextControl]]:
    """(the plaintext-build target brought to NORMAL, a plaintext control socket to it on its
    command port)."""
    plain_emulator.strategy().to_normal(None)
    sock = PlaintextControl(plain_emulator.info.host, plain_emulator.info.command_port)
    try:
        yield plain_emulator, sock
    finally:
        sock.close()
