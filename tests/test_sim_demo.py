"""`rig sim-demo` through click's CliRunner on the stepped clock: the scenario passes its own
checks, prints the state changes, and the E-stop latches exactly 50 ms after the last bounce."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from rig.cli import cli
from rig.commands.sim_demo import run_sim_demo


@pytest.mark.req("SAFE-ESTOP")
def test_sim_demo_stepped_runs_the_whole_scenario() -> None:
    result = CliRunner().invoke(cli, ["sim-demo", "--clock", "stepped"])
    assert result.exit_code == 0, result.output
    out = result.output
    for expected in (
        "SAFETY_SELF_TEST -> SAFETY_NORMAL",
        "cmd_vel(2, 0, 0) -> clamped",
        "SAFETY_NORMAL -> SAFETY_ESTOPPED: E-stop button pressed",
        "SAFETY_ESTOPPED -> SAFETY_RECOVERY_PENDING",
        "SAFETY_RECOVERY_PENDING -> SAFETY_NORMAL",
        "relay feedback disagrees",
        "OK     every step behaved",
    ):
        assert expected in out
    assert "FAILED" not in out


@pytest.mark.req("SAFE-CMDVEL-TIMEOUT")
def test_sim_demo_timing_is_exact_on_the_stepped_clock() -> None:
    lines: list[str] = []
    result = run_sim_demo("stepped", relay_fault=False, echo=lines.append)
    assert result.ok, result.failures
    assert result.estop_lag_ms == [50.0]
    # last command at 1.150 s: the motors stop on the 1.650 s control tick
    assert any(line.startswith("  1.650 s  MOTORS stopped") for line in lines)
    assert not any("relay feedback" in line for line in lines)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sim_demo_passes_for_other_bounce_patterns(seed: int) -> None:
    result = run_sim_demo("stepped", seed=seed, echo=lambda _line: None)
    assert result.ok, result.failures
    assert result.estop_lag_ms == [50.0]


def test_sim_demo_rejects_an_unknown_clock() -> None:
    result = CliRunner().invoke(cli, ["sim-demo", "--clock", "sundial"])
    assert result.exit_code == 2
    assert "sundial" in result.output


@pytest.mark.slow
@pytest.mark.req("SAFE-ESTOP")
def test_sim_demo_in_real_time_takes_seconds_and_latches_near_50_ms() -> None:
    import time

    started = time.monotonic()
    result = run_sim_demo("real", relay_fault=False, echo=lambda _line: None)
    elapsed = time.monotonic() - started
    assert result.ok, result.failures
    assert 4.0 <= elapsed < 15.0
    (lag_ms,) = result.estop_lag_ms
    assert 50.0 <= lag_ms < 75.0  # never early; late only by the runner's wake-up jitter
