"""``rig wifi``: status and the simulated access points through the bench API; one-line errors."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner

from rig.cli import cli
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.process import InProcessEmulator
from rig.emulator.uros_service import default_services
from rig.emulator.wifi_service import WifiService
from rig.sim.radio import RadioTiming, SimRadio


@pytest.fixture
def control(tmp_path: Path) -> Iterator[str]:
    wifi = WifiService(SimRadio(timing=RadioTiming(jitter_us=0)))
    opts = EmulatorOptions(state_dir=tmp_path, ports=PortPlan.from_base(0), pace=False)
    with InProcessEmulator(opts, services=[*default_services(), wifi]) as emu:
        yield emu.ready["control"]


def run(*args: str, stdin: str | None = None) -> tuple[int, str]:
    result = CliRunner().invoke(cli, list(args), input=stdin)
    # rig.cli.main turns a UserError into one line; CliRunner hands the exception back
    return result.exit_code, result.output + (
        "" if result.exception is None else f"{type(result.exception).__name__}: {result.exception}"
    )


def test_status_aps_set_and_remove(control: str) -> None:
    code, out = run("wifi", "status", "--control", control)
    assert code == 0 and json.loads(out)["state"] == "AP_MODE"
    code, out = run("wifi", "ap-set", "--control", control, "HomeNet", "--rssi", "-61",
                    "--passphrase-file", "-", stdin="correct horse battery\n")  # fmt: skip
    assert code == 0, out
    assert json.loads(out) == {"ssid": "HomeNet", "rssi_dbm": -61, "auth": "wpa2-psk",
                               "channel": 6}  # fmt: skip
    code, out = run("wifi", "aps", "--control", control)
    assert code == 0 and [json.loads(line)["ssid"] for line in out.splitlines()] == ["HomeNet"]
    assert "correct horse" not in out
    code, out = run("wifi", "ap-remove", "--control", control, "HomeNet")
    assert code == 0 and json.loads(out)["removed"] is True


def test_a_bad_access_point_is_refused_in_one_line(control: str) -> None:
    code, out = run("wifi", "ap-set", "--control", control, "HomeNet", "--passphrase-file", "-",
                    stdin="short\n")  # fmt: skip
    assert code != 0
    assert "8..63-character" in out and "BenchUnreachable" in out
    code, out = run("wifi", "status", "--control", control)  # the bench API still serves
    assert code == 0 and json.loads(out)["state"] == "AP_MODE"


def test_no_emulator_is_a_clear_error() -> None:
    code, out = run("wifi", "status", "--control", "127.0.0.1:1")
    assert code != 0 and "cannot reach the bench API" in out
