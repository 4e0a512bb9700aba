"""Helpers shared by the HIL suites: reading the bench's ground truth and event log, the
documented duty map, and the plaintext-build emulator.

Suites see the target only through the plugin's fixtures (bench API, links); they never
import the firmware port.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from rig.pytest_plugin import spawn_emulator
from rig.pytest_plugin.links import PlaintextControl, motor_drive

# docs/safety.md: duty = rim speed / 1.35 m/s (full-duty rim speed on the nominal pack)
FULL_DUTY_RIM_MPS = 1.35
CONTROL_PERIOD_MS = 10.0
DEFAULT_LIMIT_MPS = 1.0
HARD_CAP_MPS = 1.2


def drive(target: Any) -> float:
    """Largest |duty| on the four motors right now (0 when motor power is cut)."""
    return motor_drive(target.ground_truth())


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
    import time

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


@pytest.fixture(scope="module")
def plain_emulator(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[Any]:
    """An emulator built with CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y and no allow-list (with one,
    plaintext peers can never claim authority)."""
    if str(request.config.getoption("rig_target")) != "emu":
        pytest.skip("needs an emulator the plugin starts (--rig-target emu): the plaintext "
                    "build is a second firmware image, not this target")
    folder = tmp_path_factory.mktemp("plain")
    emu = spawn_emulator(request.config, folder, ["CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y"],
                         operators=())
    try:
        yield emu
    finally:
        emu.close()
        emu.log_file.close()


@pytest.fixture
def plain(plain_emulator: Any) -> Iterator[tuple[Any, PlaintextControl]]:
    """(the plaintext-build emulator reset to NORMAL, a plaintext control socket to it)."""
    plain_emulator.strategy().to_normal(None)
    sock = PlaintextControl("127.0.0.1", plain_emulator.info.command_port)
    try:
        yield plain_emulator, sock
    finally:
        sock.close()
