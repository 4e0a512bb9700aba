"""A failing suite-style test against an emulator the plugin starts: the report keeps its
per-test logs (the board's events, the UART summary, the telemetry it read, the emulator's
log of that test) under the report folder and links them from the failure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rig.pytest_plugin.testlogs import log_folder_name

FAILING = '''
import pytest

@pytest.mark.req("SAFE-ESTOP")
def test_press_then_fail(board, telemetry):
    board.actions.estop_press()
    board.wait(300)
    assert telemetry.receive(timeout_s=30.0) is not None
    assert False, "deliberate failure after an E-stop"

@pytest.mark.req("SAFE-CLAMP")
def test_passes(board):
    board.wait(20)
'''


@pytest.mark.slow
def test_a_failing_test_keeps_its_logs_linked_from_the_report(tmp_path: Path) -> None:
    (tmp_path / "test_fail.py").write_text(FAILING)
    report = tmp_path / "report"
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
         "-p", "no:labgrid", "-p", "no:xdist",
         "--rootdir", str(tmp_path), "test_fail.py", "--rig-target=emu",
         f"--rig-report-dir={report}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=280)
    assert run.returncode == 1, run.stdout[-3000:] + run.stderr[-2000:]
    assert "deliberate failure after an E-stop" in run.stdout
    nodeid = "test_fail.py::test_press_then_fail"
    folder = report / "logs" / log_folder_name(nodeid)
    events = [json.loads(x) for x in (folder / "events.jsonl").read_text().splitlines()]
    assert any("ESTOP" in json.dumps(e) for e in events), events
    uart = json.loads((folder / "uart.json").read_text())
    assert set(uart) >= {"during_test", "rx_bytes_during_test", "after"}
    telemetry = [json.loads(x) for x in (folder / "telemetry.jsonl").read_text().splitlines()]
    assert len(telemetry) == 1 and "state" in telemetry[0]
    assert (folder / "emulator.log").exists()
    summary = json.loads((report / "summary.json").read_text())
    failing = next(t for t in summary["tests"] if t["nodeid"] == nodeid)
    assert failing["outcome"] == "failed"
    assert set(failing["logs"]) == {"events.jsonl", "uart.json", "telemetry.jsonl",
                                    "emulator.log"}
    passing = next(t for t in summary["tests"] if t["nodeid"].endswith("test_passes"))
    assert "events.jsonl" in passing["logs"]  # every test keeps its logs, not only failures
    html = (report / "report.html").read_text()
    failure = html[html.index("<h2>Failures</h2>"):html.index('<h2 id="tests">')]
    for name in failing["logs"]:
        assert f'href="logs/{log_folder_name(nodeid)}/{name}"' in failure
