"""Report rendering from synthetic per-worker parts: verdicts per requirement, merging of
xdist parts, the HTML (self-contained, plots inline), reports/latest."""

from __future__ import annotations

import json
from pathlib import Path

from rig.pytest_plugin.recorder import Measurement, RunPart, TestRecord, Timeline, TimelineSample
from rig.pytest_plugin.requirements import REQUIREMENTS
from rig.report import build_summary, render_run, update_latest


def _parts(run: Path) -> None:
    tl = Timeline("E-stop", "SAFE-ESTOP",
                  [TimelineSample(t, "SAFETY_NORMAL" if t < 50 else "SAFETY_ESTOPPED",
                                  0.3 if t < 50 else 0.0) for t in range(0, 100, 10)],
                  [(0.0, "press")])
    a = RunPart("gw0", {"kind": "emu", "mac": "7C:DF:A1:00:00:01"}, [
        TestRecord("suites/a.py::t1", ["SAFE-ESTOP"], "passed", 0.1,
                   measurements=[Measurement("press->estop", 50.0, 50.0, "ms", 10.0)],
                   timelines=[tl]),
        TestRecord("suites/a.py::t2", ["SAFE-CLAMP"], "failed", 0.2, longrepr="assert 1 == 2"),
    ])
    b = RunPart("gw1", {}, [TestRecord("suites/b.py::t3", ["SAFE-CLAMP", "NET-AUTH"], "passed")])
    a.write(run / "parts")
    b.write(run / "parts")


def test_verdicts_merge_workers_and_a_failure_fails_its_requirement(tmp_path: Path) -> None:
    run = tmp_path / "run1"
    _parts(run)
    s = build_summary(run)
    verdicts = {r.id: r.verdict for r in s.requirements}
    assert set(verdicts) == set(REQUIREMENTS)
    assert verdicts["SAFE-ESTOP"] == "PASS" and verdicts["NET-AUTH"] == "PASS"
    assert verdicts["SAFE-CLAMP"] == "FAIL" and verdicts["SAFE-RELAY"] == "NOT RUN"
    assert not s.ok and s.counts == {"passed": 2, "failed": 1}
    assert s.target["mac"] == "7C:DF:A1:00:00:01"


def test_html_is_self_contained_with_matrix_plots_and_failures(tmp_path: Path) -> None:
    run = tmp_path / "run2"
    _parts(run)
    render_run(run)
    html = (run / "report.html").read_text()
    assert html.count("<svg") == 1 and "assert 1 == 2" in html
    assert "press-&gt;estop: 50.0 ms (spec 50 ± 10)" in html
    assert "<script src" not in html and "<link" not in html
    doc = json.loads((run / "summary.json").read_text())
    assert doc["ok"] is False and len(doc["requirements"]) == len(REQUIREMENTS)


def test_latest_points_at_the_newest_run(tmp_path: Path) -> None:
    for name in ("r1", "r2"):
        (tmp_path / name).mkdir()
        link = update_latest(tmp_path, tmp_path / name)
    assert link.resolve() == (tmp_path / "r2").resolve()


def test_a_requirement_with_passed_and_skipped_tests_is_partial_with_the_reasons(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run3"
    RunPart("main", {}, [
        TestRecord("suites/a.py::t_pass", ["SAFE-RELAY"], "passed"),
        TestRecord("suites/a.py::t_skip", ["SAFE-RELAY"], "skipped",
                   skip_reason="emulator only: injects faults through the emulated chips"),
        TestRecord("suites/a.py::t_only_skip", ["SAFE-NFAULT"], "skipped", skip_reason="no board"),
    ]).write(run / "parts")
    s = render_run(run)
    rows = {r.id: r for r in s.requirements}
    assert rows["SAFE-RELAY"].verdict == "PARTIAL"
    assert rows["SAFE-NFAULT"].verdict == "SKIPPED"
    assert not s.ok  # a rule proven only in part is not a green run
    doc = json.loads((run / "summary.json").read_text())
    relay = next(r for r in doc["requirements"] if r["id"] == "SAFE-RELAY")
    reason = "emulator only: injects faults through the emulated chips"
    assert relay["skipped"] == [{"nodeid": "suites/a.py::t_skip", "reason": reason}]
    html = (run / "report.html").read_text()
    assert "PARTIAL" in html and "skipped t_skip: emulator only" in html


def test_the_channel_table_shows_which_channels_moved_the_motors(tmp_path: Path) -> None:
    run = tmp_path / "run-channels"
    RunPart("gw0", {}, [
        TestRecord("suites/test_channels.py::test_dtls", ["NET-DTLS"], "passed", measurements=[
            Measurement("DTLS with an unknown PSK: motors moved", 0.0, 0.0, "yes=1", 0.0,
                        "NET-DTLS")]),
        TestRecord("suites/test_channels.py::test_udp", ["NET-UDP"], "failed", measurements=[
            Measurement("plaintext UDP, option off (default): motors moved", 1.0, 0.0,
                        "yes=1", 0.0, "NET-UDP")]),
        TestRecord("suites/x.py::t", ["SAFE-CLAMP"], "passed",
                   measurements=[Measurement("rim speed", 1.0, 1.0, "m/s", 0.005)]),
    ]).write(run / "parts")
    render_run(run)
    html = (run / "report.html").read_text()
    table = html[html.index('id="channels"'):html.index("<h2>Timelines")]
    rows = table.split("<tr>")[2:]
    assert len(rows) == 2 and "rim speed" not in table
    assert "DTLS with an unknown PSK" in rows[0] and 'class="passed"><b>no</b>' in rows[0]
    # an unauthenticated path that moved the motors when it should not stands out
    assert "option off (default)" in rows[1] and 'class="failed"><b>yes</b>' in rows[1]
