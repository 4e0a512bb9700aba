"""The suites' mutation check (scripts/mutation_check.py) without running it: its table still
matches the code, every requirement id has two mutations one of them logic, and only a
failing test tagged with the mutated rule counts as a catch."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

from rig.pytest_plugin.requirements import REQUIREMENTS

ROOT = Path(__file__).resolve().parents[1]


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("mutation_check",
                                                  ROOT / "scripts" / "mutation_check.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


mc = _load()


def test_every_old_text_is_in_the_code_exactly_once() -> None:
    mc.check_table(ROOT)  # raises TableError naming each entry that no longer matches


def test_every_requirement_has_two_mutations_one_of_them_logic_and_timings_both_ways() -> None:
    for rid in REQUIREMENTS:
        kinds = [m.kind for m in mc.MUTATIONS if m.rule == rid]
        assert len(kinds) >= 2 and "logic" in kinds, (rid, kinds)
    for rid in ("SAFE-ESTOP", "SAFE-RECOVERY", "SAFE-CMDVEL-TIMEOUT", "SAFE-WATCHDOG",
                "SAFE-NFAULT", "NET-AUTH"):
        kinds = {m.kind for m in mc.MUTATIONS if m.rule == rid}
        assert {"shorter", "longer"} <= kinds, (rid, kinds)


def test_a_refactor_that_moves_the_text_fails_loudly(tmp_path: Path) -> None:
    m = mc.MUTATIONS[0]
    (tmp_path / m.path).parent.mkdir(parents=True)
    (tmp_path / m.path).write_text(m.old + "\n" + m.old)  # twice: ambiguous
    with pytest.raises(mc.TableError, match="found 2 times"):
        mc.check_table(tmp_path)


def test_only_a_failing_test_tagged_with_the_rule_catches_it() -> None:
    m = next(x for x in mc.MUTATIONS if x.rule == "SAFE-ESTOP")
    tagged = "suites/test_estop_recovery.py::test_press"
    other = "suites/test_clamp.py::test_clamp"
    assert mc.judge(m, [(tagged, "failed", {"SAFE-ESTOP"})], 1).caught
    assert not mc.judge(m, [(tagged, "error", {"SAFE-ESTOP"})], 1).caught  # no emulator
    assert not mc.judge(m, [(other, "failed", {"SAFE-CLAMP"})], 1).caught
    assert not mc.judge(m, [(tagged, "passed", {"SAFE-ESTOP"})], 0).caught
    assert not mc.judge(m, [(tagged, "failed", {"SAFE-ESTOP"})], None).caught  # timed out
    assert "TIMEOUT" in mc.describe(mc.judge(m, [], None, 300.0))


def test_junit_results_read_outcomes_and_req_properties(tmp_path: Path) -> None:
    junit = tmp_path / "j.xml"
    junit.write_text(
        '<testsuites><testsuite>'
        '<testcase classname="suites.a" name="t1"><properties>'
        '<property name="req" value="SAFE-ESTOP"/><property name="req" value="NET-UDP"/>'
        '</properties><failure message="x"/></testcase>'
        '<testcase classname="suites.a" name="t2"><error message="boom"/></testcase>'
        '<testcase classname="suites.a" name="t3"/>'
        '</testsuite></testsuites>'
    )
    assert mc.junit_results(junit) == [
        ("suites.a::t1", "failed", {"SAFE-ESTOP", "NET-UDP"}),
        ("suites.a::t2", "error", set()),
        ("suites.a::t3", "passed", set()),
    ]
