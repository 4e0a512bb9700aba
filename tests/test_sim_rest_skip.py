"""The physics tick's at-rest skip (rig/sim/board.py) is exact: a board that skips the Euler
step while nothing moves stays bit-for-bit in step with one that always runs it, through
driving, stopping, coasting to rest, a wall, a jammed wheel and injected current."""

from __future__ import annotations

from typing import Any

import pytest

from firmware_ref.motion.mecanum import WheelSpeeds
from rig.sim.board import SimBoard
from rig.sim.runner import SimRunner
from rig.sim.world import World


def snapshot(runner: SimRunner) -> tuple[Any, ...]:
    """Everything the physics step writes, as the chips and the bench read it."""
    b = runner.board
    motors = tuple((m.speed_radps, m.winding_current_a, m.supply_current_a) for m in b.motors)
    w = b.world
    return (
        runner.clock.now_us(), motors, b.encoder_counts(), (w.x_m, w.y_m, w.yaw_rad),
        w.accel_body_mps2, w.twist, w.in_contact, b.motor_supply_current_a,
        b.battery_voltage_v, b.ina_true_current_a, tuple(d.ocp_trips for d in b.drivers),
        runner.firmware.core.state, b.motor_drive_duties(),
    )


def scenario() -> list[tuple[int, Any]]:
    """(board ms, action on a runner) pairs; run between them 1 ms at a time."""
    def drive(vx: float) -> Any:
        return lambda r: r.firmware.cmd_vel_callback("test", vx, 0.0, 0.0)

    return [
        (400, drive(0.5)), (450, drive(0.5)), (800, drive(0.0)),  # drive, then stop
        (3000, lambda r: r.board.set_obstacle_distance(0.05)),   # a wall close ahead
        (3010, drive(0.3)), (3200, drive(0.3)), (3400, drive(0.3)),
        (6000, lambda r: r.board.jam_motor(1)), (6010, drive(0.4)),
        (7000, lambda r: r.board.inject_current(1.5)), (8000, lambda r: None),
    ]


def run(skip: bool, monkeypatch: pytest.MonkeyPatch) -> tuple[list[tuple[Any, ...]], int]:
    runner = SimRunner()
    skipped = 0
    real = SimBoard._at_rest

    def counted(self: SimBoard) -> bool:
        nonlocal skipped
        rest = skip and real(self)
        skipped += rest
        return rest

    with monkeypatch.context() as m:
        m.setattr(SimBoard, "_at_rest", counted)
        runner.boot()
        trace: list[tuple[Any, ...]] = []
        for until_ms, action in scenario():
            while runner.clock.now_us() < until_ms * 1000:
                runner.run_for_us(1000)
                trace.append(snapshot(runner))
            action(runner)
    return trace, skipped


def test_skipping_steps_at_rest_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    always, none_skipped = run(False, monkeypatch)
    skipping, skipped = run(True, monkeypatch)
    assert none_skipped == 0
    assert skipped > 2000, f"only {skipped} of 8000 ticks found the board at rest"
    for a, b in zip(always, skipping, strict=True):
        assert a == b, f"diverged at t={a[0]} us"


def test_a_board_that_moves_is_not_at_rest() -> None:
    runner = SimRunner()
    runner.boot()
    runner.run_for_ms(400)
    assert runner.board._at_rest()
    runner.firmware.cmd_vel_callback("test", 0.5, 0.0, 0.0)
    runner.run_for_ms(20)
    assert not runner.board._at_rest()
    assert runner.board.motors[0].speed_radps > 0


def test_world_is_still_only_with_nothing_left_to_settle() -> None:
    w = World()
    assert w.still()
    w.set_obstacle_distance(0.5)
    assert w.still()  # a wall ahead, not touched
    w.step(0.001, WheelSpeeds(10.0, 10.0, 10.0, 10.0))
    assert not w.still()  # moving
    w.step(0.001, WheelSpeeds(0.0, 0.0, 0.0, 0.0))
    assert not w.still()  # stopped this step: its deceleration is still what the IMU reads
    w.step(0.001, WheelSpeeds(0.0, 0.0, 0.0, 0.0))
    assert w.still()
    w.set_obstacle_distance(0.0)
    assert not w.still()  # touching the wall: each step pushes the base back out
    w.set_obstacle_distance(0.5)
    w.in_contact = True  # as after a push back out that rounded to just clear of the wall
    assert not w.still()  # the next step clears the flag
