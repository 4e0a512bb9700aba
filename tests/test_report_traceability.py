"""What CI and reviewers read: JUnit properties (requirement ids and every measurement) read
back from the XML, a `-k` run that reports the rules it did not run as NOT RUN and exits 0
(and fails with --require-all), provenance, spec windows and links in the HTML, and the
per-test logs of a failing test linked from its failure."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from rig.pytest_plugin.recorder import Measurement, RunPart, TestRecord, Timeline, TimelineSample
from rig.pytest_plugin.testlogs import Capture, log_folder_name
from rig.report import render_run

TESTS = '''
import pytest

@pytest.mark.req("SAFE-ESTOP")
def test_estop_delay(measure):
    m = measure("press -> estop", 52.5, 50.0, "ms", 10.0)
    assert m.within

@pytest.mark.req("SAFE-CLAMP")
def test_clamp(measure):
    measure("clamped speed", 1.0, 1.0, "m/s")
'''


def _pytest(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    (tmp / "test_rules.py").write_text(TESTS)
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                           "-p", "no:labgrid",
                           "--rootdir", str(tmp), "test_rules.py", *args], cwd=tmp,
                          capture_output=True, text=True, timeout=180)


def _properties(junit: Path) -> dict[str, list[tuple[str, str]]]:
    out = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        out[case.get("name", "")] = [(p.get("name", ""), p.get("value", ""))
                                     for p in case.iter("property")]
    return out


@pytest.mark.parametrize("family", ["xunit1", "xunit2"])
def test_junit_cases_carry_requirement_ids_and_measurements(tmp_path: Path, family: str) -> None:
    junit = tmp_path / "junit.xml"
    run = _pytest(tmp_path, f"--junitxml={junit}", "-o", f"junit_family={family}")
    assert run.returncode == 0, run.stdout + run.stderr
    props = _properties(junit)
    assert props["test_estop_delay"] == [
        ("req", "SAFE-ESTOP"),
        ("measurement.1.name", "press -> estop"), ("measurement.1.value", "52.5"),
        ("measurement.1.unit", "ms"), ("measurement.1.spec", "50.0"),
        ("measurement.1.tolerance", "10.0"), ("measurement.1.req", "SAFE-ESTOP"),
        ("measurement.1.within", "true"),
    ]
    # no tolerance: none written (not "None"), and no within verdict
    clamp = dict(props["test_clamp"])
    assert clamp["measurement.1.spec"] == "1.0" and "measurement.1.tolerance" not in clamp
    assert "measurement.1.within" not in clamp


def test_a_k_run_reports_not_run_and_exits_0(tmp_path: Path) -> None:
    report = tmp_path / "report"
    run = _pytest(tmp_path, "-k", "estop", f"--rig-report-dir={report}")
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((report / "summary.json").read_text())
    verdicts = {r["id"]: r["verdict"] for r in summary["requirements"]}
    assert verdicts["SAFE-ESTOP"] == "PASS" and verdicts["SAFE-CLAMP"] == "NOT RUN"
    assert summary["ok"] is True and summary["require_all"] is False
    assert "SAFE-CLAMP" in summary["not_run"] and "SAFE-ESTOP" not in summary["not_run"]
    html = (report / "report.html").read_text()
    assert "Verdict: <b class=\"PASS\">PASS</b>" in html
    assert "a partial run: these do not fail the verdict" in html


def test_require_all_turns_not_run_into_a_failure(tmp_path: Path) -> None:
    report = tmp_path / "report"
    run = _pytest(tmp_path, "-k", "estop", f"--rig-report-dir={report}", "--require-all")
    assert run.returncode == 1, run.stdout + run.stderr
    summary = json.loads((report / "summary.json").read_text())
    assert summary["ok"] is False and summary["require_all"] is True


def test_report_carries_provenance_and_one_wall_time(tmp_path: Path) -> None:
    report = tmp_path / "report"
    run = _pytest(tmp_path, f"--rig-report-dir={report}")
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((report / "summary.json").read_text())
    prov = summary["provenance"]
    assert prov["rig_version"] and prov["tools"]["pytest"] and prov["tools"]["python"]
    assert prov["command_line"][0] == "pytest" and "test_rules.py" in prov["command_line"]
    # tmp_path is no git checkout: unknown, never a guess
    assert prov["git"] == {"commit": None, "dirty": None}
    assert isinstance(summary["wall_time_s"], float) and summary["wall_time_s"] > 0
    html = (report / "report.html").read_text()
    assert "unknown (not a git checkout)" in html and "test_rules.py" in html
    assert html.count("wall time") == 1


def test_provenance_names_the_commit_and_a_dirty_checkout(tmp_path: Path) -> None:
    from rig.report.provenance import git_state

    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c",
                        "user.email=t@example.invalid", *args], check=True,
                       capture_output=True)

    git("init", "-q")
    (tmp_path / "f").write_text("1")
    git("add", "f")
    git("commit", "-qm", "c")
    clean = git_state(tmp_path)
    assert clean["dirty"] is False and len(clean["commit"]) == 40
    (tmp_path / "f").write_text("2")
    assert git_state(tmp_path) == {"commit": clean["commit"], "dirty": True}


def _failing_run(run: Path) -> None:
    tl = Timeline("E-stop", "SAFE-ESTOP",
                  [TimelineSample(t, "SAFETY_NORMAL" if t < 150 else "SAFETY_ESTOPPED",
                                  0.3 if t < 150 else 0.0) for t in range(0, 300, 10)],
                  [(100.0, "press")])
    logs = {"events.jsonl": "logs/suites_a.py__t1/events.jsonl",
            "emulator.log": "logs/suites_a.py__t1/emulator.log"}
    RunPart("main", {"kind": "emu"}, [
        TestRecord("suites/a.py::t1", ["SAFE-ESTOP"], "failed", 0.1, longrepr="assert 90 <= 60",
                   measurements=[Measurement("press->estop", 90.0, 50.0, "ms", 10.0)],
                   timelines=[tl], logs=logs),
    ]).write(run / "parts")


def test_a_failing_test_links_its_logs_timeline_and_rule(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _failing_run(run)
    summary = render_run(run)
    assert not summary.ok
    html = (run / "report.html").read_text()
    failure = html[html.index("<h2>Failures</h2>"):html.index("<h2 id=\"tests\">")]
    assert 'href="logs/suites_a.py__t1/events.jsonl"' in failure
    assert 'href="logs/suites_a.py__t1/emulator.log"' in failure
    # requirement -> test -> timeline / failure, each an anchor that exists
    for link in ('href="#req-SAFE-ESTOP"', 'href="#test-', 'href="#plot-', 'href="#fail-'):
        assert link in html, link
        target = link.removeprefix('href="#').rstrip('"')
        assert f'id="{target}' in html, target
    # the spec window (50 +- 10 ms after the press at 100 ms) is drawn and named
    assert "spec window 140–160 ms" in html


def test_spec_window_is_measured_from_the_first_mark() -> None:
    from rig.report.render import spec_window

    tl = {"marks": [[200.0, "stall"], [900.0, "x"]]}
    assert spec_window(tl, 1000.0, 10.0) == (1190.0, 1210.0)
    assert spec_window({"marks": []}, 1000.0, 10.0) is None
    assert spec_window(tl, None, None) is None


class _Actions:
    def __init__(self) -> None:
        self.log: list[dict[str, Any]] = [{"seq": 1, "kind": "boot"}]
        self.uart = {"frames_in": 10, "crc_errors": 0}

    def events(self, since: int = 0) -> list[dict[str, Any]]:
        return [e for e in self.log if e["seq"] > since]

    def counters(self) -> dict[str, Any]:
        return {"uart": dict(self.uart), "uart_rx_bytes": self.uart["frames_in"] * 8,
                "boots": 1}


class _Target:
    is_emulator = True

    def __init__(self) -> None:
        self.actions = _Actions()


class _Listener:
    def __init__(self) -> None:
        self.queue: list[Any] = []

    def receive(self, timeout_s: float = 1.0) -> Any:
        return self.queue.pop(0) if self.queue else None


def test_capture_keeps_only_what_happened_during_the_test(tmp_path: Path) -> None:
    from rig.links.control_codec import Telemetry

    target, listener = _Target(), _Listener()
    emu_log = tmp_path / "emulator.log"
    emu_log.write_text("before the test\n")
    cap = Capture.start(target, listener, emu_log)
    target.actions.log.append({"seq": 2, "kind": "estop"})
    target.actions.uart["frames_in"] = 15
    with emu_log.open("a") as f:
        f.write("during the test\n")
    fields: dict[str, Any] = {f.name: 0 for f in dataclasses.fields(Telemetry)}
    fields.update(state="SAFETY_NORMAL", reason="", flags=0, motor_duty=(0, 0, 0, 0),
                  wheel_radps=(0, 0, 0, 0), authority_holder="", wifi_ssid="",
                  wifi_state="WIFI_UNKNOWN", wifi_rssi_dbm=None)
    listener.queue.append(Telemetry(**fields))
    assert listener.receive() is not None and listener.receive() is None
    written = cap.stop(tmp_path / "report", "suites/a.py::t[1]")
    folder = tmp_path / "report" / "logs" / log_folder_name("suites/a.py::t[1]")
    assert set(written) == {"events.jsonl", "uart.json", "telemetry.jsonl", "emulator.log"}
    assert all((tmp_path / "report" / p).exists() for p in written.values())
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    assert events == [{"seq": 2, "kind": "estop"}]
    uart = json.loads((folder / "uart.json").read_text())
    assert uart["during_test"]["frames_in"] == 5 and uart["rx_bytes_during_test"] == 40
    assert (folder / "emulator.log").read_text() == "during the test\n"
    assert len((folder / "telemetry.jsonl").read_text().splitlines()) == 1
    # the listener is itself again after the test
    listener.queue.append(object())
    cap.telemetry.clear()
    listener.receive()
    assert cap.telemetry == []


def test_log_folder_names_are_safe_and_distinct() -> None:
    a, b = log_folder_name("suites/a.py::t[x/y]"), log_folder_name("suites/a.py::t[x]")
    assert "/" not in a and ".." not in a.replace("...", "") and a != b
    long = log_folder_name("suites/a.py::t[" + "x" * 400 + "]")
    assert len(long) <= 160


def test_the_window_follows_the_tests_own_spec_before_the_catalogues() -> None:
    from rig.report.render import RequirementRow, timing_spec

    rows = {"SAFE-ESTOP": RequirementRow("SAFE-ESTOP", "r", "PASS", spec=50.0, tolerance=10.0,
                                         unit="ms"),
            "SAFE-RELAY": RequirementRow("SAFE-RELAY", "r", "PASS")}
    own = {"measurements": [{"name": "x", "value": 3.0, "spec": 0.0, "tolerance": 10.0,
                             "unit": "ms", "req": "SAFE-ESTOP"}]}
    assert timing_spec(own, {"req": "SAFE-ESTOP"}, rows) == (0.0, 10.0)
    assert timing_spec({"measurements": []}, {"req": "SAFE-ESTOP"}, rows) == (50.0, 10.0)
    assert timing_spec({"measurements": []}, {"req": "SAFE-RELAY"}, rows) == (None, None)
