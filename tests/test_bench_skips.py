"""``rig bench``'s end of run: every skip listed with its reason, a run with more than 10%
skipped refused unless --allow-skips, failures always refused (run_bench faked)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from rig.commands import bench as bench_cmd
from rig.report.render import RequirementRow, RunSummary


def _run(tmp_path: Path, passed: int, skipped: int, failed: int = 0) -> bench_cmd.BenchRun:
    records: list[dict[str, Any]] = (
        [{"nodeid": f"suites/test_a.py::test_p{i}", "outcome": "passed", "reqs": ["SAFE-CLAMP"]}
         for i in range(passed)]
        + [{"nodeid": f"suites/test_a.py::test_s{i}", "outcome": "skipped", "reqs": ["SAFE-CLAMP"],
            "skip_reason": f"Skipped: needs 'ground_truth' ({i})"} for i in range(skipped)]
        + [{"nodeid": f"suites/test_a.py::test_f{i}", "outcome": "failed", "reqs": ["SAFE-CLAMP"]}
           for i in range(failed)]
    )
    counts: dict[str, int] = {}
    for r in records:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    verdict = "FAIL" if failed else ("PARTIAL" if skipped else "PASS")
    rows = [RequirementRow("SAFE-CLAMP", "clamp", verdict, records, [])]
    return bench_cmd.BenchRun(tmp_path, RunSummary("r1", {}, rows, records, counts, 1.0), 1.0, 0)


@pytest.mark.parametrize(("passed", "skipped", "failed", "args", "code", "said"), [
    (10, 1, 0, [], 0, "only partly proven"),  # 9% skipped: passes, says it
    (8, 2, 0, [], 1, "20% of the suite tests skipped (more than 10%)"),
    (8, 2, 0, ["--allow-skips"], 0, "accepted: --allow-skips"),
    (8, 0, 1, ["--allow-skips"], 1, "failed tests: 1"),
])
def test_skips_are_listed_and_too_many_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, passed: int, skipped: int, failed: int,
    args: list[str], code: int, said: str,
) -> None:
    run = _run(tmp_path, passed, skipped, failed)
    monkeypatch.setattr(bench_cmd, "run_bench", lambda *a, **k: run)
    result = CliRunner().invoke(bench_cmd.bench, ["--target", "emu", *args])
    # a UserError is the rig CLI's one-line error (rig.cli prints it and exits 1)
    out = result.output + (str(result.exception) if result.exception else "")
    assert result.exit_code == code, out
    assert said in out.replace("\n", " ")
    for i in range(skipped):
        assert f"suites/test_a.py::test_s{i}: Skipped: needs 'ground_truth' ({i})" in out


def test_a_board_target_needs_credentials(tmp_path: Path) -> None:
    result = CliRunner().invoke(bench_cmd.bench, ["--target", "board:uart=/dev/null,host=h"])
    assert result.exit_code != 0 and "--credentials FILE" in str(result.exception)


def test_a_k_selection_leaves_rules_not_run_without_failing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    records = [{"nodeid": "suites/test_a.py::test_p", "outcome": "passed", "reqs": ["SAFE-CLAMP"]}]
    rows = [RequirementRow("SAFE-CLAMP", "clamp", "PASS", records, []),
            RequirementRow("SAFE-ESTOP", "estop", "NOT RUN", [], [])]
    run = bench_cmd.BenchRun(tmp_path, RunSummary("r1", {"board_time_s": 12.5}, rows, records,
                                                  {"passed": 1}, 3.0), 3.0, 0)
    asked: list[bool] = []

    def fake(*a: Any, require_all: bool = True, **k: Any) -> bench_cmd.BenchRun:
        asked.append(require_all)
        return run

    monkeypatch.setattr(bench_cmd, "run_bench", fake)
    selected = CliRunner().invoke(bench_cmd.bench, ["--target", "emu", "-k", "clamp"])
    assert selected.exit_code == 0, selected.output
    assert "not run by -k 'clamp': SAFE-ESTOP" in selected.output
    # the real-clock wall time beside the stepped run's simulated board time
    assert "wall time 3.0 s (real clock); simulated board time 12.5 s" in selected.output
    full = CliRunner().invoke(bench_cmd.bench, ["--target", "emu"])
    assert full.exit_code != 0 and "SAFE-ESTOP" in str(full.exception)
    assert asked == [False, True]  # --require-all only for the full run


def test_the_report_names_each_skips_missing_capability() -> None:
    from rig.report.render import skipped_for_capability

    records = [
        {"nodeid": "a", "outcome": "skipped",
         "skip_reason": "Skipped: needs 'ground_truth', 'fault:uart': the board target lacks them"},
        {"nodeid": "b", "outcome": "skipped",
         "skip_reason": "Skipped: needs an emulator the plugin starts (--rig-target emu): why"},
        {"nodeid": "c", "outcome": "passed"},
    ]
    assert skipped_for_capability(records) == {
        "a": ["ground_truth", "fault:uart"],
        "b": ["an emulator the plugin starts (--rig-target emu)"]}
