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


@pytest.fixture(scope="module")
def plain_emulator(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[Any]:
    """An emulator built with CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y and no allow-list (with one,
    plaintext peers can never claim authority)."""
    if str(request.config.getoption("rig_target")) != "emu":
        pytest.skip("the plaintext build is an emulator the plugin starts (--target emu)")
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
    from rig.pytest_plugin import reset_to_baseline

    reset_to_baseline(plain_emulator, None)
    sock = PlaintextControl("127.0.0.1", plain_emulator.info.command_port)
    try:
        yield plain_emulator, sock
    finally:
        sock.close()
