"""The dress rehearsal: every HIL suite through ``rig bench --target <board_target>
--credentials FILE`` against ``rig emulate --as-board`` provisioned by the real
``provision-keys --operator alice --operator bob``: the board's own channels and a bench host,
the real clock, nothing of the simulation. What runs must pass; what cannot run on a bench
must skip naming what the bench lacks, and a run that skips this much must not pass quietly."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
READY_DEADLINE_S = 60.0  # generous: a busy 2-core runner


@pytest.fixture
def as_board(tmp_path: Path) -> Iterator[tuple[dict[str, Any], Path]]:
    ready = tmp_path / "ready.json"
    with ready.open("w") as out, (tmp_path / "emu.log").open("w") as err:
        proc = subprocess.Popen([str(BIN / "rig"), "emulate", "--state-dir", str(tmp_path / "bot"),
                                 "--port-base", "0", "--as-board"], stdout=out, stderr=err)
    try:
        deadline = time.monotonic() + READY_DEADLINE_S
        while not ready.read_text().strip():
            assert proc.poll() is None, (tmp_path / "emu.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "rig emulate --as-board printed no ready line"
            time.sleep(0.1)
        info = json.loads(ready.read_text().splitlines()[0])
        creds = tmp_path / "creds.json"
        prov = subprocess.run(
            [str(BIN / "provision-keys"), "--port", info["rom"], "--credentials-out", str(creds),
             "--force", "--host", "127.0.0.1", "--dtls-port", str(info["dtls_port"]),
             "--operator", "alice", "--operator", "bob", "-q"],
            capture_output=True, text=True, timeout=180,
        )
        assert prov.returncode == 0, prov.stderr[-2000:]
        yield info, creds
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


@pytest.mark.slow
def test_every_suite_against_the_as_board_emulator(as_board: tuple[dict[str, Any], Path],
                                                   tmp_path: Path) -> None:
    info, creds = as_board
    reports = tmp_path / "reports"
    run = subprocess.run(
        [str(BIN / "rig"), "bench", "--target", info["board_target"], "--credentials",
         str(creds), "--reports", str(reports), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    out = run.stdout + run.stderr
    summary = json.loads((reports / "latest" / "summary.json").read_text())
    records = summary["tests"]
    failed = [r["nodeid"] for r in records if r["outcome"] in ("failed", "error")]
    assert not failed, out[-4000:]
    ran = [r for r in records if r["outcome"] == "passed"]
    skipped = [r for r in records if r["outcome"] == "skipped"]
    assert ran, out[-2000:]
    # the board-observable tests run here: the DTLS handshake, cipher and identity checks,
    # the telemetry rate on the board's own clock, the micro-ROS graph
    passed = {r["nodeid"].split("::")[-1].split("[")[0] for r in ran}
    assert {"test_dtls_handshake_uses_aes_gcm_and_carries_requests",
            "test_telemetry_arrives_on_the_telemetry_port_at_20_hz",
            "test_uros_graph_has_sensor_topics_cmd_vel_and_safety_services"} <= passed
    # ... and the rules read at the motors by the duty meter and timed on the wall clock
    assert {"test_dtls_velocity_above_limit_is_clamped_to_it",
            "test_button_press_estops_after_the_debounce_and_stops_motors",
            "test_no_confirm_within_10_s_falls_back_to_estopped",
            "test_dtls_without_credentials_does_not",
            "test_rosbridge_client_that_stops_publishing_stops_the_robot"} <= passed
    # every skip says what the bench lacks, and the terminal summary lists each one
    for r in skipped:
        assert r["skip_reason"].startswith("Skipped: needs "), r
        assert r["nodeid"] in out
    # the report's target section: board mode, the bench host's capabilities, its resources
    target = summary["target"]
    assert target["kind"] == "board" and target["board_mode"] is True
    assert {"instruments", "power_control", "estop_actuator", "faults"} <= set(
        target["capabilities"])
    assert "ground_truth" not in target["capabilities"]
    assert target["resources"]["bench"] == info["bench_host"]
    html = (reports / "latest" / "report.html").read_text()
    assert "board_mode" in html and "instruments" in html
    # more than 10% skipped: said at the end, and not a pass without --allow-skips
    if len(skipped) > 0.1 * len(records):
        assert run.returncode != 0 and "more than 10%" in out and "--allow-skips" in out
    else:
        assert run.returncode == 0, out[-3000:]
