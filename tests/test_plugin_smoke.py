"""The rig pytest plugin end to end: a few suite tests through it against an attached
emulator (emu-attach + --credentials), the report it renders, and no secret in any of it;
plus marker validation (unknown requirement id is a usage error)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig.target import SpawnedEmulator

ROOT = Path(__file__).resolve().parents[1]
TOOL = str(Path(sys.executable).parent / "provision-keys")
WIFI_PASSWORD = "smoke-test-wifi-pass-913"


def _pytest(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                           "-p", "no:labgrid", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=240)


@pytest.mark.slow
def test_suite_tests_through_the_plugin_report_and_no_secret(tmp_path: Path) -> None:
    emu = SpawnedEmulator.start(tmp_path / "board", clock="stepped",
                                stderr=(tmp_path / "emu.log").open("w"))
    try:
        creds = tmp_path / "creds.json"
        prov = subprocess.run(
            [TOOL, "--port", str(emu.info.rom), "--credentials-out", str(creds), "--operator",
             "alice", "--operator", "bob", "--wifi-ssid", "SmokeNet", "-q"],
            capture_output=True, text=True, timeout=120,
            env={**os.environ, "PROVISION_KEYS_WIFI_PASSWORD": WIFI_PASSWORD},
        )
        assert prov.returncode == 0, prov.stderr
        ready = tmp_path / "ready.json"
        ready.write_text(emu.info.to_json() + "\n")
        report = tmp_path / "report"
        run = _pytest(
            str(ROOT / "suites" / "test_clamp.py::test_dtls_velocity_above_limit_is_clamped_to_it"),
            str(ROOT / "suites" / "test_estop_recovery.py::"
                "test_button_press_estops_after_the_debounce_and_stops_motors"),
            str(ROOT / "suites" / "test_network.py::test_unlisted_identity_never_claims_authority"),
            f"--rig-target=emu-attach:{ready}", f"--rig-credentials={creds}",
            f"--rig-report-dir={report}", f"--junitxml={report / 'junit.xml'}",
        )
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    finally:
        emu.close()
    summary = json.loads((report / "summary.json").read_text())
    verdicts = {r["id"]: r["verdict"] for r in summary["requirements"]}
    assert verdicts["SAFE-CLAMP"] == verdicts["SAFE-ESTOP"] == "PASS"
    assert verdicts["NET-ALLOWLIST"] == "PASS" and verdicts["SAFE-THERMAL"] == "NOT RUN"
    assert summary["target"]["kind"] == "emu-attach" and summary["target"]["mac"]
    estop = next(r for r in summary["requirements"] if r["id"] == "SAFE-ESTOP")
    delay = estop["measurements"][0]
    assert delay["spec"] == 50.0 and abs(delay["value"] - 50.0) <= 10.0
    html = (report / "report.html").read_text()
    assert "<svg" in html and "SAFE-ESTOP" in html
    # self-contained: nothing is fetched (namespace URIs inside the SVGs are only names)
    for fetch in ('src="http', "src='http", 'href="http', "@import", "<script src"):
        assert fetch not in html
    # no secret anywhere in the report folder: PSKs (hex and raw) and the Wi-Fi password
    doc = json.loads(creds.read_text())
    secrets = [WIFI_PASSWORD] + [i["key"] for i in doc["identities"]]
    for path in report.rglob("*"):
        if path.is_file():
            blob = path.read_bytes()
            for secret in secrets:
                assert secret.encode() not in blob, f"a secret is in {path.name}"
                if len(secret) % 2 == 0 and all(c in "0123456789abcdef" for c in secret):
                    assert bytes.fromhex(secret) not in blob


def test_unknown_requirement_id_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "test_x.py").write_text(
        "import pytest\n\n@pytest.mark.req('SAFE-NOPE')\ndef test_a():\n    pass\n"
    )
    run = _pytest(str(tmp_path / "test_x.py"), "--rootdir", str(tmp_path), cwd=tmp_path)
    assert run.returncode == 4
    assert "unknown requirement id" in run.stderr + run.stdout and "SAFE-NOPE" in run.stderr


def test_bad_target_spec_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "test_y.py").write_text("def test_a():\n    pass\n")
    run = _pytest(str(tmp_path / "test_y.py"), "--rig-target=serial:/dev/x", "--rootdir",
                  str(tmp_path), cwd=tmp_path)
    assert run.returncode == 4 and "--rig-target" in run.stderr


def test_tests_needing_what_the_board_lacks_skip_naming_the_capability(tmp_path: Path) -> None:
    (tmp_path / "test_z.py").write_text(
        "import pytest\n\n@pytest.mark.needs('ground_truth', 'fault:relay', 'dtls')\n"
        "def test_a():\n    raise AssertionError\n\n"
        "@pytest.mark.needs('dtls', 'telemetry')\ndef test_b():\n    pass\n"
    )
    run = _pytest(str(tmp_path / "test_z.py"), "--rig-target=board:uart=/dev/null,host=127.0.0.1",
                  "-rs", "--rootdir", str(tmp_path), cwd=tmp_path)
    assert run.returncode == 0, run.stdout
    assert "1 passed, 1 skipped" in run.stdout, run.stdout
    assert "needs 'ground_truth', 'fault:relay': the board target lacks them" in run.stdout
