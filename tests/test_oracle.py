"""The oracle (rig/oracle): the comparator's tolerances and requirement ids, the scenario
generator finding mutations of the firmware port nobody wrote a test for, the shrunk pytest
file it writes, and the `rig scenarios --json` contract."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from rig.cli import cli
from rig.oracle.compare import compare
from rig.oracle.generate import run_scenarios, write_test
from rig.oracle.model import Observation, Step, StepError, load_config, run_reference
from rig.oracle.targets import ScenarioTargetError, WorkerTarget, open_target

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config()


def _mutation_check() -> Any:
    spec = importlib.util.spec_from_file_location("mutation_check",
                                                  ROOT / "scripts" / "mutation_check.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation_check"] = module
    spec.loader.exec_module(module)
    return module


def _obs(transitions: list[tuple[int, str, str, str]]) -> Observation:
    return Observation(transitions=transitions, motors=[(0, (0.0, 0.0, 0.0, 0.0))])


BOOT = (0, "SAFETY_ESTOPPED", "SAFETY_SELF_TEST", "boot")
PRESS = "E-stop button pressed"


def test_a_transition_later_than_the_catalogue_tolerance_diverges_naming_its_requirement() -> None:
    steps: list[Step] = [{"op": "press"}, {"op": "wait", "ms": 100.0}]
    shadow = _obs([BOOT, (50_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED", PRESS)])
    within = _obs([BOOT, (60_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED", PRESS)])
    late = _obs([BOOT, (61_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED", PRESS)])
    assert compare(shadow, within, steps, CONFIG) is None  # SAFE-ESTOP's 10 ms tolerance
    divergence = compare(shadow, late, steps, CONFIG)
    assert divergence is not None
    assert divergence.requirements == ["SAFE-ESTOP"]
    assert divergence.t_us == 50_000
    text = divergence.side_by_side()
    assert "ESTOPPED (E-stop button pressed)" in text and "target" in text


def test_a_missing_transition_and_a_different_reply_diverge() -> None:
    steps: list[Step] = [{"op": "press"}, {"op": "wait", "ms": 100.0}]
    shadow = _obs([BOOT, (50_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED", PRESS)])
    divergence = compare(shadow, _obs([BOOT]), steps, CONFIG)
    assert divergence is not None and "target never made transition #1" in divergence.summary
    a = Observation(replies=[(0, 0, "ACCEPTED", "SAFETY_NORMAL", 1.0, True)])
    b = Observation(replies=[(0, 0, "CLAMPED", "SAFETY_NORMAL", 1.0, True)])
    reply = compare(a, b, [{"op": "cmd", "vx": 2.0, "vy": 0.0, "wz": 0.0}], CONFIG)
    assert reply is not None and reply.requirements == ["SAFE-CLAMP"]
    stopped = Observation(replies=[(1, 0, "ESTOPPED", "SAFETY_ESTOPPED", 1.0, True)],
                          transitions=[(0, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED",
                                        "software stop requested")])
    driven = Observation(replies=[(1, 0, "ACCEPTED", "SAFETY_ESTOPPED", 1.0, True)],
                         transitions=stopped.transitions)
    refused = compare(stopped, driven, [{"op": "soft_stop"}, {"op": "cmd"}], CONFIG)
    assert refused is not None and refused.requirements[0] == "SAFE-ESTOP"


def test_the_reference_is_deterministic_and_refuses_bad_steps() -> None:
    steps = [{"op": "wait", "ms": 150.0}, {"op": "cmd", "who": "A", "vx": 2.0, "vy": 0.0,
                                           "wz": 0.0}, {"op": "wait", "ms": 600.0}]
    first, second = run_reference(steps, CONFIG), run_reference(steps, CONFIG)
    assert first == second
    assert first.replies[0][2] == "CLAMPED"  # 2 m/s is above the 1.0 m/s default limit
    assert any(any(d) for _, d in first.motors) and not any(first.motors[-1][1])  # timed out
    with pytest.raises(StepError, match="unknown step op 'jump'"):
        run_reference([{"op": "jump"}], CONFIG)
    with pytest.raises(StepError, match="ms"):
        run_reference([{"op": "wait", "ms": -1}], CONFIG)


def test_a_worker_reports_a_bad_step_in_one_line_and_a_board_target_is_refused() -> None:
    target = WorkerTarget()
    try:
        with pytest.raises(ScenarioTargetError, match="unknown step op"):
            target.run([{"op": "jump"}])
        assert target.run([{"op": "wait", "ms": 10.0}]).end_us == 10_000  # still serving
    finally:
        target.close()
    with pytest.raises(ScenarioTargetError, match="stepped clock"):
        open_target("board:host=10.0.0.2")


@pytest.mark.timeout(600)
def test_scenarios_json_contract_on_the_healthy_emulator(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["scenarios", "--count", "3", "--seed", "7", "--json",
                                      "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["scenarios"] == 3 and data["seed"] == 7 and data["divergences"] == []
    assert data["steps"] >= 3
    assert not list(tmp_path.iterdir())


# Mutations the generator must keep finding within 20 scenarios (seed 0); the full table
# over every mutation is scripts/oracle_mutations.py (docs/oracle.md).
FAST_MUTATIONS = ("debounce 80 ms", "debounce 4 cycles")


@pytest.mark.slow
@pytest.mark.timeout(900)  # 184 s measured on a shared 2-core runner at load 14
@pytest.mark.parametrize("name", FAST_MUTATIONS)
def test_the_generator_finds_a_mutation_and_writes_a_test_that_fails_on_it(
        name: str, tmp_path: Path) -> None:
    mc = _mutation_check()
    (mutation,) = [m for m in mc.MUTATIONS if m.name == name]
    slot = mc.Slot(tmp_path / "slot")
    slot.apply(mutation)
    target = WorkerTarget(slot.folder)
    try:
        result = run_scenarios(target, CONFIG, count=20, seed=0, shrink_attempts=15)
    finally:
        target.close()
    assert result.found, f"no divergence in {result.scenarios} scenarios for {name}"
    found = result.found[0]
    assert found.divergence.requirement == mutation.rule
    assert len(found.steps) <= 4  # shrunk
    path = write_test(found, 0, CONFIG, tmp_path / "out", 0)

    def pytest_on(tree: Path) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        # outside the checkout no pyproject applies: labgrid's pytest plugin would skip the
        # written test for want of --lg-env (a skip exits 0), so it is kept off
        return subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
             "-p", "no:labgrid", str(path)],
            cwd=tree, env=env, capture_output=True, text=True, timeout=300)

    healthy = pytest_on(ROOT)
    assert healthy.returncode == 0 and "1 passed" in healthy.stdout, healthy.stdout[-2000:]
    broken = pytest_on(slot.folder)
    assert broken.returncode == 1, broken.stdout[-2000:]
    assert "first divergence" in broken.stdout
