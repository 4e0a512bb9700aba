"""SAFE-CLAMP on the pure clamp and on the core: twist scaling, the limit checks, persistence."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from safety_fakes import Rig

from firmware_ref.motion.drive import motor_mecanum_drive
from firmware_ref.motion.mecanum import Twist2D, inverse_kinematics, wheel_rim_speed_mps
from firmware_ref.safety import (
    CmdVelResult,
    SafetyState,
    SpeedLimitAboveCapError,
    SpeedLimitError,
    max_rim_speed_mps,
    safety_clamp_speed,
    validate_speed_limit,
)
from firmware_ref.settings import PersistedSettings

pytestmark = pytest.mark.req("SAFE-CLAMP")

any_float = st.floats(allow_nan=True, allow_infinity=True)
limits = st.floats(min_value=0.001, max_value=1.2)


def _rim(twist: Twist2D) -> float:
    return max(abs(wheel_rim_speed_mps(w)) for w in inverse_kinematics(*twist))


def test_command_under_the_limit_passes_unchanged() -> None:
    r = safety_clamp_speed(0.3, -0.2, 0.5, 1.0)
    assert r.twist == Twist2D(0.3, -0.2, 0.5)
    assert not r.clamped and not r.invalid


def test_twist_is_scaled_as_a_whole_keeping_direction() -> None:
    r = safety_clamp_speed(2.0, 1.0, 0.0, 1.0)
    assert r.clamped
    assert r.twist.vx_mps == pytest.approx(2.0 / 3.0)
    assert r.twist.vy_mps == pytest.approx(1.0 / 3.0)
    # the diagonal wheels (FR, RL) run at vx + vy: exactly the limit
    assert _rim(r.twist) == pytest.approx(1.0)


def test_rim_formula_is_the_fastest_wheel() -> None:
    t = Twist2D(0.4, -0.3, 1.7)
    assert max_rim_speed_mps(t) == pytest.approx(_rim(t))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_component_is_a_stop(bad: float) -> None:
    for args in ((bad, 0.1, 0.1), (0.1, bad, 0.1), (0.1, 0.1, bad)):
        r = safety_clamp_speed(*args, 1.0)
        assert r.invalid and r.twist == Twist2D(0.0, 0.0, 0.0)


def test_huge_finite_components_do_not_overflow() -> None:
    r = safety_clamp_speed(1e308, -1e308, 1e308, 1.0)
    assert all(math.isfinite(v) for v in r.twist)
    assert max_rim_speed_mps(r.twist) <= 1.0
    assert r.twist.vx_mps > 0 > r.twist.vy_mps  # direction kept


@given(any_float, any_float, any_float, limits)
def test_clamped_twist_never_exceeds_the_limit(vx: float, vy: float, wz: float, lim: float) -> None:
    r = safety_clamp_speed(vx, vy, wz, lim)
    assert all(math.isfinite(v) for v in r.twist)
    assert max_rim_speed_mps(r.twist) <= lim
    assert math.hypot(r.twist.vx_mps, r.twist.vy_mps) <= lim * (1 + 1e-12)
    duties = motor_mecanum_drive(r.twist, 1.5)
    assert all(abs(d) <= 1.0 for d in duties)
    assert all(abs(d) * 1.5 <= lim * (1 + 1e-9) for d in duties)


def test_duties_scale_down_together_when_a_wheel_would_saturate() -> None:
    d = motor_mecanum_drive(Twist2D(1.0, 1.0, 0.0), max_rim_speed_mps=1.5)
    assert max(abs(x) for x in d) == 1.0
    assert d.fl == pytest.approx(0.0) and d.fr == pytest.approx(1.0)


@pytest.mark.parametrize("value", [1.2000001, 1.3, 5.0, 1e9])
def test_limit_above_the_hard_cap_is_refused_with_a_message(value: float) -> None:
    with pytest.raises(SpeedLimitAboveCapError, match=r"above the 1.2 m/s hard cap"):
        validate_speed_limit(value)


@pytest.mark.parametrize(
    "value", [0.0, -0.5, 0.0004, -1.8e305, -1e308, math.nan, math.inf, -math.inf]
)
def test_non_positive_tiny_or_non_finite_limit_is_refused(value: float) -> None:
    with pytest.raises(SpeedLimitError):
        validate_speed_limit(value)


def test_limit_is_rounded_to_the_nearest_nvs_step() -> None:
    assert validate_speed_limit(1.2) == pytest.approx(1.2)
    assert validate_speed_limit(0.5559) == 0.556
    assert validate_speed_limit(0.5554) == 0.555


def test_core_refuses_cap_and_keeps_limit_and_nvs_unchanged() -> None:
    rig = Rig()
    rig.run_ms(200)
    with pytest.raises(SpeedLimitAboveCapError) as err:
        rig.core.safety_set_speed_limit(1.25)
    assert "choose a value up to 1.2 m/s" in str(err.value)
    assert rig.core.safety_get_speed_limit() == 1.0
    assert rig.store.settings.speed_limit_mps == 1.0


def test_core_limit_is_persisted_and_restored_at_boot() -> None:
    rig = Rig()
    rig.run_ms(200)
    assert rig.core.safety_set_speed_limit(0.5) == pytest.approx(0.5)
    assert rig.store.settings.speed_limit_mps == pytest.approx(0.5)
    rebooted = Rig(store=rig.store)
    assert rebooted.core.safety_get_speed_limit() == pytest.approx(0.5)


def test_corrupt_persisted_limit_falls_back_to_default_and_says_so() -> None:
    rig = Rig(settings=PersistedSettings(speed_limit_mps=7.0))
    assert rig.core.safety_get_speed_limit() == 1.0
    assert rig.core.status().speed_limit_restore_rejected


def test_core_clamps_every_command_to_the_limit() -> None:
    rig = Rig()
    rig.run_ms(200)
    rig.core.safety_set_speed_limit(0.6)
    assert rig.core.cmd_vel_callback("test", 3.0, 0.0, 0.0) is CmdVelResult.CLAMPED
    assert rig.core.applied_twist.vx_mps == pytest.approx(0.6)
    assert rig.core.cmd_vel_callback("test", 0.2, 0.1, 0.0) is CmdVelResult.ACCEPTED
    assert rig.core.counters.cmd_clamped == 1 and rig.core.counters.cmd_accepted == 1


def test_core_non_finite_command_stops_a_moving_robot_and_is_counted() -> None:
    rig = Rig()
    rig.run_ms(200)
    rig.core.cmd_vel_callback("test", 0.5, 0.0, 0.0)
    assert rig.outputs.moving
    assert rig.core.cmd_vel_callback("test", math.nan, 0.0, 0.0) is CmdVelResult.INVALID
    assert not rig.outputs.moving
    rig.run_ms(100)
    assert not rig.outputs.moving  # the stop holds; the old command does not come back
    assert rig.core.counters.cmd_invalid == 1
    assert rig.core.state is SafetyState.SAFETY_NORMAL


def test_flash_failure_while_persisting_refuses_the_change() -> None:
    class BrokenStore:
        def __init__(self) -> None:
            self.inner = Rig(boot=False).store

        def load(self) -> PersistedSettings:
            return self.inner.load()

        def save_speed_limit(self, speed_limit_mps: float) -> None:
            raise OSError(5, "flash write failed")

        def save_relay_faults(self, count: int, latched: bool) -> None:
            self.inner.save_relay_faults(count, latched)

        def save_wifi(self, ssid: str, password: str) -> None:
            self.inner.save_wifi(ssid, password)

    rig = Rig(store=BrokenStore())  # type: ignore[arg-type]
    with pytest.raises(SpeedLimitError, match="limit unchanged"):
        rig.core.safety_set_speed_limit(0.4)
    assert rig.core.safety_get_speed_limit() == 1.0
