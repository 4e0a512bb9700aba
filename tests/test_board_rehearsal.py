"""The dress rehearsal: every HIL suite through ``rig bench --target <board_target>
--provision`` against ``rig emulate --as-board`` (the real ``provision-keys --operator alice
--operator bob`` through its ROM port, then the credentials file it wrote, as with
``--credentials FILE``): the board's own channels and a bench host,
the real clock, nothing of the simulation. What runs must pass; what cannot run on a bench
must skip naming what the bench lacks, and a run that skips this much must not pass quietly."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
READY_DEADLINE_S = 60.0  # generous: a busy 2-core runner


@contextmanager
def emulated_board(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """``rig emulate --as-board`` of a build with the firmware test hooks (a bench build
    option: the stall suites need it), unprovisioned; its ready line."""
    ready = tmp_path / "ready.json"
    sdkconfig = tmp_path / "sdkconfig"
    sdkconfig.write_text("CONFIG_ROBOT_TEST_HOOKS=y\n")
    with ready.open("w") as out, (tmp_path / "emu.log").open("w") as err:
        proc = subprocess.Popen([str(BIN / "rig"), "emulate", "--state-dir", str(tmp_path / "bot"),
                                 "--port-base", "0", "--as-board", "--sdkconfig", str(sdkconfig)],
                                stdout=out, stderr=err)
    try:
        deadline = time.monotonic() + READY_DEADLINE_S
        while not ready.read_text().strip():
            assert proc.poll() is None, (tmp_path / "emu.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "rig emulate --as-board printed no ready line"
            time.sleep(0.1)
        yield json.loads(ready.read_text().splitlines()[0])
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


# one test of each board-mode suite and one that cannot run on a bench: what fits the test
# command's budget on the real clock; the full run is `rig bench --target <board_target>
# --credentials FILE` (docs/suites.md gives its figures' resolution)
# a relay test ends with `provision-keys service clear-relay-fault` through the ROM port; the
# unprovisioned-board test runs on fresh_board (NVS snapshotted, erased, written back)
SUBSET = ("test_dtls_handshake_uses_aes_gcm or test_dtls_commands_stop_500_ms or "
          "(test_nfault_for_3_cycles_stops_the_motors and front) or test_stall_over_1000_ms or "
          "test_the_targets_provisioned or test_watchdog_is_not_armed or "
          "(test_relay_feedback_mismatch and stuck_open and K1) or "
          "test_unprovisioned_board_serves_no_dtls or test_plaintext_udp_with_the_option_on")
EXPECTED_PASS = {"test_dtls_handshake_uses_aes_gcm_and_carries_requests",
                 "test_dtls_commands_stop_500_ms_after_the_last_one",
                 "test_nfault_for_3_cycles_stops_the_motors[front]",
                 "test_stall_over_1000_ms_estops_at_1000_ms",
                 "test_the_targets_provisioned_identities_are_what_the_board_enforces",
                 "test_relay_feedback_mismatch_stops_motors_as_one_fault[stuck_open-K1]",
                 "test_unprovisioned_board_serves_no_dtls_at_all",
                 # the bench's plaintext image flashed through the ROM port, and restored
                 "test_plaintext_udp_with_the_option_on_moves_the_motors"}


@pytest.mark.slow
def test_rig_bench_provisions_the_as_board_emulator_and_runs_board_mode_suites(
        tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    creds = private / "creds.json"
    with emulated_board(tmp_path) as info:
        # --provision: the real provision-keys through the board's ROM port first, alice and
        # bob, then the suites on the credentials file it wrote
        run = subprocess.run(
            [str(BIN / "rig"), "bench", "--target", info["board_target"], "--provision",
             "--operator", "alice", "--operator", "bob", "--credentials-out", str(creds),
             "--reports", str(reports), "--quiet", "--allow-skips", "-k", SUBSET],
            cwd=ROOT, capture_output=True, text=True, timeout=600,
        )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    assert "provisioned the board" in out and str(creds) in out, out[-3000:]
    assert creds.stat().st_mode & 0o777 == 0o600
    identities = json.loads(creds.read_text())["identities"]
    assert {i["identity"] for i in identities} >= {"op-alice", "op-bob"}
    for ident in identities:  # the keys it wrote never show in what it printed
        assert ident["key"] not in out
    summary = json.loads((reports / "latest" / "summary.json").read_text())
    records = summary["tests"]
    outcomes = {r["nodeid"].split("::")[-1]: r["outcome"] for r in records}
    assert {n for n, o in outcomes.items() if o == "passed"} == EXPECTED_PASS, outcomes
    skipped = [r for r in records if r["outcome"] == "skipped"]
    assert [r["nodeid"].split("::")[-1] for r in skipped] == [
        "test_watchdog_is_not_armed_before_the_first_feed"]
    # every skip says what the bench lacks, and the terminal summary lists each one
    for r in skipped:
        assert r["skip_reason"].startswith("Skipped: needs 'stepped_clock'"), r
        assert r["nodeid"] in out
    # 1 of 9 skipped: more than 10%, said at the end, accepted only by --allow-skips
    assert "more than 10%" in out and "--allow-skips" in out
    # the report's target section: board mode, the bench host's capabilities, its resources,
    # the real-clock wall time (no simulated board time) and each skip's missing capability
    target = summary["target"]
    assert target["kind"] == "board" and target["board_mode"] is True
    assert {"instruments", "power_control", "estop_actuator", "faults", "test_hooks",
            "image:plaintext"} <= set(target["capabilities"])
    assert "ground_truth" not in target["capabilities"]
    assert target["resources"]["bench"] == info["bench_host"]
    assert target["wall_time_s"] > 0 and "board_time_s" not in target
    assert target["skipped_for_capability"] == {
        skipped[0]["nodeid"]: ["stepped_clock", "ground_truth", "firmware_internals"]}
    html = (reports / "latest" / "report.html").read_text()
    assert "board_mode" in html and "skipped_for_capability" in html


def test_bench_provision_refuses_an_emulator_target_and_credentials_together(
        tmp_path: Path) -> None:
    creds = tmp_path / "c.json"
    creds.write_text("{}")
    for args, says in ((["--target", "emu", "--provision"], "board target"),
                       (["--target", "board:uart=/dev/null,host=127.0.0.1", "--provision",
                         "--credentials", str(creds)], "not both"),
                       (["--target", "emu", "--operator", "carol"], "go with --provision")):
        run = subprocess.run([str(BIN / "rig"), "bench", *args, "--reports",
                              str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True,
                             timeout=60)
        assert run.returncode != 0 and says in run.stdout + run.stderr, (args, run.stderr)
        assert "Traceback" not in run.stderr
